//! The serve command's composition: one [`Engine`] (loaded on its model thread), the gRPC
//! server ([`crate::api::server`]), the openpi endpoint ([`crate::openpi::server`]) and the
//! metrics listener ([`crate::telemetry::http`]), sharing one [`Metrics`] registry and one
//! [`Shutdown`].
//!
//! Invariants:
//! - Every listener is bound and serving before the model loads; until the engine is
//!   loaded and one dummy Act has run, gRPC health is NOT_SERVING, RPCs answer UNAVAILABLE
//!   and openpi connections are told to retry.
//! - A model that fails to load or warm up stops the server with that error.
//! - Shutdown: the trigger turns every front end away from new work; the gRPC server drains
//!   its in-flight work within the grace period; the metrics listener stops last.

use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use tokio::net::TcpListener;
use tokio::task::JoinHandle;

use crate::api::server::{self as grpc, GrpcError, GrpcLimits, GrpcOptions, GrpcServer};
use crate::auth::{AuthTokens, TlsFiles};
use crate::engine::error::EngineError;
use crate::engine::{Engine, EngineConfig};
use crate::model::{ModelError, Policy};
use crate::openpi::server::OpenpiServerOptions;
use crate::openpi::OpenpiOptions;
use crate::shutdown::{InFlight, Shutdown};
use crate::telemetry::http::{HttpLimits, MetricsListenerOptions};
use crate::telemetry::Metrics;

/// How to run the server.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub engine: EngineConfig,
    /// Largest request or response message in bytes.
    pub max_message_bytes: usize,
    /// How long in-flight RPCs may take to finish once shutdown begins.
    pub shutdown_grace: Duration,
    /// TLS (and mTLS with a client CA) for gRPC and openpi; `None` serves plaintext.
    pub tls: Option<TlsFiles>,
    /// Accepted tokens (gRPC and openpi); `None` turns auth off. Health never needs one.
    pub auth: Option<Arc<AuthTokens>>,
    /// Where to serve Prometheus `GET /metrics` (port 0 picks a free port); `None`: no
    /// metrics listener.
    pub metrics_listen: Option<SocketAddr>,
    /// Where to serve the openpi websocket protocol (port 0 picks a free port); `None`:
    /// no openpi listener. See [`crate::openpi`].
    pub openpi_listen: Option<SocketAddr>,
    /// How the openpi endpoint maps observation keys to the model.
    pub openpi: OpenpiOptions,
    /// The gRPC transport's connection and HTTP/2 limits.
    pub grpc_limits: GrpcLimits,
    /// The openpi port's HTTP limits (header read and idle timeouts, connection cap).
    pub openpi_limits: HttpLimits,
    /// The metrics listener's limits.
    pub metrics: MetricsListenerOptions,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            engine: EngineConfig::default(),
            max_message_bytes: 16 << 20,
            shutdown_grace: Duration::from_secs(10),
            tls: None,
            auth: None,
            metrics_listen: None,
            openpi_listen: None,
            openpi: OpenpiOptions::default(),
            grpc_limits: GrpcLimits::default(),
            openpi_limits: OpenpiServerOptions::default().limits,
            metrics: MetricsListenerOptions::default(),
        }
    }
}

