//! The gRPC server: tonic with the policy service, standard gRPC health and server
//! reflection (v1 and v1alpha), on an already-bound listener. The serve command
//! (`cli::serve`) composes it with the engine, the metrics listener and the openpi endpoint.
//!
//! Invariants:
//! - Health (`""` and `vla_attc.v1.PolicyService`) is NOT_SERVING from the first accepted
//!   connection until the composition calls [`GrpcServer::set_serving`] (the model loaded
//!   and warmed up); it goes back to NOT_SERVING as soon as shutdown begins.
//! - The policy service enforces explicit message size limits in both directions.
//! - Shutdown: new RPCs answer UNAVAILABLE, in-flight ones drain for up to the grace
//!   period, then the remaining connections are closed.
//! - With `tls`, only TLS connections are served; with `auth`, every RPC except health
//!   needs a bearer token ([`super::auth`]).
//! - Every PolicyService RPC is recorded by the one [`RequestMetricsLayer`].

use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tonic::transport::Server;
use tonic_health::server::HealthReporter;
use tonic_health::ServingStatus;

use super::auth::{apply_tls, AuthLayer};
use super::caller;
use super::listener;
use super::metrics_layer::RequestMetricsLayer;
use super::pb;
use super::pb::policy_service_server::PolicyServiceServer;
use super::service::PolicyApi;
use crate::auth::{AuthTokens, TlsError, TlsFiles};
use crate::engine::Engine;
use crate::shutdown::InFlight;
use crate::telemetry::Metrics;

/// The gRPC service name, as health checks name it.
pub const SERVICE_NAME: &str = "vla_attc.v1.PolicyService";

/// How the gRPC server runs.
#[derive(Debug, Clone)]
pub struct GrpcOptions {
    /// Largest request or response message in bytes.
    pub max_message_bytes: usize,
    /// How long in-flight RPCs may take to finish once shutdown begins.
    pub shutdown_grace: Duration,
    /// TLS (and mTLS with a client CA); `None` serves plaintext.
    pub tls: Option<TlsFiles>,
    /// Accepted bearer tokens; `None` turns auth off. Health never needs a token.
    pub auth: Option<Arc<AuthTokens>>,
    /// Connection and HTTP/2 limits.
    pub limits: GrpcLimits,
}

/// What one client can make the gRPC transport hold (`docs/API.md#limits-on-every-port`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GrpcLimits {
    /// Connections open at once; more are closed as they are accepted
    /// (`--grpc-max-connections`).
    pub max_connections: usize,
    /// Streams (calls) one connection may have open at once, advertised in HTTP/2's
    /// SETTINGS_MAX_CONCURRENT_STREAMS; a client queues the rest (`--grpc-max-streams`).
    pub max_concurrent_streams: u32,
    /// HTTP/2 PING every this long on a connection; `None` sends none
    /// (`--keepalive-interval`).
    pub keepalive_interval: Option<Duration>,
    /// A PING unanswered this long closes the connection, ending its calls and Control
    /// streams (`--keepalive-timeout`).
    pub keepalive_timeout: Duration,
    /// Streams a client may make the server reset for protocol errors before the
    /// connection is closed (hyper's guard against RUSTSEC-2024-0003, which tonic turns off
    /// unless it is set).
    pub max_local_error_reset_streams: usize,
}

impl Default for GrpcLimits {
    fn default() -> Self {
        GrpcLimits {
            max_connections: 256,
            max_concurrent_streams: 32,
            keepalive_interval: Some(Duration::from_secs(20)),
            keepalive_timeout: Duration::from_secs(10),
            max_local_error_reset_streams: 1024,
        }
    }
}

/// Why the gRPC server could not start.
#[derive(Debug, thiserror::Error)]
pub enum GrpcError {
    #[error("cannot read the listener's address: {0}")]
    Listener(#[source] std::io::Error),
    #[error("cannot build the reflection service: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    #[error(transparent)]
    Tls(#[from] TlsError),
}

/// A running gRPC server.
pub struct GrpcServer {
    pub health: Health,
    /// The tonic task; it ends after shutdown, once in-flight work has drained.
    pub task: JoinHandle<Result<(), tonic::transport::Error>>,
}

/// The gRPC health status of the policy service.
#[derive(Clone)]
pub struct Health(HealthReporter);

impl Health {
    /// Turns health SERVING: the model is loaded and warmed up.
    pub async fn serving(&self) {
        set_health(&self.0, ServingStatus::Serving).await;
    }

    /// Turns health NOT_SERVING: the model can no longer answer.
    pub async fn not_serving(&self) {
        set_health(&self.0, ServingStatus::NotServing).await;
    }
}

/// Starts serving on `listener` at once (health NOT_SERVING; every RPC UNAVAILABLE until
/// `engine` is set). Logs `listening on ADDR` with the bound address.
pub async fn start(
    listener: TcpListener,
    options: &GrpcOptions,
    engine: Arc<OnceLock<Engine>>,
    metrics: Arc<Metrics>,
    shutdown: watch::Receiver<bool>,
    in_flight: InFlight,
) -> Result<GrpcServer, GrpcError> {
    let local_addr = listener.local_addr().map_err(GrpcError::Listener)?;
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

    let api = PolicyApi::new(
        engine,
        shutdown.clone(),
        options.max_message_bytes,
        Arc::clone(&metrics),
        in_flight.clone(),
    );
    let policy_service = PolicyServiceServer::new(api)
        .max_decoding_message_size(options.max_message_bytes)
        .max_encoding_message_size(options.max_message_bytes);

    let limits = options.limits;
    let incoming = listener::incoming(listener, limits.max_connections);
    let mut builder = Server::builder()
        .max_concurrent_streams(limits.max_concurrent_streams)
        .http2_keepalive_interval(limits.keepalive_interval)
        .http2_keepalive_timeout(Some(limits.keepalive_timeout))
        .http2_max_local_error_reset_streams(Some(limits.max_local_error_reset_streams));
    if let Some(tls) = &options.tls {
        builder = apply_tls(tls, builder)?;
    }
    let router = builder
        // Outermost: when the request arrived, for its deadline (see `caller`).
        .layer(tower::util::MapRequestLayer::new(caller::stamp))
        // Requests refused by auth are counted too.
        .layer(RequestMetricsLayer::new(metrics))
        .layer(AuthLayer::optional(options.auth.clone()))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(policy_service);
    let serve_reporter = reporter.clone();
    let mut serve_rx = shutdown;
    let grace = options.shutdown_grace;
    let task = tokio::spawn(router.serve_with_incoming_shutdown(incoming, async move {
        crate::shutdown::begun(&mut serve_rx).await;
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
        match in_flight.count() {
            0 => tracing::info!(
                took_s = start.elapsed().as_secs_f64(),
                "drained: every request and stream in flight at shutdown was answered"
            ),
            left => tracing::warn!(
                left,
                "the shutdown grace ran out with {left} requests or streams in flight; they \
                 end unanswered (--shutdown-grace)"
            ),
        }
    }));
    tracing::info!("listening on {local_addr}");
    crate::auth::log_security(options.tls.as_ref(), options.auth.as_deref());
    Ok(GrpcServer {
        health: Health(reporter),
        task,
    })
}

async fn set_health(reporter: &HealthReporter, status: ServingStatus) {
    reporter.set_service_status("", status).await;
    reporter.set_service_status(SERVICE_NAME, status).await;
}
