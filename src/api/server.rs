//! Server start and shutdown: tonic with the policy service, standard gRPC health and
//! server reflection (v1 and v1alpha) on an already-bound listener.
//!
//! Invariants:
//! - Health (`""` and `vla_attc.v1.PolicyService`) is NOT_SERVING from the first accepted
//!   connection until the model is loaded and one dummy Act has run through the worker,
//!   then SERVING; it goes back to NOT_SERVING as soon as shutdown begins.
//! - The policy service enforces explicit message size limits in both directions.
//! - Shutdown: new RPCs answer UNAVAILABLE, in-flight ones drain for up to the grace
//!   period, then the remaining connections are closed.
//! - A model that fails to load or warm up stops the server with that error.
//! - With `tls`, only TLS connections are served; with `auth`, every RPC except health
//!   needs a bearer token ([`super::auth`]).
//! - With `openpi_listen`, the openpi websocket protocol ([`crate::openpi`]) is served
//!   there through the same engine, from start until shutdown begins.
//! - With `metrics_listen`, `GET /metrics` is served there (see [`super::metrics`]) from
//!   start until the gRPC server has stopped; every PolicyService RPC is recorded by the
//!   one [`RequestMetricsLayer`].

use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tokio_stream::wrappers::TcpListenerStream;
use tokio_stream::StreamExt;
use tonic::transport::Server;
use tonic_health::server::HealthReporter;
use tonic_health::ServingStatus;

use super::auth::{AuthLayer, AuthTokens, TlsError, TlsFiles};
use super::caller;
use super::metrics::{self, Metrics, RequestMetricsLayer};
use super::pb;
use super::pb::policy_service_server::PolicyServiceServer;
use super::service::{InFlight, PolicyApi};
use crate::engine::error::EngineError;
use crate::engine::service::{Engine, EngineConfig};
use crate::model::{ModelError, Policy};

/// The gRPC service name, as health checks name it.
pub const SERVICE_NAME: &str = "vla_attc.v1.PolicyService";

