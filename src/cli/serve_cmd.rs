//! `vla-attc serve`: its flags and turning them into a [`ServerConfig`].

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use tokio::net::TcpListener;

use super::placement::{demo_model, PlacementArgs};
use super::serve::{self as server, ServerConfig};
use crate::api::server::GrpcLimits;
use crate::auth::{AuthTokens, TlsFiles};
use crate::engine::{
    AdmissionLimits, CriticSource, DemoCalibration, EngineConfig, Limits, SchedulerConfig,
};
use crate::method::calibration::{Calibration, ClutchDefaults};
use crate::model::{LoadOptions, Policy, PolicyKind};
use crate::telemetry::http::{HttpLimits, MetricsListenerOptions};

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
    /// is logged); `off` serves no metrics. Loopback by default (no auth on this port):
    /// `0.0.0.0:9090` exposes it to a scraper on the network.
    #[arg(
        help_heading = "Network",
        long,
        value_name = "ADDR",
        default_value = "127.0.0.1:9090",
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
    /// Connections the openpi port holds at once (websocket sessions included); the next
    /// one is closed at once.
    #[arg(help_heading = "Limits", long, value_name = "N",
          default_value_t = crate::openpi::server::DEFAULT_MAX_CONNECTIONS as u32,
          value_parser = clap::value_parser!(u32).range(1..), env = "VLA_ATTC_OPENPI_MAX_CONNECTIONS")]
    pub openpi_max_connections: u32,
    /// Connections the metrics port holds at once; the next one is closed at once.
    #[arg(help_heading = "Limits", long, value_name = "N",
          default_value_t = crate::telemetry::http::DEFAULT_METRICS_MAX_CONNECTIONS as u32,
          value_parser = clap::value_parser!(u32).range(1..), env = "VLA_ATTC_METRICS_MAX_CONNECTIONS")]
    pub metrics_max_connections: u32,
    /// Seconds an HTTP request head may take to arrive on the openpi and metrics ports,
    /// from when the server waits for it (slowloris and idle keep-alive connections close).
    #[arg(help_heading = "Limits", long, value_name = "SECONDS",
          default_value_t = crate::telemetry::http::DEFAULT_HEADER_READ_TIMEOUT.as_secs_f64(),
          env = "VLA_ATTC_HTTP_HEADER_TIMEOUT")]
    pub http_header_timeout: f64,
    /// Seconds an HTTP connection (not yet a websocket) on the openpi and metrics ports may
    /// move no byte before it is closed.
    #[arg(help_heading = "Limits", long, value_name = "SECONDS",
          default_value_t = crate::telemetry::http::DEFAULT_IDLE_TIMEOUT.as_secs_f64(),
          env = "VLA_ATTC_HTTP_IDLE_TIMEOUT")]
    pub http_idle_timeout: f64,
    /// Model jobs that may wait in the queue; more are refused with RESOURCE_EXHAUSTED.
    #[arg(help_heading = "Limits", long, value_name = "N", default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..),
          env = "VLA_ATTC_QUEUE_CAPACITY")]
    pub queue_capacity: u32,
    /// Requests the server holds at once (Prefill / Sample / Act / Compare and Control
    /// steps, every front end), counted before any image is decoded; more are refused with
    /// RESOURCE_EXHAUSTED at once.
    #[arg(help_heading = "Limits", long, value_name = "N", default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..),
          env = "VLA_ATTC_MAX_IN_FLIGHT")]
    pub max_in_flight: u32,
    /// Bytes the requests in flight may hold together (their observations as received and
    /// the model input they become); with the decode permits this bounds the memory
    /// requests can take (docs/API.md#memory-per-request).
    #[arg(help_heading = "Limits", long, value_name = "BYTES", default_value_t = 96 << 20, value_parser = clap::value_parser!(u64).range(1..),
          env = "VLA_ATTC_MAX_IN_FLIGHT_BYTES")]
    pub max_in_flight_bytes: u64,
    /// Requests one caller (its token identity, else its address) may have in flight; its
    /// share of --max-in-flight-bytes is the same fraction.
    #[arg(help_heading = "Limits", long, value_name = "N", default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..),
          env = "VLA_ATTC_MAX_IN_FLIGHT_PER_CALLER")]
    pub max_in_flight_per_caller: u32,
    /// Milliseconds a prefilled context lives after its last use.
    #[arg(help_heading = "Limits", long, value_name = "MS", default_value_t = 30_000, value_parser = clap::value_parser!(u64).range(1..),
          env = "VLA_ATTC_CONTEXT_TTL_MS")]
    pub context_ttl_ms: u64,
    /// Bytes all prefilled contexts may hold together; the least recently used are evicted.
    #[arg(help_heading = "Limits", long, value_name = "BYTES", default_value_t = 4 << 30, env = "VLA_ATTC_CONTEXT_BUDGET_BYTES")]
    pub context_budget_bytes: u64,
    /// Bytes the contexts of one caller (its token identity; its address without auth) may
    /// hold; past it that caller's own least recently used contexts are evicted.
    #[arg(help_heading = "Limits", long, value_name = "BYTES", default_value_t = 1 << 30, env = "VLA_ATTC_CONTEXT_QUOTA_BYTES")]
    pub context_quota_bytes: u64,
    /// Largest gRPC request or response message, in bytes.
    #[arg(help_heading = "Limits", long, value_name = "BYTES", default_value_t = 16 << 20, value_parser = clap::value_parser!(u32).range(1024..),
          env = "VLA_ATTC_MAX_MESSAGE_BYTES")]
    pub max_message_bytes: u32,
    /// gRPC connections open at once; a connection past it is closed as it is accepted.
    #[arg(help_heading = "Limits", long, value_name = "N", default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..),
          env = "VLA_ATTC_GRPC_MAX_CONNECTIONS")]
    pub grpc_max_connections: u32,
    /// Calls (streams) one gRPC connection may have open at once (HTTP/2
    /// SETTINGS_MAX_CONCURRENT_STREAMS); a client queues the rest.
    #[arg(help_heading = "Limits", long, value_name = "N", default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..),
          env = "VLA_ATTC_GRPC_MAX_STREAMS")]
    pub grpc_max_streams: u32,
    /// Seconds between HTTP/2 PINGs on each gRPC connection (0: none). With
    /// --keepalive-timeout it bounds how long a dead peer's Control stream holds its session.
    #[arg(
        help_heading = "Limits",
        long,
        value_name = "SECONDS",
        default_value_t = 20.0,
        env = "VLA_ATTC_KEEPALIVE_INTERVAL"
    )]
    pub keepalive_interval: f64,
    /// Seconds a PING may go unanswered before the connection is closed (its calls and
    /// streams end).
    #[arg(
        help_heading = "Limits",
        long,
        value_name = "SECONDS",
        default_value_t = 10.0,
        env = "VLA_ATTC_KEEPALIVE_TIMEOUT"
    )]
    pub keepalive_timeout: f64,
    /// Prefix tokens one scheduler iteration may prefill together (at least one
    /// observation runs). Default: 4096 on CUDA; 1 on CPU, i.e. one observation per
    /// iteration: there a batched prefill costs each observation what it costs alone, so
    /// batching only makes the iterations the other robots' steps wait between longer and
    /// holds several observations' activations at once (docs/MODEL.md).
    #[arg(help_heading = "Scheduler", long, value_name = "TOKENS", value_parser = clap::value_parser!(u32).range(1..),
          env = "VLA_ATTC_MAX_BATCH_PREFILL_TOKENS")]
    pub max_batch_prefill_tokens: Option<u32>,
    /// Rows one Euler step holds when base rows and deliberation rows compete (base rows
    /// go first; an iteration without base rows takes every deliberation).
    #[arg(help_heading = "Scheduler", long, value_name = "ROWS", default_value_t = 16, value_parser = clap::value_parser!(u32).range(1..),
          env = "VLA_ATTC_MAX_BATCH_ROWS")]
    pub max_batch_rows: u32,
    /// Times in a row ready work may be left out of an iteration before it goes first
    /// (the fairness bound).
    #[arg(
        help_heading = "Scheduler",
        long,
        value_name = "N",
        default_value_t = 4,
        env = "VLA_ATTC_MAX_WAIT_ITERATIONS"
    )]
    pub max_wait_iterations: u32,
    /// Milliseconds after its arrival by which a request is due at the latest: the
    /// scheduler serves earliest due first, a deadline counting when it is tighter; so
    /// requests without a deadline (openpi, Control) and with lax ones share the model
    /// first come, first served.
    #[arg(help_heading = "Scheduler", long, value_name = "MS", default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..),
          env = "VLA_ATTC_DUE_WITHIN_MS")]
    pub due_within_ms: u64,
    /// Decoded pixels (width x height, summed over the images) one observation may need;
    /// checked from the headers before anything is decoded.
    #[arg(help_heading = "Limits", long, value_name = "PIXELS", default_value_t = 1 << 23, value_parser = clap::value_parser!(u64).range(1..),
          env = "VLA_ATTC_MAX_DECODED_PIXELS")]
    pub max_decoded_pixels: u64,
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

