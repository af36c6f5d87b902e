//! The `vla-attc` command line: one binary, one subcommand per job.
//!
//! Invariant: every flag has a `///` doc (its `--help` text) and reads the environment
//! variable `VLA_ATTC_<FLAG>` when not given; parsing here only turns flags into the
//! library's own config types, so `main.rs` stays a one-liner.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, Parser, Subcommand, ValueEnum};
use tokio::net::TcpListener;

use crate::auth::{AuthTokens, TlsFiles};
use crate::cli::serve::{self as server, ServerConfig};
use crate::engine::calibration::Calibration;
use crate::engine::{CriticSource, DemoCalibration, EngineConfig};
use crate::model::critic::Critic;
use crate::model::make_tiny::{self, MakeTinyOptions, Preset};
use crate::model::{LoadOptions, ModelError, Placement, Policy, PolicyKind, Precision};

mod jobs;
pub mod serve;
mod load;
pub use load::{DemoArgs, LoadtestArgs, ModeArg, SelectorArg, TrafficArgs};

/// gRPC inference server for PI0 / PI0.5 robot policies with adaptive test-time compute.
#[derive(Debug, Parser)]
#[command(name = "vla-attc", version, about)]
pub struct Cli {
    /// Log format: human-readable text or one JSON object per line.
    #[arg(long, value_enum, default_value_t = LogFormat::Text, env = "VLA_ATTC_LOG_FORMAT", global = true)]
    pub log_format: LogFormat,
    #[command(subcommand)]
    pub command: Command,
}

/// How logs are written (to stderr; the filter comes from `RUST_LOG`, default `info`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

// Parsed once per process: the size of `ServeArgs` does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve a policy over gRPC (with no --model: an embedded demo model with random weights).
    Serve(ServeArgs),
    /// Write a random checkpoint in the LeRobot layout (with --critic: a random critic for
    /// the checkpoint in --model).
    MakeTiny(MakeTinyArgs),
    /// Simulated robots (Control streams) against a server: control frequency, latency
    /// percentiles, deliberation rate, superseded observations, errors and reconnects.
    Loadtest(load::LoadtestArgs),
    /// Measure the clutch's uncertainty (DTW of two samples) on dataset frames and write
    /// the calibration file `serve --calibration` loads (101 percentiles).
    Calibrate(jobs::CalibrateArgs),
    /// Make preference pairs from a dataset: expert vs few-step and many-step vs few-step
    /// chunks (and mirrored), as safetensors shards with a manifest.
    Curate(jobs::CurateArgs),
    /// Train the Relative Action Critic on curated pairs (base model frozen): focal loss,
    /// AdamW, checkpoints, --resume, held-out pairwise accuracy.
    TrainCritic(jobs::TrainCriticArgs),
    /// Score a critic on curated pairs (pairwise accuracy by pair type) and in tournaments.
    EvalCritic(jobs::EvalCriticArgs),
    /// Run a checkpoint's LeRobot golden cases (golden_io.safetensors beside the weights) on
    /// --device / --dtype and report max and mean |ours - LeRobot|; exits 1 over budget.
    Parity(ParityArgs),
    /// The embedded demo server and simulated robots in one process, for a fixed time:
    /// prints the live and the final control-frequency / deliberation table.
    Demo(load::DemoArgs),
}

