//! `loadtest` and `demo`: flags, and turning them into a [`crate::loadtest::Plan`].

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use clap::{Args, ValueEnum};
use tokio::net::TcpListener;

use crate::cli::serve::{self as server, ServerConfig};
use crate::cli::tools::KindArg;
use crate::engine::{CriticSource, DemoCalibration, EngineConfig};
use crate::loadtest::connect::{ClientTls, Target};
use crate::loadtest::report::Report;
use crate::loadtest::{self, ControlPlan, LiveSink, Plan, SourceSpec};
use crate::method::calibration::{
    valid_percentile, valid_threshold, PERCENTILE_RULE, THRESHOLD_RULE,
};
use crate::model::PolicyKind;
use crate::proto as pb;

/// A clutch mode on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ModeArg {
    Auto,
    Never,
    Always,
}

impl From<ModeArg> for pb::ClutchMode {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Auto => pb::ClutchMode::Auto,
            ModeArg::Never => pb::ClutchMode::Never,
            ModeArg::Always => pb::ClutchMode::Always,
        }
    }
}

/// `MODE=K` of `--mix`.
fn parse_mix(s: &str) -> Result<(ModeArg, usize), String> {
    let (mode, k) = s
        .split_once('=')
        .ok_or_else(|| format!("expected MODE=K (e.g. never=4), got `{s}`"))?;
    let mode = ModeArg::from_str(mode, true)?;
    let k = k
        .parse::<usize>()
        .ok()
        .filter(|k| (1..=10_000).contains(k))
        .ok_or_else(|| format!("`{s}`: K must be a robot count in 1..=10000"))?;
    Ok((mode, k))
}

/// A selector on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SelectorArg {
    Default,
    Critic,
    Medoid,
}

/// Flags of `loadtest` and `demo` that shape the traffic.
#[derive(Debug, Args)]
pub struct TrafficArgs {
    /// Observations per second each robot sends (open loop: on schedule, answered or not).
    #[arg(
        help_heading = "Traffic",
        long,
        value_name = "F",
        default_value_t = 10.0,
        env = "VLA_ATTC_HZ"
    )]
    pub hz: f64,
    /// Send the next observation only when the previous one is answered (ignores --hz).
    #[arg(help_heading = "Traffic", long, env = "VLA_ATTC_CLOSED_LOOP")]
    pub closed_loop: bool,
    /// Stop each robot after this many observations per run.
    #[arg(
        help_heading = "Traffic",
        long,
        value_name = "N",
        env = "VLA_ATTC_MAX_STEPS"
    )]
    pub max_steps: Option<u64>,
    /// Base seed of the requests' noise (each robot and step gets its own).
    #[arg(
        help_heading = "Traffic",
        long,
        value_name = "S",
        default_value_t = 0,
        env = "VLA_ATTC_SEED"
    )]
    pub seed: u64,
    /// After the sending time, how long to wait for the last answers.
    #[arg(
        help_heading = "Traffic",
        long,
        value_name = "SECONDS",
        default_value_t = 60.0,
        env = "VLA_ATTC_DRAIN_TIMEOUT"
    )]
    pub drain_timeout: f64,
    /// Each robot executes one action per 1/F s from a queue that every answer replaces
    /// (0 = no control loop): without --rtc by the new chunk minus the actions that were
    /// due while its request was in flight (time-aligned; unlike LeRobot's non-RTC append,
    /// which suits only a robot that asks when its queue runs low); the report gains
    /// boundary_jump and starved_steps.
    #[arg(
        help_heading = "Control",
        long,
        value_name = "F",
        env = "VLA_ATTC_CONTROL_HZ"
    )]
    pub control_hz: Option<f64>,
    /// Real-time chunking (needs --control-hz): requests carry `rtc` (the stream's last
    /// answer, executed_steps, the control period; the server estimates the delay d the
    /// guidance assumes); the queue is replaced as without --rtc.
    #[arg(help_heading = "Control", long, env = "VLA_ATTC_RTC")]
    pub rtc: bool,
    /// The clutch percentile (AUTO; via the server's calibration).
    #[arg(
        help_heading = "Clutch",
        long,
        value_name = "P",
        env = "VLA_ATTC_PERCENTILE"
    )]
    pub percentile: Option<f32>,
    /// The clutch threshold on the DTW uncertainty (AUTO; wins over --percentile).
    #[arg(
        help_heading = "Clutch",
        long,
        value_name = "U",
        env = "VLA_ATTC_THRESHOLD"
    )]
    pub threshold: Option<f32>,
    /// Candidates when deliberating (0 = the server's default).
    #[arg(
        help_heading = "Clutch",
        long,
        value_name = "N",
        default_value_t = 0,
        env = "VLA_ATTC_CANDIDATES"
    )]
    pub candidates: u32,
    /// Euler steps per chunk (0 = the server's default).
    #[arg(
        help_heading = "Clutch",
        long,
        value_name = "N",
        default_value_t = 0,
        env = "VLA_ATTC_STEPS"
    )]
    pub steps: u32,
    /// How a deliberating step picks its chunk.
    #[arg(help_heading = "Clutch", long, value_enum, default_value_t = SelectorArg::Default, env = "VLA_ATTC_SELECTOR")]
    pub selector: SelectorArg,
    /// Use the symmetric critic.
    #[arg(help_heading = "Clutch", long, env = "VLA_ATTC_SYMMETRIC")]
    pub symmetric: bool,
    /// Write the report as JSON here.
    #[arg(
        help_heading = "Report",
        long,
        value_name = "FILE",
        env = "VLA_ATTC_JSON"
    )]
    pub json: Option<PathBuf>,
    /// Also print a row per robot.
    #[arg(help_heading = "Report", long, env = "VLA_ATTC_PER_ROBOT")]
    pub per_robot: bool,
    /// Seconds between live lines (0: none).
    #[arg(
        help_heading = "Report",
        long,
        value_name = "SECONDS",
        default_value_t = 1.0,
        env = "VLA_ATTC_LIVE_INTERVAL"
    )]
    pub live_interval: f64,
}

