//! The load tester (`vla-attc loadtest`, and the robots of `vla-attc demo`): simulated
//! robots, each a `Control` stream on its own connection, against any server speaking the
//! `vla_attc.v1` API.
//!
//! Data flow: [`connect::Target`] (URL, TLS, token) -> `GetInfo` (retried until the server
//! answers) -> [`source::Source`] (synthetic or dataset observations shaped by it) -> for
//! each run (a robot count x a clutch mode) K [`robot`] tasks send, count and reconnect
//! (with `--control-hz`, each also executing its answers from a [`queue::ActionQueue`]) ->
//! [`report::RunReport`] (merged counts, hdrhistogram latencies) -> [`report::Report`]
//! (table and JSON).
//!
//! It is a network client: it uses the generated proto types ([`crate::proto`]) and never
//! touches the engine or the model.

pub mod connect;
pub mod queue;
pub mod report;
pub mod robot;
pub mod source;

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use tokio::time::Instant;

use crate::proto as pb;
use connect::Target;
pub use queue::ControlPlan;
use report::{Latency, Report, RunReport};
use robot::{Live, RobotPlan};
use source::Source;

/// Where observations come from.
#[derive(Debug, Clone)]
pub enum SourceSpec {
    Synthetic {
        instruction: String,
    },
    Dataset {
        dir: PathBuf,
        /// `dataset_feature=checkpoint_name` renames.
        renames: Vec<String>,
        max_frames: usize,
    },
}

/// A whole load test: every robot count is run with every mode, in that order; or, with
/// `mix`, one run with K robots in each mode at once.
#[derive(Debug, Clone)]
pub struct Plan {
    pub robots: Vec<usize>,
    pub modes: Vec<pb::ClutchMode>,
    /// `(mode, K)`: one run with K robots of each mode side by side (replaces
    /// `robots` x `modes`).
    pub mix: Vec<(pb::ClutchMode, usize)>,
    /// Observations per second per robot; `None`: closed loop.
    pub hz: Option<f64>,
    /// Sending time of each run.
    pub duration: Duration,
    /// Per robot and run.
    pub max_steps: Option<u64>,
    /// The clutch of every request; `mode` is set per run.
    pub clutch: pb::Clutch,
    pub seed: u64,
    pub drain_timeout: Duration,
    pub backoff: (Duration, Duration),
    /// How long to wait for the server to answer `GetInfo` at the start.
    pub wait_ready: Duration,
    /// Print a live line this often (`None`: no live lines).
    pub live_every: Option<Duration>,
    /// Each robot's control loop (`--control-hz`, `--rtc`); `None`: none.
    pub control: Option<ControlPlan>,
}

impl Default for Plan {
    fn default() -> Self {
        Plan {
            robots: vec![1],
            modes: vec![pb::ClutchMode::Auto],
            mix: Vec::new(),
            hz: Some(10.0),
            duration: Duration::from_secs(10),
            max_steps: None,
            clutch: pb::Clutch::default(),
            seed: 0,
            drain_timeout: Duration::from_secs(60),
            backoff: (Duration::from_millis(100), Duration::from_secs(2)),
            wait_ready: Duration::from_secs(60),
            live_every: Some(Duration::from_secs(1)),
            control: None,
        }
    }
}

/// Where live lines go.
pub type LiveSink = Arc<dyn Fn(&str) + Send + Sync>;

/// The lowercase name of a mode, as the report and the CLI write it.
pub fn mode_name(mode: pb::ClutchMode) -> &'static str {
    match mode {
        pb::ClutchMode::Auto => "auto",
        pb::ClutchMode::Never => "never",
        pb::ClutchMode::Always => "always",
    }
}

/// Runs `plan` against `target`; live lines go to `live` when the plan asks for them.
pub async fn run(
    target: Target,
    source: SourceSpec,
    plan: &Plan,
    live: Option<LiveSink>,
) -> anyhow::Result<Report> {
    anyhow::ensure!(
        !plan.robots.is_empty() && plan.robots.iter().all(|&r| (1..=10_000).contains(&r)),
        "--robots must be 1..=10000"
    );
    anyhow::ensure!(!plan.modes.is_empty(), "--mode needs at least one mode");
    if let Some(hz) = plan.hz {
        anyhow::ensure!(
            hz.is_finite() && hz > 0.0 && hz <= 10_000.0,
            "--hz must be in (0, 10000], got {hz}"
        );
    }
    if let Some(c) = plan.control {
        c.check()?;
    }
    let info = get_info(&target, plan.wait_ready).await?;
    let source = match source {
        SourceSpec::Synthetic { instruction } => Source::synthetic(&info, &instruction),
        SourceSpec::Dataset {
            dir,
            renames,
            max_frames,
        } => {
            let info = info.clone();
            tokio::task::spawn_blocking(move || Source::dataset(&dir, &renames, max_frames, &info))
                .await
                .context("the dataset reader failed")??
        }
    };
    let source = Arc::new(source);
    let target = Arc::new(target);
    let mut runs = Vec::new();
    if plan.mix.is_empty() {
        for &robots in &plan.robots {
            for &mode in &plan.modes {
                runs.push(run_one(&target, &source, plan, &[(mode, robots)], live.clone()).await);
            }
        }
    } else {
        anyhow::ensure!(
            plan.mix.iter().all(|&(_, k)| (1..=10_000).contains(&k)),
            "--mix counts must be 1..=10000"
        );
        runs.push(run_one(&target, &source, plan, &plan.mix, live.clone()).await);
    }
    Ok(Report {
        target: target.url().to_string(),
        model_type: info.model_type,
        cameras: info.cameras,
        observations: source.name.clone(),
        runs,
    })
}