/// Flags of `serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// LeRobot checkpoint directory (config.json, model.safetensors, processor files).
    /// Without it the server makes and serves a tiny demo model with RANDOM weights.
    #[arg(
        help_heading = "Model",
        long,
        value_name = "DIR",
        env = "VLA_ATTC_MODEL"
    )]
    pub model: Option<PathBuf>,
    /// A tokenizer.json to use instead of the one in the model directory.
    #[arg(
        help_heading = "Model",
        long,
        value_name = "FILE",
        env = "VLA_ATTC_TOKENIZER"
    )]
    pub tokenizer: Option<PathBuf>,
    #[command(flatten)]
    pub placement: PlacementArgs,
    /// gRPC listen address; port 0 picks a free port (the bound address is logged).
    #[arg(
        help_heading = "Network",
        long,
        value_name = "ADDR",
        default_value = "0.0.0.0:50051",
        env = "VLA_ATTC_LISTEN"
    )]
    pub listen: String,
    /// Prometheus `GET /metrics` listen address; port 0 picks a free port (the bound address
    /// is logged); `off` serves no metrics.
    #[arg(
        help_heading = "Network",
        long,
        value_name = "ADDR",
        default_value = "0.0.0.0:9090",
        env = "VLA_ATTC_METRICS_LISTEN"
    )]
    pub metrics_listen: String,
    /// Also serve openpi's websocket protocol (for `openpi-client`'s WebsocketClientPolicy)
    /// on this address, with `GET /healthz`; port 0 picks a free port (logged as `openpi
    /// listening on ADDR`).
    #[arg(
        help_heading = "Network",
        long,
        value_name = "ADDR",
        env = "VLA_ATTC_OPENPI_LISTEN"
    )]
    pub openpi_listen: Option<String>,
    /// Which openpi observation keys feed the model: libero, droid or aloha.
    #[arg(
        help_heading = "Network",
        long,
        value_name = "PRESET",
        default_value = "libero",
        env = "VLA_ATTC_OPENPI_PRESET"
    )]
    pub openpi_preset: crate::openpi::Preset,
    /// `OPENPI_KEY=CAMERA` pairs that replace the preset's cameras (repeat, or comma list).
    #[arg(help_heading = "Network", long, value_name = "KEY=CAMERA", value_delimiter = ',',
          value_parser = crate::openpi::parse_camera_override, env = "VLA_ATTC_OPENPI_CAMERA")]
    pub openpi_camera: Vec<(String, String)>,
    /// openpi keys concatenated into the state, replacing the preset's (repeat, or comma list).
    #[arg(
        help_heading = "Network",
        long,
        value_name = "KEY",
        value_delimiter = ',',
        env = "VLA_ATTC_OPENPI_STATE"
    )]
    pub openpi_state: Vec<String>,
    /// The openpi key of the instruction, replacing the preset's (`prompt`).
    #[arg(
        help_heading = "Network",
        long,
        value_name = "KEY",
        env = "VLA_ATTC_OPENPI_PROMPT"
    )]
    pub openpi_prompt: Option<String>,
    /// Model jobs that may wait in the queue; more are refused with RESOURCE_EXHAUSTED.
    #[arg(help_heading = "Limits", long, value_name = "N", default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..),
          env = "VLA_ATTC_QUEUE_CAPACITY")]
    pub queue_capacity: u32,
    /// Milliseconds a prefilled context lives after its last use.
    #[arg(help_heading = "Limits", long, value_name = "MS", default_value_t = 30_000, value_parser = clap::value_parser!(u64).range(1..),
          env = "VLA_ATTC_CONTEXT_TTL_MS")]
    pub context_ttl_ms: u64,
    /// Bytes all prefilled contexts may hold together; the least recently used are evicted.
    #[arg(help_heading = "Limits", long, value_name = "BYTES", default_value_t = 4 << 30, env = "VLA_ATTC_CONTEXT_BUDGET_BYTES")]
    pub context_budget_bytes: u64,
    /// Largest gRPC request or response message, in bytes.
    #[arg(help_heading = "Limits", long, value_name = "BYTES", default_value_t = 16 << 20, value_parser = clap::value_parser!(u32).range(1024..),
          env = "VLA_ATTC_MAX_MESSAGE_BYTES")]
    pub max_message_bytes: u32,
    /// Clutch calibration file (written by `vla-attc calibrate`); needed for percentiles.
    /// Without it and without --model, a demo calibration is computed at start.
    #[arg(
        help_heading = "Clutch and critic",
        long,
        value_name = "FILE",
        env = "VLA_ATTC_CALIBRATION"
    )]
    pub calibration: Option<PathBuf>,
    /// Relative Action Critic directory (config.json + model.safetensors) made for --model;
    /// enables the CRITIC selector and Compare. Without it and without --model, a random
    /// demo critic is made at start.
    #[arg(
        help_heading = "Clutch and critic",
        long,
        value_name = "DIR",
        env = "VLA_ATTC_CRITIC"
    )]
    pub critic: Option<PathBuf>,
    /// Percentile of the calibration that AUTO uses when a request names none (0..=100).
    #[arg(
        help_heading = "Clutch and critic",
        long,
        value_name = "P",
        default_value_t = 80.0,
        env = "VLA_ATTC_DEFAULT_PERCENTILE"
    )]
    pub default_percentile: f32,
    /// Threshold AUTO uses when neither the request nor a calibration gives one (>= 0).
    #[arg(
        help_heading = "Clutch and critic",
        long,
        value_name = "U",
        env = "VLA_ATTC_DEFAULT_THRESHOLD"
    )]
    pub default_threshold: Option<f32>,
    /// Serve TLS with this certificate chain (PEM, leaf first); needs --tls-key.
    #[arg(
        long,
        value_name = "FILE",
        requires = "tls_key",
        env = "VLA_ATTC_TLS_CERT",
        help_heading = "Security"
    )]
    pub tls_cert: Option<PathBuf>,
    /// Private key (PEM) of --tls-cert; needs --tls-cert.
    #[arg(
        long,
        value_name = "FILE",
        requires = "tls_cert",
        env = "VLA_ATTC_TLS_KEY",
        help_heading = "Security"
    )]
    pub tls_key: Option<PathBuf>,
    /// CA certificate(s) (PEM) that client certificates must be signed by: turns on mTLS
    /// (clients without such a certificate are refused); needs --tls-cert.
    #[arg(
        long,
        value_name = "FILE",
        requires = "tls_cert",
        env = "VLA_ATTC_TLS_CLIENT_CA",
        help_heading = "Security"
    )]
    pub tls_client_ca: Option<PathBuf>,
    /// Bearer tokens, one per line (`TOKEN` or `NAME TOKEN`, `#` comments): every RPC
    /// except health then needs the metadata `authorization: Bearer <token>`.
    #[arg(
        long,
        value_name = "FILE",
        env = "VLA_ATTC_AUTH_TOKEN_FILE",
        help_heading = "Security"
    )]
    pub auth_token_file: Option<PathBuf>,
    /// Seconds in-flight requests and open streams get to finish after SIGTERM / Ctrl-C.
    #[arg(
        help_heading = "Operation",
        long,
        value_name = "SECONDS",
        default_value_t = 10.0,
        env = "VLA_ATTC_SHUTDOWN_GRACE"
    )]
    pub shutdown_grace: f64,
    /// A TOML file with `serve` settings: keys are the flag names (`queue-capacity = 8`,
    /// `listen = "0.0.0.0:50051"`). Precedence: command line, then `VLA_ATTC_*`, then this
    /// file, then the defaults.
    #[arg(
        help_heading = "Operation",
        long,
        value_name = "FILE",
        env = "VLA_ATTC_CONFIG"
    )]
    pub config: Option<PathBuf>,
}

