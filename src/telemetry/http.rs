//! The server's plain HTTP listeners: `GET /metrics`, the Prometheus scrape listener
//! (`serve --metrics-listen`), and [`serve_limited`], the HTTP/1.1 accept loop with limits
//! that it and the openpi endpoint (`openpi::server`) serve on.
//!
//! Invariants of [`serve_limited`] (hostile clients cost bounded resources):
//! - at most [`HttpLimits::max_connections`] connections at once, counted from accept until
//!   the connection and whatever it upgraded to (a websocket session holds its
//!   [`ConnSlot`]) end; the connection past the cap is closed at once;
//! - a request head must arrive within [`HttpLimits::header_read_timeout`] from when the
//!   server starts waiting for it (the connection's start, or the previous response on a
//!   keep-alive connection): slowloris clients, silent clients and idle keep-alive
//!   connections are closed after it;
//! - a connection that moves no byte either way for [`HttpLimits::idle_timeout`] before it
//!   upgrades (a stalled body, a client that does not read its response) is closed;
//! - on shutdown: no new connections, open ones finish their request and close; the
//!   function returns once every slot is back.

use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, OwnedSemaphorePermit, Semaphore};
use tower::ServiceExt;

use super::names::CONTENT_TYPE;
use super::registry::Metrics;

/// Default of [`HttpLimits::header_read_timeout`]: a robot or a scraper on a LAN sends its
/// request head in milliseconds.
pub const DEFAULT_HEADER_READ_TIMEOUT: Duration = Duration::from_secs(10);
/// Default of [`HttpLimits::idle_timeout`].
pub const DEFAULT_IDLE_TIMEOUT: Duration = Duration::from_secs(30);
/// Default connection cap of the metrics listener: a few scrapers and a person with curl.
pub const DEFAULT_METRICS_MAX_CONNECTIONS: usize = 16;

/// Limits of one HTTP listener (see the module's invariants).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HttpLimits {
    /// How long a request head may take to arrive.
    pub header_read_timeout: Duration,
    /// How long a connection that has not upgraded may move no byte.
    pub idle_timeout: Duration,
    /// Connections (and the websockets they upgraded to) open at once; at least 1.
    pub max_connections: usize,
}

impl HttpLimits {
    /// The default timeouts with a cap of `max_connections`.
    pub const fn with_max_connections(max_connections: usize) -> Self {
        HttpLimits {
            header_read_timeout: DEFAULT_HEADER_READ_TIMEOUT,
            idle_timeout: DEFAULT_IDLE_TIMEOUT,
            max_connections,
        }
    }
}

/// How the metrics listener runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MetricsListenerOptions {
    pub limits: HttpLimits,
}

impl Default for MetricsListenerOptions {
    fn default() -> Self {
        MetricsListenerOptions {
            limits: HttpLimits::with_max_connections(DEFAULT_METRICS_MAX_CONNECTIONS),
        }
    }
}