/// `GetInfo`, retried with a short pause until it answers or `wait` has passed.
async fn get_info(target: &Target, wait: Duration) -> anyhow::Result<pb::ModelInfo> {
    let give_up = Instant::now() + wait;
    loop {
        let last = match target.connect().await {
            Ok(mut client) => match client.get_info(target.request(pb::GetInfoRequest {})).await {
                Ok(info) => return Ok(info.into_inner()),
                Err(status) => status,
            },
            Err(status) => status,
        };
        if Instant::now() >= give_up
            || !matches!(last.code(), tonic::Code::Unavailable | tonic::Code::Unknown)
        {
            anyhow::bail!(
                "GetInfo on {} failed: {} {}",
                target.url(),
                crate::telemetry::CODES
                    .get(last.code() as usize)
                    .unwrap_or(&"UNKNOWN"),
                last.message()
            );
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// One run: `groups` of K robots each in its mode, all at once.
async fn run_one(
    target: &Arc<Target>,
    source: &Arc<Source>,
    plan: &Plan,
    groups: &[(pb::ClutchMode, usize)],
    sink: Option<LiveSink>,
) -> RunReport {
    let total: usize = groups.iter().map(|&(_, k)| k).sum();
    let live = Arc::new(Live::default());
    let t0 = Instant::now();
    let mut tasks = Vec::with_capacity(total);
    let mut id = 0;
    for &(mode, k) in groups {
        let robot_plan = Arc::new(RobotPlan {
            robots: total,
            period: plan.hz.map(|hz| Duration::from_secs_f64(1.0 / hz)),
            duration: plan.duration,
            max_steps: plan.max_steps,
            clutch: pb::Clutch {
                mode: mode as i32,
                ..plan.clutch
            },
            seed: plan.seed,
            drain_timeout: plan.drain_timeout,
            backoff: plan.backoff,
            open_timeout: Duration::from_secs(5),
            control: plan.control,
        });
        for _ in 0..k {
            tasks.push((
                mode,
                tokio::spawn(robot::run(
                    id,
                    Arc::clone(&robot_plan),
                    Arc::clone(target),
                    Arc::clone(source),
                    Arc::clone(&live),
                    t0,
                )),
            ));
            id += 1;
        }
    }
    let label = mix_name(groups);
    let printer = match (sink, plan.live_every) {
        (Some(sink), Some(every)) => Some(tokio::spawn(print_live(
            format!("{total} robots, {label}"),
            Arc::clone(&live),
            t0,
            every,
            sink,
        ))),
        _ => None,
    };
    let mut stats = Vec::with_capacity(total);
    for (mode, task) in tasks {
        match task.await {
            Ok(s) => stats.push((mode_name(mode), s)),
            // A robot task cannot fail short of a bug; its counts are then missing.
            Err(e) => tracing::error!("a simulated robot failed: {e}"),
        }
    }
    if let Some(p) = printer {
        p.abort();
    }
    let elapsed = stats
        .iter()
        .map(|(_, s)| s.elapsed)
        .max()
        .unwrap_or_else(|| t0.elapsed());
    RunReport::new(
        &label,
        plan.hz,
        plan.control,
        plan.duration,
        elapsed,
        &stats,
    )
}

/// A run's mode label: `never` for one mode, `never=4,always=1` for a mix.
pub fn mix_name(groups: &[(pb::ClutchMode, usize)]) -> String {
    match groups {
        [(mode, _)] => mode_name(*mode).to_string(),
        _ => groups
            .iter()
            .map(|&(m, k)| format!("{}={k}", mode_name(m)))
            .collect::<Vec<_>>()
            .join(","),
    }
}

/// A line every `every`: rates over the last interval and totals so far.
async fn print_live(label: String, live: Arc<Live>, t0: Instant, every: Duration, sink: LiveSink) {
    let mut ticker = tokio::time::interval_at(t0 + every, every);
    let mut last = (0u64, 0u64, t0);
    loop {
        ticker.tick().await;
        let now = Instant::now();
        let sent = live.sent.load(Ordering::Relaxed);
        let answered = live.answered.load(Ordering::Relaxed);
        let dt = (now - last.2).as_secs_f64().max(1e-9);
        let lat = Latency::of(&live.take_latency());
        let delib = live.deliberated.load(Ordering::Relaxed);
        sink(&format!(
            "[{label}] t={:>5.1}s  answered {:>7.2}/s  sent {:>7.2}/s  p50 {:>8.1} ms  p99 {:>8.1} ms  deliberated {:>5.1}%  superseded {}  errors {}  reconnects {}",
            (now - t0).as_secs_f64(),
            (answered - last.1) as f64 / dt,
            (sent - last.0) as f64 / dt,
            lat.p50_ms,
            lat.p99_ms,
            if answered > 0 { 100.0 * delib as f64 / answered as f64 } else { 0.0 },
            live.superseded.load(Ordering::Relaxed),
            live.errors.load(Ordering::Relaxed),
            live.reconnects.load(Ordering::Relaxed),
        ));
        last = (sent, answered, now);
    }
}