/// Policy family for `make-tiny`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum KindArg {
    Pi0,
    Pi05,
}

/// Size preset for `make-tiny`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PresetArg {
    /// Fixture-sized (64-wide Gemma, 32-wide SigLIP): for tests.
    Tiny,
    /// PI0 proportions at 1/4 width and 1/3 depth: the performance yardstick.
    Bench,
    /// The real PI0 shapes (~3.5B parameters, a 7 GB bf16 file): for GPU timing.
    Full,
}

/// Flags of `make-tiny`.
#[derive(Debug, Args)]
pub struct MakeTinyArgs {
    /// Policy family.
    #[arg(long, value_enum, default_value_t = KindArg::Pi0, env = "VLA_ATTC_KIND")]
    pub kind: KindArg,
    /// Size preset.
    #[arg(long, value_enum, default_value_t = PresetArg::Tiny, env = "VLA_ATTC_PRESET")]
    pub preset: PresetArg,
    /// Seed of the random weights and statistics.
    #[arg(long, value_name = "S", default_value_t = 0, env = "VLA_ATTC_SEED")]
    pub seed: u64,
    /// Output directory.
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_OUT")]
    pub out: PathBuf,
    /// Write a random critic matched to the base checkpoint in --model instead.
    #[arg(long, env = "VLA_ATTC_CRITIC")]
    pub critic: bool,
    /// The base checkpoint a --critic is made for (required with --critic).
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_MODEL")]
    pub model: Option<PathBuf>,
    /// Width of a --critic.
    #[arg(long, value_name = "D", default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..),
          env = "VLA_ATTC_D_MODEL")]
    pub d_model: u32,
}

impl From<KindArg> for PolicyKind {
    fn from(k: KindArg) -> Self {
        match k {
            KindArg::Pi0 => PolicyKind::Pi0,
            KindArg::Pi05 => PolicyKind::Pi05,
        }
    }
}

impl From<PresetArg> for Preset {
    fn from(p: PresetArg) -> Self {
        match p {
            PresetArg::Tiny => Preset::Tiny,
            PresetArg::Bench => Preset::Bench,
            PresetArg::Full => Preset::Full,
        }
    }
}