/// Flags of `loadtest`.
#[derive(Debug, Args)]
pub struct LoadtestArgs {
    /// The server: `http://HOST:PORT`, `https://HOST:PORT` or `HOST:PORT`.
    #[arg(
        long,
        value_name = "URL",
        default_value = "http://127.0.0.1:50051",
        env = "VLA_ATTC_TARGET"
    )]
    pub target: String,
    /// Simulated robots (one Control stream and connection each); a list runs each count.
    #[arg(
        long,
        value_name = "K",
        value_delimiter = ',',
        default_value = "1",
        env = "VLA_ATTC_ROBOTS"
    )]
    pub robots: Vec<usize>,
    /// Clutch modes; a list runs each mode for every robot count.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "auto",
        env = "VLA_ATTC_MODE"
    )]
    pub mode: Vec<ModeArg>,
    /// One run with K robots in each mode at the same time, e.g. `never=4,always=1`
    /// (replaces --robots and --mode); the JSON report gives each mode's latency and rate
    /// under `by_mode`.
    #[arg(
        long,
        value_name = "MODE=K",
        value_delimiter = ',',
        value_parser = parse_mix,
        env = "VLA_ATTC_MIX"
    )]
    pub mix: Vec<(ModeArg, usize)>,
    /// Sending time of each run, seconds.
    #[arg(
        long,
        value_name = "SECONDS",
        default_value_t = 10.0,
        env = "VLA_ATTC_DURATION"
    )]
    pub duration: f64,
    #[command(flatten)]
    pub traffic: TrafficArgs,
    /// Send frames of this LeRobot dataset instead of synthetic observations.
    #[arg(
        help_heading = "Observations",
        long,
        value_name = "DIR",
        env = "VLA_ATTC_DATASET"
    )]
    pub dataset: Option<PathBuf>,
    /// Dataset feature renames, `observation.images.top=base_0_rgb` or `observation.joints=state`;
    /// `none=CAMERA`: the dataset has no feature for that checkpoint camera (absent in every frame).
    #[arg(
        help_heading = "Observations",
        long,
        value_name = "FEATURE=NAME",
        env = "VLA_ATTC_RENAME"
    )]
    pub rename: Vec<String>,
    /// Dataset frames to load (spread over the dataset) and cycle through.
    #[arg(
        help_heading = "Observations",
        long,
        value_name = "N",
        default_value_t = 256,
        env = "VLA_ATTC_DATASET_FRAMES"
    )]
    pub dataset_frames: usize,
    /// Instruction of the synthetic observations.
    #[arg(
        help_heading = "Observations",
        long,
        value_name = "TEXT",
        default_value = "pick up the red block",
        env = "VLA_ATTC_INSTRUCTION"
    )]
    pub instruction: String,
    /// How long to wait for the server to answer GetInfo at the start, seconds.
    #[arg(
        help_heading = "Connection",
        long,
        value_name = "SECONDS",
        default_value_t = 60.0,
        env = "VLA_ATTC_WAIT"
    )]
    pub wait: f64,
    /// PEM CA certificate of the server (TLS).
    #[arg(
        help_heading = "Connection",
        long,
        value_name = "FILE",
        env = "VLA_ATTC_TLS_CA"
    )]
    pub tls_ca: Option<PathBuf>,
    /// PEM client certificate, for a server with --tls-client-ca (mTLS).
    #[arg(
        help_heading = "Connection",
        long,
        value_name = "FILE",
        requires = "tls_key",
        env = "VLA_ATTC_TLS_CERT"
    )]
    pub tls_cert: Option<PathBuf>,
    /// PEM key of --tls-cert.
    #[arg(
        help_heading = "Connection",
        long,
        value_name = "FILE",
        requires = "tls_cert",
        env = "VLA_ATTC_TLS_KEY"
    )]
    pub tls_key: Option<PathBuf>,
    /// Name to check the server certificate against (default: the target's host).
    #[arg(
        help_heading = "Connection",
        long,
        value_name = "NAME",
        env = "VLA_ATTC_TLS_DOMAIN"
    )]
    pub tls_domain: Option<String>,
    /// A file whose first line is the bearer token (for a server with --auth-token-file).
    #[arg(
        help_heading = "Connection",
        long,
        value_name = "FILE",
        env = "VLA_ATTC_TOKEN_FILE"
    )]
    pub token_file: Option<PathBuf>,
}