/// A connection's place under the cap, in every request's extensions: a handler that
/// upgrades keeps a clone for as long as the upgraded connection lives.
#[derive(Debug, Clone)]
pub struct ConnSlot(#[allow(dead_code)] Arc<OwnedSemaphorePermit>);

async fn scrape(
    axum::extract::State(metrics): axum::extract::State<Arc<Metrics>>,
) -> ([(http::header::HeaderName, &'static str); 1], String) {
    (
        [(http::header::CONTENT_TYPE, CONTENT_TYPE)],
        metrics.render(),
    )
}

/// Serves `GET /metrics` on `listener` within `options`' limits until `shutdown` resolves.
pub async fn serve_http(
    listener: TcpListener,
    metrics: Arc<Metrics>,
    options: MetricsListenerOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = axum::Router::new()
        .route("/metrics", axum::routing::get(scrape))
        .with_state(metrics);
    serve_limited(
        listener,
        app,
        options.limits,
        |tcp, _| async move { Some(tcp) },
        shutdown,
    )
    .await;
    Ok(())
}

/// Serves `app` over HTTP/1.1 (with upgrades) on `listener` within `limits` until
/// `shutdown` resolves, then waits until every connection has let go of its slot.
/// `handshake` turns an accepted TCP stream into the stream HTTP runs on (TLS, or the
/// stream itself); `None` drops the connection. It runs in the connection's own task, so a
/// slow handshake holds up nobody else (bound its time).
pub async fn serve_limited<H, F, Io>(
    listener: TcpListener,
    app: axum::Router,
    limits: HttpLimits,
    handshake: H,
    shutdown: impl Future<Output = ()> + Send,
) where
    H: Fn(TcpStream, SocketAddr) -> F + Clone + Send + 'static,
    F: Future<Output = Option<Io>> + Send + 'static,
    Io: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let cap = limits
        .max_connections
        .clamp(1, Semaphore::MAX_PERMITS.min(u32::MAX as usize));
    let slots = Arc::new(Semaphore::new(cap));
    let (stop, stopped) = watch::channel(false);
    let mut conns = tokio::task::JoinSet::new();
    tokio::pin!(shutdown);
    loop {
        let (tcp, peer) = tokio::select! {
            () = &mut shutdown => break,
            Some(_) = conns.join_next(), if !conns.is_empty() => continue,
            accepted = listener.accept() => match accepted {
                Ok(c) => c,
                Err(e) => {
                    tracing::debug!("accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        let Ok(permit) = Arc::clone(&slots).try_acquire_owned() else {
            tracing::debug!(%peer, "refused a connection: {cap} are open (the cap)");
            drop(tcp);
            continue;
        };
        // Robots send small messages at control rate: Nagle's delay would be pure latency.
        let _ = tcp.set_nodelay(true);
        let slot = ConnSlot(Arc::new(permit));
        conns.spawn(connection(
            handshake.clone(),
            tcp,
            peer,
            slot,
            app.clone(),
            limits,
            stopped.clone(),
        ));
    }
    drop(listener);
    let _ = stop.send(true);
    while conns.join_next().await.is_some() {}
    // What upgraded connections became (websocket sessions) holds the rest.
    let _ = slots.acquire_many(cap as u32).await;
}

async fn connection<H, F, Io>(
    handshake: H,
    tcp: TcpStream,
    peer: SocketAddr,
    slot: ConnSlot,
    app: axum::Router,
    limits: HttpLimits,
    mut stopped: watch::Receiver<bool>,
) where
    H: Fn(TcpStream, SocketAddr) -> F,
    F: Future<Output = Option<Io>>,
    Io: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let Some(io) = handshake(tcp, peer).await else {
        return;
    };
    let activity = Arc::new(Activity::new());
    let io = TokioIo::new(Tracked {
        inner: io,
        activity: Arc::clone(&activity),
    });
    let service = hyper::service::service_fn(move |mut req: http::Request<_>| {
        req.extensions_mut().insert(slot.clone());
        // The client's address, for handlers that share by caller (axum's `ConnectInfo`).
        req.extensions_mut()
            .insert(axum::extract::ConnectInfo(peer));
        app.clone().oneshot(req)
    });
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout);
    let conn = builder.serve_connection(io, service).with_upgrades();
    tokio::pin!(conn);
    let mut stopping = false;
    loop {
        tokio::select! {
            done = conn.as_mut() => {
                if let Err(e) = done {
                    tracing::debug!(%peer, "HTTP connection ended: {e}");
                }
                return;
            }
            () = activity.idle_for(limits.idle_timeout) => {
                tracing::debug!(%peer, "closing a connection idle for {:?}", limits.idle_timeout);
                return;
            }
            _ = stopped.wait_for(|s| *s), if !stopping => {
                stopping = true;
                conn.as_mut().graceful_shutdown();
            }
        }
    }
}

/// When a connection last moved a byte, as nanoseconds since `start`.
struct Activity {
    start: Instant,
    last: AtomicU64,
}

impl Activity {
    fn new() -> Self {
        Activity {
            start: Instant::now(),
            last: AtomicU64::new(0),
        }
    }

    fn touch(&self) {
        let now = u64::try_from(self.start.elapsed().as_nanos()).unwrap_or(u64::MAX);
        self.last.store(now, Ordering::Relaxed);
    }

    /// Resolves once no byte has moved for `timeout`.
    async fn idle_for(&self, timeout: Duration) {
        loop {
            let last = self.start + Duration::from_nanos(self.last.load(Ordering::Relaxed));
            let deadline = last + timeout;
            if Instant::now() >= deadline {
                return;
            }
            tokio::time::sleep_until(deadline.into()).await;
        }
    }
}

/// A stream that records its activity. Hand-written because it is this small: no crate
/// offers an idle timer that stops once hyper hands the stream to an upgrade (a timeout
/// stream such as `tokio-io-timeout`'s would cut idle websockets).
struct Tracked<Io> {
    inner: Io,
    activity: Arc<Activity>,
}

impl<Io: AsyncRead + Unpin> AsyncRead for Tracked<Io> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let r = Pin::new(&mut self.inner).poll_read(cx, buf);
        if matches!(r, Poll::Ready(Ok(()))) && buf.filled().len() > before {
            self.activity.touch();
        }
        r
    }
}

impl<Io: AsyncWrite + Unpin> AsyncWrite for Tracked<Io> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        let r = Pin::new(&mut self.inner).poll_write(cx, buf);
        if matches!(r, Poll::Ready(Ok(n)) if n > 0) {
            self.activity.touch();
        }
        r
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        let r = Pin::new(&mut self.inner).poll_write_vectored(cx, bufs);
        if matches!(r, Poll::Ready(Ok(n)) if n > 0) {
            self.activity.touch();
        }
        r
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}