impl Cli {
    /// Parses the process's arguments, with `serve --config FILE` merged in (see
    /// [`Cli::try_parse_with_config`]); exits with clap's message on an error.
    pub fn parse_args() -> Cli {
        match Cli::try_parse_with_config(std::env::args_os().collect()) {
            Ok(cli) => cli,
            Err(e) => {
                if let Some(clap) = e.downcast_ref::<clap::Error>() {
                    clap.exit();
                }
                eprintln!("error: {e:#}");
                std::process::exit(2);
            }
        }
    }

    /// Parses `args`; for `serve --config FILE`, every key of the TOML file that is not
    /// already set on the command line or through its `VLA_ATTC_*` variable is added as
    /// that flag. Unknown keys and values of the wrong type are errors naming the key.
    pub fn try_parse_with_config(args: Vec<std::ffi::OsString>) -> anyhow::Result<Cli> {
        use clap::parser::ValueSource;
        use clap::{CommandFactory, FromArgMatches};

        let matches = Cli::command().try_get_matches_from(args.clone())?;
        let Some(("serve", serve)) = matches.subcommand() else {
            return Ok(Cli::from_arg_matches(&matches)?);
        };
        let Some(file) = serve.get_one::<PathBuf>("config") else {
            return Ok(Cli::from_arg_matches(&matches)?);
        };
        let text = std::fs::read_to_string(file)
            .with_context(|| format!("cannot read --config {}", file.display()))?;
        let table: toml::Table = toml::from_str(&text)
            .with_context(|| format!("--config {}: not valid TOML", file.display()))?;
        let command = Cli::command();
        let serve_cmd = command
            .find_subcommand("serve")
            .context("no serve subcommand")?;
        let mut extra: Vec<std::ffi::OsString> = Vec::new();
        for (key, value) in &table {
            let id = key.replace('-', "_");
            let known = serve_cmd
                .get_arguments()
                .any(|a| a.get_id().as_str() == id && a.get_long().is_some());
            if !known || id == "config" {
                anyhow::bail!(
                    "--config {}: unknown key `{key}` (keys are serve's flag names)",
                    file.display()
                );
            }
            if matches!(
                serve.value_source(&id),
                Some(ValueSource::CommandLine | ValueSource::EnvVariable)
            ) {
                continue;
            }
            let flag = format!("--{}", id.replace('_', "-"));
            let text = match value {
                toml::Value::String(v) => v.clone(),
                toml::Value::Integer(v) => v.to_string(),
                toml::Value::Float(v) => v.to_string(),
                toml::Value::Boolean(true) => {
                    extra.push(flag.into());
                    continue;
                }
                toml::Value::Boolean(false) => continue,
                _ => anyhow::bail!(
                    "--config {}: key `{key}` must be a string, number or boolean",
                    file.display()
                ),
            };
            extra.push(format!("{flag}={text}").into());
        }
        // `serve` is the last subcommand, so its flags can follow the given ones.
        let mut all = args;
        all.extend(extra);
        Cli::try_parse_from(all).with_context(|| format!("in --config {}", file.display()))
    }
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    init_logging(cli.log_format);
    match cli.command {
        Command::Serve(args) => runtime()?.block_on(serve(args)),
        Command::Loadtest(args) => runtime()?.block_on(load::loadtest(args)),
        Command::Calibrate(args) => runtime()?.block_on(jobs::calibrate(args)),
        Command::Curate(args) => runtime()?.block_on(jobs::curate(args)),
        Command::TrainCritic(args) => runtime()?.block_on(jobs::train_critic(args)),
        Command::EvalCritic(args) => runtime()?.block_on(jobs::eval_critic(args)),
        Command::Demo(args) => runtime()?.block_on(load::demo(args)),
        Command::Parity(args) => {
            let report = crate::jobs::parity::run(&args.model, args.placement.resolve()?)?;
            if args.json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!("{}", report.table());
            }
            anyhow::ensure!(
                report.passed,
                "parity: over the budget (max {:.0e}, mean {:.0e})",
                report.budget_max,
                report.budget_mean
            );
            Ok(())
        }
        Command::MakeTiny(args) if args.critic => {
            let Some(model) = &args.model else {
                anyhow::bail!("make-tiny --critic needs --model BASE_DIR");
            };
            let policy = Policy::load(model, &LoadOptions::default())
                .with_context(|| format!("cannot load the base model {}", model.display()))?;
            Critic::write_random(&policy, args.d_model as usize, args.seed, &args.out)
                .with_context(|| format!("cannot write a critic to {}", args.out.display()))?;
            println!("{}", args.out.display());
            Ok(())
        }
        Command::MakeTiny(args) => {
            let opts = MakeTinyOptions {
                kind: args.kind.into(),
                preset: args.preset.into(),
                seed: args.seed,
                out: args.out.clone(),
            };
            make_tiny::write_checkpoint(&opts)
                .with_context(|| format!("cannot write a checkpoint to {}", args.out.display()))?;
            println!("{}", args.out.display());
            Ok(())
        }
    }
}