/// Flags of `demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Policy family of the embedded demo model (a tiny checkpoint with random weights).
    #[arg(long, value_enum, default_value_t = KindArg::Pi0, env = "VLA_ATTC_KIND")]
    pub kind: KindArg,
    /// Simulated robots.
    #[arg(
        long,
        value_name = "K",
        value_delimiter = ',',
        default_value = "4",
        env = "VLA_ATTC_ROBOTS"
    )]
    pub robots: Vec<usize>,
    /// Clutch modes, run one after the other.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "never,auto,always",
        env = "VLA_ATTC_MODE"
    )]
    pub mode: Vec<ModeArg>,
    /// Sending time of each mode, seconds.
    #[arg(
        long,
        value_name = "SECONDS",
        default_value_t = 5.0,
        env = "VLA_ATTC_DURATION"
    )]
    pub duration: f64,
    #[command(flatten)]
    pub traffic: TrafficArgs,
    /// gRPC address of the demo server (port 0 picks a free port).
    #[arg(
        long,
        value_name = "ADDR",
        default_value = "127.0.0.1:0",
        env = "VLA_ATTC_LISTEN"
    )]
    pub listen: String,
    /// Prometheus `GET /metrics` address while the demo runs (port 0 picks a free port).
    #[arg(
        long,
        value_name = "ADDR",
        default_value = "127.0.0.1:0",
        env = "VLA_ATTC_METRICS_LISTEN"
    )]
    pub metrics_listen: String,
}

fn seconds(flag: &str, s: f64) -> anyhow::Result<Duration> {
    anyhow::ensure!(
        s.is_finite() && (0.0..=86_400.0 * 7.0).contains(&s),
        "--{flag} must be finite and in 0..=604800 seconds, got {s}"
    );
    Ok(Duration::from_secs_f64(s))
}

/// The robots' control loop: `--control-hz` (absent or 0: none) and `--rtc`.
fn control(t: &TrafficArgs) -> anyhow::Result<Option<ControlPlan>> {
    let hz = t.control_hz.filter(|&hz| hz != 0.0);
    let Some(hz) = hz else {
        anyhow::ensure!(
            !t.rtc,
            "--rtc needs --control-hz: real-time chunking guides by what the robot is \
             executing, which only a control loop simulates"
        );
        return Ok(None);
    };
    let plan = ControlPlan { hz, rtc: t.rtc };
    plan.check()?;
    Ok(Some(plan))
}