/// How to run the server.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub engine: EngineConfig,
    /// Largest request or response message in bytes.
    pub max_message_bytes: usize,
    /// How long in-flight RPCs may take to finish once shutdown begins.
    pub shutdown_grace: Duration,
    /// TLS (and mTLS with a client CA); `None` serves plaintext.
    pub tls: Option<TlsFiles>,
    /// Accepted bearer tokens; `None` turns auth off. Health never needs a token.
    pub auth: Option<Arc<AuthTokens>>,
    /// Where to serve Prometheus `GET /metrics` (port 0 picks a free port); `None`: no
    /// metrics listener.
    pub metrics_listen: Option<SocketAddr>,
    /// Where to serve the openpi websocket protocol (port 0 picks a free port); `None`:
    /// no openpi listener. See [`crate::openpi`].
    pub openpi_listen: Option<SocketAddr>,
    /// How the openpi endpoint maps observation keys to the model.
    pub openpi: crate::openpi::OpenpiOptions,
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
            openpi: crate::openpi::OpenpiOptions::default(),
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
    #[error("cannot build the reflection service: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    #[error("the model failed to start: {0}")]
    Engine(#[source] EngineError),
    #[error("the gRPC transport failed: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("the server task failed: {0}")]
    Task(#[from] tokio::task::JoinError),
    #[error(transparent)]
    Tls(#[from] TlsError),
}

/// Starts shutdown of a server; cheap to clone.
#[derive(Clone)]
pub struct Shutdown(Arc<watch::Sender<bool>>);

impl Shutdown {
    /// Begins a graceful shutdown (idempotent).
    pub fn trigger(&self) {
        self.0.send_replace(true);
    }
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
    /// The address the server accepts connections on.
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

/// Starts serving on `listener` at once (health NOT_SERVING), loads the policy with `load`
/// on the model thread, warms it up, then turns health SERVING. Logs
/// `listening on ADDR` with the bound address (and `metrics listening on ADDR`).
pub async fn start<F>(
    listener: TcpListener,
    config: ServerConfig,
    load: F,
) -> Result<ServerHandle, ServeError>
where
    F: FnOnce() -> Result<Policy, ModelError> + Send + 'static,
{
    let local_addr = listener.local_addr().map_err(ServeError::Listener)?;
    let (reporter, health_service) = tonic_health::server::health_reporter();
    set_health(&reporter, ServingStatus::NotServing).await;

    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;

    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let shutdown = Shutdown(Arc::new(shutdown_tx));
    let slot = Arc::new(OnceLock::new());
    let metrics = Metrics::new("");
    let (metrics_addr, metrics_task) = match config.metrics_listen {
        Some(addr) => {
            let (addr, task) = serve_metrics(addr, &metrics, &slot).await?;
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
                config.openpi.clone(),
                Arc::clone(&slot),
                shutdown_rx.clone(),
                config.max_message_bytes,
            );
            tracing::info!(
                preset = config.openpi.preset.as_str(),
                "openpi listening on {bound}"
            );
            (Some(bound), Some(task))
        }
        None => (None, None),
    };
    let in_flight = InFlight::default();
    let api = PolicyApi::new(
        Arc::clone(&slot),
        shutdown_rx.clone(),
        config.max_message_bytes,
    )
    .with_metrics(Arc::clone(&metrics))
    .with_in_flight(in_flight.clone());
    let policy_service = PolicyServiceServer::new(api)
        .max_decoding_message_size(config.max_message_bytes)
        .max_encoding_message_size(config.max_message_bytes);

    // Robots send small messages at control rate: Nagle's delay would be pure latency.
    let incoming = TcpListenerStream::new(listener).map(|conn| {
        if let Ok(stream) = &conn {
            let _ = stream.set_nodelay(true);
        }
        conn
    });
    let mut builder = Server::builder();
    if let Some(tls) = &config.tls {
        builder = tls.apply(builder)?;
    }
    let router = builder
        // Outermost: when the request arrived, for its deadline (see `caller`).
        .layer(tower::util::MapRequestLayer::new(caller::stamp))
        // Requests refused by auth are counted too.
        .layer(RequestMetricsLayer::new(metrics))
        .layer(AuthLayer::optional(config.auth.clone()))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(policy_service);
    let serve_reporter = reporter.clone();
    let mut serve_rx = shutdown_rx.clone();
    let grace = config.shutdown_grace;
    let serve = tokio::spawn(router.serve_with_incoming_shutdown(incoming, async move {
        let _ = serve_rx.wait_for(|down| *down).await;
        set_health(&serve_reporter, ServingStatus::NotServing).await;
        tracing::info!(
            in_flight = in_flight.count(),
            "shutting down: refusing new work (UNAVAILABLE), draining in-flight requests and \
             streams"
        );
        // Connections stay open while the work drains, so new calls get UNAVAILABLE from
        // the service (not a closed connection); then tonic closes them gracefully.
        let start = Instant::now();
        while in_flight.count() > 0 && start.elapsed() < grace {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }));
    tracing::info!("listening on {local_addr}");
    super::auth::log_security(config.tls.as_ref(), config.auth.as_deref());

    let run = run(
        serve,
        load_engine(
            config.engine,
            load,
            slot.clone(),
            reporter,
            shutdown_rx.clone(),
        ),
        shutdown.clone(),
        shutdown_rx,
        config.shutdown_grace,
    );
    let task = tokio::spawn(async move {
        let result = run.await;
        if let Some(task) = metrics_task {
            task.stop().await;
        }
        if let Some(mut task) = openpi_task {
            // It stopped accepting at shutdown; give it a moment, then let it go.
            if tokio::time::timeout(Duration::from_secs(1), &mut task)
                .await
                .is_err()
            {
                task.abort();
            }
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

type ServeTask = JoinHandle<Result<(), tonic::transport::Error>>;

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
    slot: &Arc<OnceLock<Engine>>,
) -> Result<(SocketAddr, MetricsTask), ServeError> {
    let listener = TcpListener::bind(addr)
        .await
        .map_err(|e| ServeError::MetricsListener(addr, e))?;
    let bound = listener.local_addr().map_err(ServeError::Listener)?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(metrics::serve_http(
        listener,
        Arc::clone(metrics),
        Arc::clone(slot),
        async move {
            let _ = stopped.await;
        },
    ));
    tracing::info!("metrics listening on {bound}");
    Ok((bound, MetricsTask { stop, task }))
}

async fn run(
    mut serve: ServeTask,
    loading: impl std::future::Future<Output = Result<(), EngineError>>,
    shutdown: Shutdown,
    mut shutdown_rx: watch::Receiver<bool>,
    grace: Duration,
) -> Result<(), ServeError> {
    let loaded = tokio::select! {
        r = loading => r,
        r = &mut serve => return Ok(r??),
    };
    if let Err(e) = loaded {
        tracing::error!("the model failed to start: {e}");
        shutdown.trigger();
        drain(serve, grace).await?;
        return Err(ServeError::Engine(e));
    }
    tokio::select! {
        r = &mut serve => return Ok(r??),
        _ = shutdown_rx.wait_for(|down| *down) => {}
    }
    drain(serve, grace).await
}

async fn drain(mut serve: ServeTask, grace: Duration) -> Result<(), ServeError> {
    // The work drains within `grace` (in the shutdown future above); closing the idle
    // connections after it takes a moment more.
    match tokio::time::timeout(grace + Duration::from_secs(2), &mut serve).await {
        Ok(r) => Ok(r??),
        Err(_) => {
            tracing::warn!(
                "in-flight requests did not finish within {grace:?}; closing connections"
            );
            serve.abort();
            Ok(())
        }
    }
}

async fn load_engine<F>(
    config: EngineConfig,
    load: F,
    slot: Arc<OnceLock<Engine>>,
    reporter: HealthReporter,
    shutdown_rx: watch::Receiver<bool>,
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
    let warm = engine.warm_up().await?;
    tracing::info!("warm-up act took {warm:?}");
    if slot.set(engine).is_err() {
        return Err(EngineError::Internal("the engine was set twice".into()));
    }
    if !*shutdown_rx.borrow() {
        set_health(&reporter, ServingStatus::Serving).await;
        tracing::info!("serving");
    }
    Ok(())
}

async fn set_health(reporter: &HealthReporter, status: ServingStatus) {
    reporter.set_service_status("", status).await;
    reporter.set_service_status(SERVICE_NAME, status).await;
}