/// Flags of `parity`.
#[derive(Debug, Args)]
pub struct ParityArgs {
    /// Checkpoint directory holding golden_io.safetensors and golden_meta.json.
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_MODEL")]
    pub model: PathBuf,
    #[command(flatten)]
    pub placement: PlacementArgs,
    /// One JSON object instead of the table.
    #[arg(long, env = "VLA_ATTC_JSON")]
    pub json: bool,
}

/// Where the model runs: `--device` and `--dtype`, resolved once at start.
#[derive(Debug, Clone, Args)]
pub struct PlacementArgs {
    /// Device the model runs on: cpu, cuda or cuda:N (CUDA needs a build with
    /// `--features cuda`). The sampling noise is drawn on the host either way, so a seed
    /// gives the same samples on every device.
    #[arg(
        help_heading = "Model",
        long,
        value_name = "DEVICE",
        default_value = "cpu",
        env = "VLA_ATTC_DEVICE"
    )]
    pub device: String,
    /// Compute dtype: f32, or bf16 on a CUDA device (LeRobot's mixed rule: the VLM and
    /// expert matrices in bf16; SigLIP, the projector, norms and the small projections f32).
    #[arg(
        help_heading = "Model",
        long,
        value_name = "DTYPE",
        default_value = "f32",
        env = "VLA_ATTC_DTYPE"
    )]
    pub dtype: String,
}

impl PlacementArgs {
    /// Opens the device and checks the dtype against it; logs the result once.
    pub fn resolve(&self) -> anyhow::Result<Placement> {
        let precision = Precision::parse(&self.dtype)?;
        let device = Placement::device(&self.device)?;
        if device.is_cpu() && precision != Precision::F32 {
            anyhow::bail!(
                "--dtype {}: on CPU the model computes in f32 whatever the checkpoint stores; \
                 bf16 is for --device cuda[:N]",
                self.dtype
            );
        }
        let placement = Placement { device, precision };
        tracing::info!(placement = %placement.describe(), "model placement");
        Ok(placement)
    }
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("vla-attc-io")
        .build()
        .context("cannot start the async runtime")
}

/// The loader of the embedded demo model: a tiny PI0 checkpoint with random weights (seed
/// 0) written to a temporary directory, loaded, and the directory deleted.
pub fn demo_model(
    placement: Placement,
) -> anyhow::Result<impl FnOnce() -> Result<Policy, ModelError> + Send + 'static> {
    let dir = tempfile::Builder::new()
        .prefix("vla-attc-demo-")
        .tempdir()
        .context("cannot make a temporary directory for the demo model")?;
    Ok(move || {
        make_tiny::write_checkpoint(&MakeTinyOptions {
            kind: PolicyKind::Pi0,
            preset: Preset::Tiny,
            seed: 0,
            out: dir.path().to_path_buf(),
        })?;
        // `dir` is dropped (deleted) once the weights are in memory.
        Policy::load(
            dir.path(),
            &LoadOptions {
                tokenizer: None,
                placement,
            },
        )
    })
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr);
    // A second init (e.g. `run` called twice in one process) keeps the first subscriber.
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
}