fn plan(
    robots: &[usize],
    modes: &[ModeArg],
    duration: f64,
    t: &TrafficArgs,
    wait: Duration,
) -> anyhow::Result<Plan> {
    if let Some(p) = t.percentile.filter(|p| !valid_percentile(*p)) {
        anyhow::bail!("--percentile {PERCENTILE_RULE}, got {p}");
    }
    if let Some(u) = t.threshold.filter(|u| !valid_threshold(*u)) {
        anyhow::bail!("--threshold {THRESHOLD_RULE}, got {u}");
    }
    anyhow::ensure!(
        t.hz.is_finite() && t.hz > 0.0 && t.hz <= 10_000.0,
        "--hz must be in (0, 10000], got {}",
        t.hz
    );
    let control = control(t)?;
    Ok(Plan {
        robots: robots.to_vec(),
        modes: modes.iter().map(|&m| m.into()).collect(),
        mix: Vec::new(),
        hz: (!t.closed_loop).then_some(t.hz),
        duration: seconds("duration", duration)?,
        max_steps: t.max_steps,
        clutch: pb::Clutch {
            mode: 0,
            threshold: t.threshold,
            percentile: t.percentile,
            num_candidates: t.candidates,
            num_steps: t.steps,
            selector: match t.selector {
                SelectorArg::Default => pb::Selector::Default,
                SelectorArg::Critic => pb::Selector::Critic,
                SelectorArg::Medoid => pb::Selector::Medoid,
            } as i32,
            symmetric: t.symmetric,
        },
        seed: t.seed,
        drain_timeout: seconds("drain-timeout", t.drain_timeout)?,
        wait_ready: wait,
        live_every: (t.live_interval > 0.0)
            .then(|| seconds("live-interval", t.live_interval))
            .transpose()?,
        control,
        ..Plan::default()
    })
}

/// Prints the final table and writes `--json`.
fn finish(report: &Report, t: &TrafficArgs) -> anyhow::Result<()> {
    println!("{}", report.table(t.per_robot));
    if let Some(path) = &t.json {
        let json = serde_json::to_string_pretty(report).expect("the report serializes");
        std::fs::write(path, json + "\n")
            .with_context(|| format!("cannot write --json {}", path.display()))?;
    }
    Ok(())
}

/// `vla-attc loadtest`.
pub async fn loadtest(args: LoadtestArgs) -> anyhow::Result<()> {
    let token = match &args.token_file {
        Some(path) => Some(
            std::fs::read_to_string(path)
                .with_context(|| format!("cannot read --token-file {}", path.display()))?
                .lines()
                .next()
                .unwrap_or("")
                .to_string(),
        ),
        None => None,
    };
    let tls = ClientTls {
        ca: args.tls_ca.clone(),
        cert: args.tls_cert.clone(),
        key: args.tls_key.clone(),
        domain: args.tls_domain.clone(),
    };
    let target = Target::new(&args.target, &tls, token, Duration::from_secs(2))?;
    let mut plan = plan(
        &args.robots,
        &args.mode,
        args.duration,
        &args.traffic,
        seconds("wait", args.wait)?,
    )?;
    plan.mix = args.mix.iter().map(|&(m, k)| (m.into(), k)).collect();
    let source = match &args.dataset {
        Some(dir) => SourceSpec::Dataset {
            dir: dir.clone(),
            renames: args.rename.clone(),
            max_frames: args.dataset_frames.max(1),
        },
        None => SourceSpec::Synthetic {
            instruction: args.instruction.clone(),
        },
    };
    let sink: LiveSink = Arc::new(|line: &str| eprintln!("{line}"));
    let report = loadtest::run(target, source, &plan, Some(sink)).await?;
    finish(&report, &args.traffic)
}

/// How the demo names a family.
fn kind_label(kind: PolicyKind) -> &'static str {
    match kind {
        PolicyKind::Pi0 => "PI0",
        PolicyKind::Pi05 => "PI0.5",
        PolicyKind::SmolVla => "SmolVLA",
    }
}