/// `--max-batch-prefill-tokens`, or its default: one observation per iteration on CPU (a
/// budget of 1 token: at least one observation always runs), 4096 tokens on CUDA.
pub(super) fn prefill_token_budget(flag: Option<u32>, on_cpu: bool) -> u32 {
    flag.unwrap_or(if on_cpu { 1 } else { 4096 })
}

pub(crate) async fn serve(args: ServeArgs) -> anyhow::Result<()> {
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
        openpi_max_connections,
        metrics_max_connections,
        http_header_timeout,
        http_idle_timeout,
        queue_capacity,
        max_in_flight,
        max_in_flight_bytes,
        max_in_flight_per_caller,
        context_ttl_ms,
        context_budget_bytes,
        context_quota_bytes,
        max_message_bytes,
        grpc_max_connections,
        grpc_max_streams,
        keepalive_interval,
        keepalive_timeout,
        max_batch_prefill_tokens,
        max_batch_rows,
        max_wait_iterations,
        due_within_ms,
        max_decoded_pixels,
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
    let placement = placement.resolve()?;
    let max_batch_prefill_tokens =
        prefill_token_budget(max_batch_prefill_tokens, placement.device.is_cpu());
    let http_timeout = |flag: &str, s: f64| {
        if s.is_finite() && s > 0.0 && s <= 86_400.0 {
            Ok(Duration::from_secs_f64(s))
        } else {
            Err(anyhow::anyhow!(
                "--{flag} must be in (0, 86400] seconds, got {s}"
            ))
        }
    };
    let http_limits = |max_connections: u32| -> anyhow::Result<HttpLimits> {
        Ok(HttpLimits {
            header_read_timeout: http_timeout("http-header-timeout", http_header_timeout)?,
            idle_timeout: http_timeout("http-idle-timeout", http_idle_timeout)?,
            max_connections: max_connections as usize,
        })
    };
    // 0 turns the PINGs off; otherwise as the HTTP timeouts.
    let keepalive_interval = if keepalive_interval == 0.0 {
        None
    } else {
        Some(http_timeout("keepalive-interval", keepalive_interval)?)
    };
    let keepalive_timeout = http_timeout("keepalive-timeout", keepalive_timeout)?;
    let clutch_defaults = ClutchDefaults::new(Some(default_percentile), default_threshold)?;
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
            admission: AdmissionLimits {
                max_requests: max_in_flight as usize,
                max_bytes: usize::try_from(max_in_flight_bytes).unwrap_or(usize::MAX),
                per_caller: max_in_flight_per_caller as usize,
            },
            context_ttl: Duration::from_millis(context_ttl_ms),
            context_budget_bytes: usize::try_from(context_budget_bytes).unwrap_or(usize::MAX),
            context_quota_bytes: usize::try_from(context_quota_bytes).unwrap_or(usize::MAX),
            calibration,
            demo_calibration,
            clutch_defaults,
            critic,
            limits: Limits {
                max_decoded_pixels,
                ..Limits::default()
            },
            scheduler: SchedulerConfig {
                max_batch_prefill_tokens: max_batch_prefill_tokens as usize,
                max_batch_rows: max_batch_rows as usize,
                max_wait_iterations: max_wait_iterations as usize,
                due_within: Duration::from_millis(due_within_ms),
            },
            ..EngineConfig::default()
        },
        max_message_bytes: max_message_bytes as usize,
        grpc_limits: GrpcLimits {
            max_connections: grpc_max_connections as usize,
            max_concurrent_streams: grpc_max_streams,
            keepalive_interval,
            keepalive_timeout,
            ..GrpcLimits::default()
        },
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
        openpi_limits: http_limits(openpi_max_connections)?,
        metrics: MetricsListenerOptions {
            limits: http_limits(metrics_max_connections)?,
        },
    };
    let listener = TcpListener::bind(&listen)
        .await
        .with_context(|| format!("cannot listen on {listen}"))?;
    let opts = LoadOptions {
        tokenizer,
        placement: placement.clone(),
    };
    let handle = match model {
        Some(dir) => {
            if placement.device.is_cpu() {
                super::memory::preflight(&dir)?;
            }
            tracing::info!("loading the model from {}", dir.display());
            server::start(listener, config, move || Policy::load(&dir, &opts)).await?
        }
        None => {
            tracing::warn!(
                "DEMO MODEL: no --model given, so this server makes and serves a tiny PI0 \
                 checkpoint with RANDOM weights. Its actions are meaningless; pass --model \
                 DIR to serve a real policy."
            );
            server::start(listener, config, demo_model(PolicyKind::Pi0, placement)?).await?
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