async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    // Paths and numbers only: token values live in the token file and are never read here.
    tracing::info!("effective configuration: {args:?}");
    let ServeArgs {
        model,
        tokenizer,
        placement,
        listen,
        metrics_listen,
        openpi_listen,
        openpi_preset,
        openpi_camera,
        openpi_state,
        openpi_prompt,
        queue_capacity,
        context_ttl_ms,
        context_budget_bytes,
        max_message_bytes,
        calibration,
        critic,
        default_percentile,
        default_threshold,
        tls_cert,
        tls_key,
        tls_client_ca,
        auth_token_file,
        shutdown_grace,
        config: _,
    } = args;
    if !(shutdown_grace.is_finite() && shutdown_grace >= 0.0) {
        anyhow::bail!("--shutdown-grace must be finite and >= 0, got {shutdown_grace}");
    }
    if !(0.0..=100.0).contains(&default_percentile) {
        anyhow::bail!("--default-percentile must be in 0..=100, got {default_percentile}");
    }
    if let Some(t) = default_threshold.filter(|t| !(t.is_finite() && *t >= 0.0)) {
        anyhow::bail!("--default-threshold must be finite and >= 0, got {t}");
    }
    let calibration = match calibration {
        Some(path) => {
            let cal = Calibration::load(&path)
                .with_context(|| format!("cannot load --calibration {}", path.display()))?;
            tracing::info!(
                observations = cal.num_observations,
                model = %cal.model,
                "loaded calibration {}",
                path.display()
            );
            Some(cal)
        }
        None => None,
    };
    let demo_calibration =
        (model.is_none() && calibration.is_none()).then(DemoCalibration::default);
    let critic = match (critic, &model) {
        (Some(dir), _) => Some(CriticSource::Dir(dir)),
        (None, None) => Some(CriticSource::Random {
            d_model: 64,
            seed: 0,
        }),
        (None, Some(_)) => None,
    };
    let config = ServerConfig {
        engine: EngineConfig {
            queue_capacity: queue_capacity as usize,
            context_ttl: Duration::from_millis(context_ttl_ms),
            context_budget_bytes: usize::try_from(context_budget_bytes).unwrap_or(usize::MAX),
            calibration,
            demo_calibration,
            default_percentile: Some(default_percentile),
            default_threshold,
            critic,
            ..EngineConfig::default()
        },
        max_message_bytes: max_message_bytes as usize,
        shutdown_grace: Duration::from_secs_f64(shutdown_grace),
        tls: security_tls(tls_cert, tls_key, tls_client_ca)?,
        auth: match auth_token_file {
            Some(path) => Some(Arc::new(
                AuthTokens::load(&path).context("cannot load --auth-token-file")?,
            )),
            None => None,
        },
        metrics_listen: match metrics_listen.as_str() {
            "off" => None,
            addr => Some(
                tokio::net::lookup_host(addr)
                    .await
                    .ok()
                    .and_then(|mut a| a.next())
                    .with_context(|| format!("--metrics-listen {addr} is not an address"))?,
            ),
        },
        openpi_listen: match openpi_listen {
            None => None,
            Some(addr) => Some(
                tokio::net::lookup_host(addr.as_str())
                    .await
                    .ok()
                    .and_then(|mut a| a.next())
                    .with_context(|| format!("--openpi-listen {addr} is not an address"))?,
            ),
        },
        openpi: crate::openpi::OpenpiOptions {
            preset: openpi_preset,
            cameras: openpi_camera,
            state: openpi_state,
            prompt: openpi_prompt,
        },
    };
    let listener = TcpListener::bind(&listen)
        .await
        .with_context(|| format!("cannot listen on {listen}"))?;
    let placement = placement.resolve()?;
    let opts = LoadOptions {
        tokenizer,
        placement: placement.clone(),
    };
    let handle = match model {
        Some(dir) => {
            tracing::info!("loading the model from {}", dir.display());
            server::start(listener, config, move || Policy::load(&dir, &opts)).await?
        }
        None => {
            tracing::warn!(
                "DEMO MODEL: no --model given, so this server makes and serves a tiny PI0 \
                 checkpoint with RANDOM weights. Its actions are meaningless; pass --model \
                 DIR to serve a real policy."
            );
            server::start(listener, config, demo_model(placement)?).await?
        }
    };
    let trigger = handle.shutdown_trigger();
    tokio::spawn(async move {
        crate::shutdown::signal().await;
        tracing::info!("shutdown signal received");
        trigger.trigger();
    });
    handle.wait().await?;
    tracing::info!("stopped");
    Ok(())
}