/// Why the server stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot read the listener's address: {0}")]
    Listener(#[source] std::io::Error),
    #[error("cannot listen for metrics on {0}: {1}")]
    MetricsListener(SocketAddr, #[source] std::io::Error),
    #[error("cannot listen for openpi clients on {0}: {1}")]
    OpenpiListener(SocketAddr, #[source] std::io::Error),
    #[error("the model failed to start: {0}")]
    Engine(#[source] EngineError),
    #[error("the gRPC transport failed: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("the server task failed: {0}")]
    Task(#[from] tokio::task::JoinError),
    #[error(transparent)]
    Grpc(#[from] GrpcError),
    #[error(transparent)]
    Openpi(#[from] crate::openpi::server::OpenpiServeError),
    #[error("the model thread ended ({0}); restart the server")]
    ModelThread(String),
}

/// A running server.
pub struct ServerHandle {
    local_addr: SocketAddr,
    metrics_addr: Option<SocketAddr>,
    openpi_addr: Option<SocketAddr>,
    shutdown: Shutdown,
    engine: Arc<OnceLock<Engine>>,
    task: JoinHandle<Result<(), ServeError>>,
}

impl ServerHandle {
    /// The address the gRPC server accepts connections on.
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// The address `GET /metrics` is served on, if any.
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics_addr
    }

    /// The address the openpi websocket protocol is served on, if any.
    pub fn openpi_addr(&self) -> Option<SocketAddr> {
        self.openpi_addr
    }

    /// The engine, once the model is loaded and warmed up.
    pub fn engine(&self) -> Option<Engine> {
        self.engine.get().cloned()
    }

    /// A trigger for graceful shutdown (for signal handlers).
    pub fn shutdown_trigger(&self) -> Shutdown {
        self.shutdown.clone()
    }

    /// Waits until the server stops (after a shutdown, or with the error that stopped it).
    pub async fn wait(self) -> Result<(), ServeError> {
        self.task.await?
    }

    /// Shuts down gracefully and waits for it.
    pub async fn shutdown(self) -> Result<(), ServeError> {
        self.shutdown.trigger();
        self.wait().await
    }
}

/// Starts serving gRPC on `listener` at once (health NOT_SERVING), and the metrics and
/// openpi listeners when configured; loads the policy with `load` on the model thread,
/// warms it up, then turns health SERVING. Logs `listening on ADDR` with the bound address
/// (and `metrics listening on ADDR`, `openpi listening on ADDR`).
pub async fn start<F>(
    listener: TcpListener,
    config: ServerConfig,
    load: F,
) -> Result<ServerHandle, ServeError>
where
    F: FnOnce() -> Result<Policy, ModelError> + Send + 'static,
{
    let local_addr = listener.local_addr().map_err(ServeError::Listener)?;
    let shutdown = Shutdown::default();
    let slot = Arc::new(OnceLock::new());
    let metrics = Metrics::new("");
    // One set of work in flight for every front end: shutdown waits for gRPC requests and
    // streams and openpi sessions alike, within the one grace.
    let in_flight = InFlight::default();
    let (metrics_addr, metrics_task) = match config.metrics_listen {
        Some(addr) => {
            let (addr, task) = serve_metrics(addr, &metrics, config.metrics).await?;
            (Some(addr), Some(task))
        }
        None => (None, None),
    };
    let (openpi_addr, openpi_task) = match config.openpi_listen {
        Some(addr) => {
            let listener = TcpListener::bind(addr)
                .await
                .map_err(|e| ServeError::OpenpiListener(addr, e))?;
            let bound = listener.local_addr().map_err(ServeError::Listener)?;
            let task = crate::openpi::server::serve(
                listener,
                OpenpiServerOptions {
                    options: config.openpi.clone(),
                    max_message_bytes: config.max_message_bytes,
                    tls: config.tls.clone(),
                    auth: config.auth.clone(),
                    limits: config.openpi_limits,
                    in_flight: in_flight.clone(),
                },
                Arc::clone(&slot),
                shutdown.subscribe(),
            )?;
            tracing::info!(
                preset = config.openpi.preset.as_str(),
                "openpi listening on {bound}"
            );
            (Some(bound), Some(task))
        }
        None => (None, None),
    };
    let grpc = grpc::start(
        listener,
        &GrpcOptions {
            max_message_bytes: config.max_message_bytes,
            shutdown_grace: config.shutdown_grace,
            tls: config.tls.clone(),
            auth: config.auth.clone(),
            limits: config.grpc_limits,
        },
        Arc::clone(&slot),
        Arc::clone(&metrics),
        shutdown.subscribe(),
        in_flight,
    )
    .await?;
    let engine_config = EngineConfig {
        metrics: Arc::clone(&metrics),
        ..config.engine
    };
    let run = run(
        grpc,
        engine_config,
        load,
        slot.clone(),
        shutdown.clone(),
        config.shutdown_grace,
    );
    let grace = config.shutdown_grace;
    let mut down = shutdown.subscribe();
    let stop_rest = shutdown.clone();
    // However gRPC's part ends (a shutdown, a dead model thread, the transport failing),
    // the other front ends follow it down.
    let run = async move {
        let result = run.await;
        stop_rest.trigger();
        result
    };
    let task = tokio::spawn(async move {
        // The openpi endpoint drains beside gRPC: it stopped accepting at shutdown, and its
        // sessions answer their step in flight and close (gRPC's drain waits for them too,
        // in the shared in-flight set); past the grace what is left is let go.
        let openpi = async {
            if let Some(mut task) = openpi_task {
                tokio::select! {
                    _ = &mut task => return,
                    () = crate::shutdown::begun(&mut down) => {}
                }
                if tokio::time::timeout(grace + Duration::from_secs(2), &mut task)
                    .await
                    .is_err()
                {
                    tracing::warn!("openpi sessions did not close within {grace:?}");
                    task.abort();
                }
            }
        };
        let (result, ()) = tokio::join!(run, openpi);
        if let Some(task) = metrics_task {
            task.stop().await;
        }
        result
    });
    Ok(ServerHandle {
        local_addr,
        metrics_addr,
        openpi_addr,
        shutdown,
        engine: slot,
        task,
    })
}

/// The metrics listener's task and the sender whose drop stops it.
struct MetricsTask {
    stop: tokio::sync::oneshot::Sender<()>,
    task: JoinHandle<std::io::Result<()>>,
}

impl MetricsTask {
    /// Stops accepting scrapes; open scrape connections get a second to finish.
    async fn stop(self) {
        let MetricsTask { stop, mut task } = self;
        drop(stop);
        match tokio::time::timeout(Duration::from_secs(1), &mut task).await {
            Ok(Ok(Err(e))) => tracing::warn!("the metrics listener failed: {e}"),
            Ok(_) => {}
            Err(_) => task.abort(),
        }
    }
}

async fn serve_metrics(
    addr: SocketAddr,
    metrics: &Arc<Metrics>,
    options: MetricsListenerOptions,
) -> Result<(SocketAddr, MetricsTask), ServeError> {
    let listener = TcpListener::bind(addr)
        .await
        .map_err(|e| ServeError::MetricsListener(addr, e))?;
    let bound = listener.local_addr().map_err(ServeError::Listener)?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(crate::telemetry::http::serve_http(
        listener,
        Arc::clone(metrics),
        options,
        async move {
            let _ = stopped.await;
        },
    ));
    tracing::info!("metrics listening on {bound}");
    Ok((bound, MetricsTask { stop, task }))
}

/// Loads the engine while gRPC serves, then runs until shutdown and drains.
async fn run<F>(
    grpc: GrpcServer,
    config: EngineConfig,
    load: F,
    slot: Arc<OnceLock<Engine>>,
    shutdown: Shutdown,
    grace: Duration,
) -> Result<(), ServeError>
where
    F: FnOnce() -> Result<Policy, ModelError> + Send + 'static,
{
    let mut shutdown_rx = shutdown.subscribe();
    let GrpcServer { health, mut task } = grpc;
    let loaded = tokio::select! {
        r = load_engine(config, load, &slot) => r,
        r = &mut task => return Ok(r??),
    };
    match loaded {
        Err(e) => {
            tracing::error!("the model failed to start: {e}");
            shutdown.trigger();
            drain(task, grace).await?;
            return Err(ServeError::Engine(e));
        }
        Ok(()) => {
            if !*shutdown_rx.borrow() {
                health.serving().await;
                tracing::info!("serving");
            }
        }
    }
    let engine = slot.get().cloned();
    let died = async {
        match &engine {
            Some(engine) => engine.wait_model_thread_ended().await,
            None => std::future::pending().await,
        }
    };
    tokio::select! {
        r = &mut task => return Ok(r??),
        () = crate::shutdown::begun(&mut shutdown_rx) => {}
        why = died => {
            // Every call would fail from now on: say so to health checks and load
            // balancers at once, drain what can still answer, and exit non-zero so a
            // supervisor (systemd, Kubernetes) restarts the process.
            health.not_serving().await;
            tracing::error!(
                "the model thread ended: {why}; health is NOT_SERVING and the server \
                 stops with an error"
            );
            shutdown.trigger();
            drain(task, grace).await?;
            return Err(ServeError::ModelThread(why));
        }
    }
    drain(task, grace).await
}

async fn drain(
    mut task: JoinHandle<Result<(), tonic::transport::Error>>,
    grace: Duration,
) -> Result<(), ServeError> {
    // The work drains within `grace` (in the gRPC server's shutdown future); closing the
    // idle connections after it takes a moment more.
    match tokio::time::timeout(grace + Duration::from_secs(2), &mut task).await {
        Ok(r) => Ok(r??),
        Err(_) => {
            tracing::warn!(
                "in-flight requests did not finish within {grace:?}; closing connections"
            );
            task.abort();
            Ok(())
        }
    }
}

async fn load_engine<F>(
    config: EngineConfig,
    load: F,
    slot: &OnceLock<Engine>,
) -> Result<(), EngineError>
where
    F: FnOnce() -> Result<Policy, ModelError> + Send + 'static,
{
    let start = Instant::now();
    let engine = Engine::start(config, load).await?;
    let p = &engine.info().policy;
    tracing::info!(
        model_type = p.kind.as_str(),
        cameras = ?p.cameras,
        state_dim = p.state_dim,
        action_dim = p.action_dim,
        horizon = p.horizon,
        "model loaded in {:?}",
        start.elapsed()
    );
    super::alloc::keep_freed_memory();
    let warm = engine.warm_up().await?;
    tracing::info!("warm-up act took {warm:?}");
    if slot.set(engine).is_err() {
        return Err(EngineError::Internal("the engine was set twice".into()));
    }
    Ok(())
}