/// `vla-attc demo`: the embedded demo server (a random tiny policy of `--kind`, PI0 by
/// default; random critic, start-up calibration, metrics listener) and simulated robots in
/// one process.
pub async fn demo(args: DemoArgs) -> anyhow::Result<()> {
    let kind = PolicyKind::from(args.kind);
    let plan = plan(
        &args.robots,
        &args.mode,
        args.duration,
        &args.traffic,
        Duration::from_secs(300),
    )?;
    let metrics_listen = tokio::net::lookup_host(args.metrics_listen.as_str())
        .await
        .ok()
        .and_then(|mut a| a.next())
        .with_context(|| format!("--metrics-listen {} is not an address", args.metrics_listen))?;
    let config = ServerConfig {
        engine: EngineConfig {
            demo_calibration: Some(DemoCalibration::default()),
            critic: Some(CriticSource::Random {
                d_model: 64,
                seed: 0,
            }),
            ..EngineConfig::default()
        },
        metrics_listen: Some(metrics_listen),
        shutdown_grace: Duration::from_secs(5),
        ..ServerConfig::default()
    };
    let listener = TcpListener::bind(&args.listen)
        .await
        .with_context(|| format!("cannot listen on {}", args.listen))?;
    let handle = server::start(
        listener,
        config,
        super::placement::demo_model(kind, crate::model::Placement::default())?,
    )
    .await?;
    let addr = handle.local_addr();
    println!(
        "vla-attc demo: a tiny {} with RANDOM weights (actions are meaningless), a random \
         critic and a start-up calibration, served on {addr}",
        kind_label(kind)
    );
    if let Some(m) = handle.metrics_addr() {
        println!("metrics while it runs: http://{m}/metrics");
    }
    println!(
        "{} x {} mode(s) x {:.0} s, {}\n",
        plan.robots
            .iter()
            .map(|r| format!("{r} robots"))
            .collect::<Vec<_>>()
            .join(" / "),
        plan.modes.len(),
        plan.duration.as_secs_f64(),
        match plan.hz {
            Some(hz) => format!("{hz} Hz per robot, open loop"),
            None => "closed loop".into(),
        }
    );
    let target = Target::new(
        &format!("http://{addr}"),
        &ClientTls::default(),
        None,
        Duration::from_secs(2),
    )?;
    let sink: LiveSink = Arc::new(|line: &str| println!("{line}"));
    let result = loadtest::run(
        target,
        SourceSpec::Synthetic {
            instruction: "pick up the red block".into(),
        },
        &plan,
        Some(sink),
    )
    .await;
    handle.shutdown().await?;
    let report = result?;
    println!();
    finish(&report, &args.traffic)
}

#[cfg(test)]
mod tests {
    use clap::Parser as _;

    use super::*;
    use crate::cli::{Cli, Command};

    fn traffic(args: &[&str]) -> TrafficArgs {
        let argv = ["vla-attc", "loadtest"]
            .into_iter()
            .chain(args.iter().copied());
        match Cli::try_parse_from(argv).unwrap().command {
            Command::Loadtest(l) => l.traffic,
            _ => panic!("not loadtest"),
        }
    }

    fn control_of(args: &[&str]) -> anyhow::Result<Option<ControlPlan>> {
        plan(&[1], &[ModeArg::Auto], 1.0, &traffic(args), Duration::ZERO).map(|p| p.control)
    }

    #[test]
    fn control_hz_and_rtc_make_the_control_plan() {
        assert_eq!(control_of(&[]).unwrap(), None);
        assert_eq!(control_of(&["--control-hz", "0"]).unwrap(), None);
        assert_eq!(
            control_of(&["--control-hz", "50"]).unwrap(),
            Some(ControlPlan {
                hz: 50.0,
                rtc: false
            })
        );
        assert_eq!(
            control_of(&["--control-hz", "30", "--rtc"]).unwrap(),
            Some(ControlPlan {
                hz: 30.0,
                rtc: true
            })
        );
    }

    #[test]
    fn rtc_without_control_hz_is_an_error_naming_both() {
        for args in [&["--rtc"][..], &["--rtc", "--control-hz", "0"]] {
            let e = control_of(args).unwrap_err().to_string();
            assert!(e.contains("--rtc") && e.contains("--control-hz"), "{e}");
        }
        let e = control_of(&["--control-hz=-5"]).unwrap_err().to_string();
        assert!(e.contains("--control-hz"), "{e}");
    }
}