/// The TLS files of `serve` (clap already refused one of cert/key without the other).
fn security_tls(
    cert: Option<PathBuf>,
    key: Option<PathBuf>,
    client_ca: Option<PathBuf>,
) -> anyhow::Result<Option<TlsFiles>> {
    match (cert, key, client_ca) {
        (Some(cert), Some(key), client_ca) => Ok(Some(TlsFiles {
            cert,
            key,
            client_ca,
        })),
        (None, None, None) => Ok(None),
        _ => anyhow::bail!("--tls-cert and --tls-key go together (and --tls-client-ca needs them)"),
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    use super::*;

    #[test]
    fn the_command_line_is_well_formed() {
        Cli::command().debug_assert();
    }

    #[test]
    fn serve_defaults() {
        let cli = Cli::try_parse_from(["vla-attc", "serve"]).unwrap();
        let Command::Serve(s) = cli.command else {
            panic!()
        };
        assert_eq!(s.listen, "0.0.0.0:50051");
        assert_eq!(s.metrics_listen, "0.0.0.0:9090");
        assert_eq!(s.queue_capacity, 64);
        assert_eq!(s.context_ttl_ms, 30_000);
        assert_eq!(s.max_message_bytes, 16 << 20);
        assert!(s.model.is_none());
        assert!(s.calibration.is_none());
        assert_eq!(s.default_percentile, 80.0);
        assert!(s.default_threshold.is_none());
        assert!(s.critic.is_none());
        assert!(s.openpi_listen.is_none());
        assert_eq!(s.openpi_preset, crate::openpi::Preset::Libero);
    }

    #[test]
    fn serve_openpi_flags() {
        let cli = Cli::try_parse_from([
            "vla-attc",
            "serve",
            "--openpi-listen",
            "127.0.0.1:0",
            "--openpi-preset",
            "aloha",
            "--openpi-camera",
            "images/top=base_0_rgb,wrist=left_wrist_0_rgb",
            "--openpi-state",
            "qpos",
        ])
        .unwrap();
        let Command::Serve(s) = cli.command else {
            panic!()
        };
        assert_eq!(s.openpi_listen.as_deref(), Some("127.0.0.1:0"));
        assert_eq!(s.openpi_preset, crate::openpi::Preset::Aloha);
        assert_eq!(s.openpi_camera.len(), 2);
        assert_eq!(s.openpi_state, vec!["qpos".to_string()]);
        assert!(Cli::try_parse_from(["vla-attc", "serve", "--openpi-preset", "x"]).is_err());
    }

    #[test]
    fn a_config_file_fills_what_flags_and_env_leave_unset() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("serve.toml");
        std::fs::write(
            &file,
            "queue-capacity = 8\nlisten = \"127.0.0.1:7000\"\ncontext_ttl_ms = 1234\n\
             default-percentile = 90.5\n",
        )
        .unwrap();
        let args = |extra: &[&str]| {
            let mut v: Vec<std::ffi::OsString> = ["vla-attc", "serve", "--config"]
                .iter()
                .map(Into::into)
                .collect();
            v.push(file.clone().into());
            v.extend(extra.iter().map(Into::into));
            v
        };
        let Command::Serve(s) = Cli::try_parse_with_config(args(&["--listen", "0.0.0.0:1"]))
            .unwrap()
            .command
        else {
            panic!()
        };
        assert_eq!(s.queue_capacity, 8);
        assert_eq!(s.context_ttl_ms, 1234);
        assert_eq!(s.default_percentile, 90.5);
        assert_eq!(s.listen, "0.0.0.0:1", "the command line wins over the file");

        std::fs::write(&file, "queue-capacity = 8\nno-such-flag = 1\n").unwrap();
        let e = Cli::try_parse_with_config(args(&[])).unwrap_err();
        assert!(
            format!("{e:#}").contains("unknown key `no-such-flag`"),
            "{e:#}"
        );
        std::fs::write(&file, "queue-capacity = 0\n").unwrap();
        let e = Cli::try_parse_with_config(args(&[])).unwrap_err();
        assert!(format!("{e:#}").contains("queue-capacity"), "{e:#}");
        std::fs::write(&file, "queue-capacity = [1]\n").unwrap();
        let e = Cli::try_parse_with_config(args(&[])).unwrap_err();
        assert!(
            format!("{e:#}").contains("`queue-capacity` must be"),
            "{e:#}"
        );
    }

    #[test]
    fn critic_flags() {
        let cli = Cli::try_parse_from(["vla-attc", "serve", "--critic", "/tmp/c"]).unwrap();
        let Command::Serve(s) = cli.command else {
            panic!()
        };
        assert_eq!(s.critic, Some(PathBuf::from("/tmp/c")));
        let cli = Cli::try_parse_from([
            "vla-attc",
            "make-tiny",
            "--critic",
            "--model",
            "/tmp/m",
            "--out",
            "/tmp/c",
            "--d-model",
            "32",
        ])
        .unwrap();
        let Command::MakeTiny(m) = cli.command else {
            panic!()
        };
        assert!(m.critic);
        assert_eq!(m.model, Some(PathBuf::from("/tmp/m")));
        assert_eq!(m.d_model, 32);
    }

    #[test]
    fn device_and_dtype_resolve_once_with_errors_naming_the_flag() {
        let placement = |extra: &[&str]| {
            let mut argv = vec!["vla-attc", "serve"];
            argv.extend_from_slice(extra);
            let Command::Serve(s) = Cli::try_parse_from(argv).unwrap().command else {
                panic!()
            };
            s.placement.resolve()
        };
        let p = placement(&[]).unwrap();
        assert!(p.device.is_cpu());
        assert_eq!(p.precision, Precision::F32);
        let e = placement(&["--dtype", "bf16"]).unwrap_err().to_string();
        assert!(e.contains("--dtype bf16") && e.contains("f32"), "{e}");
        let e = placement(&["--dtype", "f16"]).unwrap_err().to_string();
        assert!(e.contains("--dtype") && e.contains("f32, bf16"), "{e}");
        let e = placement(&["--device", "tpu"]).unwrap_err().to_string();
        assert!(e.contains("--device") && e.contains("cuda:N"), "{e}");
        if !candle_core::utils::cuda_is_available() {
            let e = placement(&["--device", "cuda:0"]).unwrap_err().to_string();
            assert!(e.contains("--features cuda"), "{e}");
        }
        // The jobs take the same flags.
        let cli = Cli::try_parse_from([
            "vla-attc",
            "calibrate",
            "--model",
            "/m",
            "--dataset",
            "/d",
            "--out",
            "/o",
            "--device",
            "cuda:1",
            "--dtype",
            "bf16",
        ])
        .unwrap();
        let Command::Calibrate(c) = cli.command else {
            panic!()
        };
        assert_eq!(c.input.placement.device, "cuda:1");
        assert_eq!(c.input.placement.dtype, "bf16");
    }

    #[test]
    fn serve_clutch_flags() {
        let cli = Cli::try_parse_from([
            "vla-attc",
            "serve",
            "--calibration",
            "/tmp/cal.json",
            "--default-percentile",
            "90",
            "--default-threshold",
            "0.5",
        ])
        .unwrap();
        let Command::Serve(s) = cli.command else {
            panic!()
        };
        assert_eq!(s.calibration, Some(PathBuf::from("/tmp/cal.json")));
        assert_eq!(s.default_percentile, 90.0);
        assert_eq!(s.default_threshold, Some(0.5));
    }

    #[test]
    fn serve_security_flags() {
        let cli = Cli::try_parse_from([
            "vla-attc",
            "serve",
            "--tls-cert",
            "/tmp/c.pem",
            "--tls-key",
            "/tmp/k.pem",
            "--tls-client-ca",
            "/tmp/ca.pem",
            "--auth-token-file",
            "/tmp/tokens",
        ])
        .unwrap();
        let Command::Serve(s) = cli.command else {
            panic!()
        };
        assert_eq!(s.tls_cert, Some(PathBuf::from("/tmp/c.pem")));
        assert_eq!(s.tls_key, Some(PathBuf::from("/tmp/k.pem")));
        assert_eq!(s.tls_client_ca, Some(PathBuf::from("/tmp/ca.pem")));
        assert_eq!(s.auth_token_file, Some(PathBuf::from("/tmp/tokens")));
        for args in [
            &["--tls-cert", "/tmp/c.pem"][..],
            &["--tls-key", "/tmp/k.pem"],
            &["--tls-client-ca", "/tmp/ca.pem"],
            &["--tls-client-ca", "/tmp/ca.pem", "--tls-key", "/tmp/k.pem"],
        ] {
            let argv = ["vla-attc", "serve"].iter().chain(args);
            assert!(Cli::try_parse_from(argv).is_err(), "{args:?} was accepted");
        }
    }

    #[test]
    fn make_tiny_flags() {
        let cli = Cli::try_parse_from([
            "vla-attc",
            "make-tiny",
            "--kind",
            "pi05",
            "--preset",
            "bench",
            "--seed",
            "3",
            "--out",
            "/tmp/x",
        ])
        .unwrap();
        let Command::MakeTiny(m) = cli.command else {
            panic!()
        };
        assert_eq!(m.kind, KindArg::Pi05);
        assert_eq!(m.preset, PresetArg::Bench);
        assert_eq!(m.seed, 3);
        assert_eq!(m.out, PathBuf::from("/tmp/x"));
    }
}
