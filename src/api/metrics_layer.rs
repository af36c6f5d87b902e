//! [`RequestMetricsLayer`]: the one tower layer that records every RPC of
//! `vla_attc.v1.PolicyService` (`vla_attc_requests_total{rpc,code}` and
//! `vla_attc_request_duration_seconds{rpc}`) into the server's [`Metrics`].
//!
//! Invariants:
//! - Only PolicyService RPCs are recorded (health and reflection are not); an unknown
//!   method under that service is `rpc="unknown"`.
//! - `code` is the `grpc-status` of the response headers (trailers-only responses) or of
//!   the trailers; a response body dropped before its trailers is `CANCELLED` (or
//!   `DEADLINE_EXCEEDED` once the request's `grpc-timeout` has passed), and so is a
//!   response future dropped unanswered (tonic's own `grpc-timeout` handling sits outside
//!   the layer and drops it). The duration runs from the request until the status is
//!   known: for a Control stream, the stream's whole lifetime.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{ready, Context, Poll};
use std::time::{Duration, Instant};

use crate::telemetry::{Metrics, CODES, RPCS};

const PATH_PREFIX: &str = "/vla_attc.v1.PolicyService/";
const CANCELLED: usize = 1;
const UNKNOWN: usize = 2;
const DEADLINE_EXCEEDED: usize = 4;
/// `rpc` index of a method the service does not have.
const UNKNOWN_RPC: usize = RPCS.len();

/// The index of a PolicyService path's method in [`RPC_LABELS`]; `None` for other
/// services (health, reflection), which are not recorded.
fn rpc_of(path: &str) -> Option<usize> {
    let method = path.strip_prefix(PATH_PREFIX)?;
    Some(
        RPCS.iter()
            .position(|r| *r == method)
            .unwrap_or(UNKNOWN_RPC),
    )
}

/// The `grpc-status` of a header or trailer map as an index of [`CODES`]; a value that is
/// not a known code is `UNKNOWN`.
fn code_of(headers: &http::HeaderMap) -> Option<usize> {
    let v = headers.get("grpc-status")?;
    let code = v
        .to_str()
        .ok()
        .and_then(|s| s.parse::<usize>().ok())
        .filter(|&c| c < CODES.len())
        .unwrap_or(UNKNOWN);
    Some(code)
}

/// The `grpc-timeout` header, parsed as [`super::caller`] does.
fn grpc_timeout(headers: &http::HeaderMap) -> Option<Duration> {
    super::caller::parse_timeout(headers.get("grpc-timeout")?.to_str().ok()?)
}

/// One PolicyService call in flight; records itself exactly once, at [`Call::finish`] or,
/// unfinished, when dropped (CANCELLED, or DEADLINE_EXCEEDED past the deadline).
struct Call {
    metrics: Arc<Metrics>,
    rpc: usize,
    start: Instant,
    deadline: Option<Instant>,
    done: bool,
}

impl Call {
    fn finish(mut self, code: usize) {
        self.done = true;
        self.metrics
            .record_request(self.rpc, code, self.start.elapsed());
    }
}

impl Drop for Call {
    fn drop(&mut self) {
        if !self.done {
            let code = match self.deadline {
                Some(d) if Instant::now() >= d => DEADLINE_EXCEEDED,
                _ => CANCELLED,
            };
            self.metrics
                .record_request(self.rpc, code, self.start.elapsed());
        }
    }
}

/// Records `vla_attc_requests_total{rpc,code}` and
/// `vla_attc_request_duration_seconds{rpc}` for every PolicyService RPC; use it with
/// `tonic::transport::Server::builder().layer(..)`.
#[derive(Debug, Clone)]
pub struct RequestMetricsLayer {
    metrics: Arc<Metrics>,
}

impl RequestMetricsLayer {
    pub fn new(metrics: Arc<Metrics>) -> Self {
        RequestMetricsLayer { metrics }
    }
}

impl<S> tower::Layer<S> for RequestMetricsLayer {
    type Service = RequestMetricsService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        RequestMetricsService {
            inner,
            metrics: Arc::clone(&self.metrics),
        }
    }
}

/// The service of [`RequestMetricsLayer`].
#[derive(Debug, Clone)]
pub struct RequestMetricsService<S> {
    inner: S,
    metrics: Arc<Metrics>,
}

impl<S, ReqBody, ResBody> tower::Service<http::Request<ReqBody>> for RequestMetricsService<S>
where
    S: tower::Service<http::Request<ReqBody>, Response = http::Response<ResBody>>,
{
    type Response = http::Response<MeteredBody<ResBody>>;
    type Error = S::Error;
    type Future = MeteredFuture<S::Future>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<ReqBody>) -> Self::Future {
        let call = rpc_of(req.uri().path()).map(|rpc| {
            let start = Instant::now();
            Call {
                metrics: Arc::clone(&self.metrics),
                rpc,
                start,
                deadline: grpc_timeout(req.headers()).and_then(|t| start.checked_add(t)),
                done: false,
            }
        });
        MeteredFuture {
            inner: self.inner.call(req),
            call,
        }
    }
}

pin_project_lite::pin_project! {
    /// The response future of [`RequestMetricsService`].
    pub struct MeteredFuture<F> {
        #[pin]
        inner: F,
        call: Option<Call>,
    }
}

impl<F, ResBody, E> Future for MeteredFuture<F>
where
    F: Future<Output = Result<http::Response<ResBody>, E>>,
{
    type Output = Result<http::Response<MeteredBody<ResBody>>, E>;

    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        let this = self.project();
        let result = ready!(this.inner.poll(cx));
        let call = this.call.take();
        Poll::Ready(match result {
            Ok(response) => {
                let (parts, inner) = response.into_parts();
                // Trailers-only (an error without a message): the status is in the headers.
                let call = match (call, code_of(&parts.headers)) {
                    (Some(call), Some(code)) => {
                        call.finish(code);
                        None
                    }
                    (call, _) => call,
                };
                Ok(http::Response::from_parts(
                    parts,
                    MeteredBody { inner, call },
                ))
            }
            Err(e) => {
                if let Some(call) = call {
                    call.finish(UNKNOWN);
                }
                Err(e)
            }
        })
    }
}

pin_project_lite::pin_project! {
    /// A response body that records its call when the trailers pass (or when it ends or
    /// is dropped without them).
    pub struct MeteredBody<B> {
        #[pin]
        inner: B,
        call: Option<Call>,
    }
}

impl<B: http_body::Body> http_body::Body for MeteredBody<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        let this = self.project();
        let frame = ready!(this.inner.poll_frame(cx));
        let code = match &frame {
            Some(Ok(f)) => f.trailers_ref().map(|t| code_of(t).unwrap_or(UNKNOWN)),
            // A body error or an end without trailers carries no status.
            Some(Err(_)) | None => Some(UNKNOWN),
        };
        if let Some(code) = code {
            if let Some(call) = this.call.take() {
                call.finish(code);
            }
        }
        Poll::Ready(frame)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;
    use std::convert::Infallible;

    use http_body::{Body, Frame};
    use tower::{Layer, Service};

    use super::*;
    use crate::telemetry::{REQUESTS_TOTAL, REQUEST_DURATION_SECONDS};

    const OK: usize = 0;

    /// A body that yields its frames, then ends.
    struct TestBody(VecDeque<Frame<&'static [u8]>>);

    impl Body for TestBody {
        type Data = &'static [u8];
        type Error = Infallible;

        fn poll_frame(
            mut self: Pin<&mut Self>,
            _cx: &mut Context<'_>,
        ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
            Poll::Ready(self.0.pop_front().map(Ok))
        }
    }

    fn status_map(code: u32) -> http::HeaderMap {
        let mut h = http::HeaderMap::new();
        h.insert("grpc-status", code.to_string().parse().unwrap());
        h
    }

    /// Answers every request with a fresh response from the function.
    #[derive(Clone)]
    struct Fixed(fn() -> http::Response<TestBody>);

    impl Service<http::Request<()>> for Fixed {
        type Response = http::Response<TestBody>;
        type Error = Infallible;
        type Future = std::future::Ready<Result<Self::Response, Infallible>>;

        fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
            Poll::Ready(Ok(()))
        }

        fn call(&mut self, _req: http::Request<()>) -> Self::Future {
            std::future::ready(Ok((self.0)()))
        }
    }

    fn trailers_only() -> http::Response<TestBody> {
        let mut r = http::Response::new(TestBody(VecDeque::new()));
        *r.headers_mut() = status_map(3);
        r
    }

    fn with_trailers() -> http::Response<TestBody> {
        http::Response::new(TestBody(VecDeque::from([
            Frame::data(&b"message"[..]),
            Frame::trailers(status_map(5)),
        ])))
    }

    fn request(path: &str) -> http::Request<()> {
        http::Request::builder().uri(path).body(()).unwrap()
    }

    async fn respond(
        metrics: &Arc<Metrics>,
        make: fn() -> http::Response<TestBody>,
        req: http::Request<()>,
    ) -> http::Response<MeteredBody<TestBody>> {
        let mut svc = RequestMetricsLayer::new(Arc::clone(metrics)).layer(Fixed(make));
        std::future::poll_fn(|cx| svc.poll_ready(cx)).await.unwrap();
        svc.call(req).await.unwrap()
    }

    async fn drain(body: MeteredBody<TestBody>) {
        let mut body = std::pin::pin!(body);
        while std::future::poll_fn(|cx| body.as_mut().poll_frame(cx))
            .await
            .is_some()
        {}
    }

    /// The value of one exact series line (`name{labels}`) of a scrape.
    fn value(text: &str, series: &str) -> Option<f64> {
        text.lines()
            .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
    }

    fn requests(m: &Metrics, rpc: &str, code: &str) -> Option<f64> {
        value(
            &m.render(),
            &format!("{REQUESTS_TOTAL}{{rpc=\"{rpc}\",code=\"{code}\"}}"),
        )
    }

    #[tokio::test]
    async fn code_from_trailers_only_headers() {
        let m = Metrics::new("pi0");
        let r = respond(&m, trailers_only, request("/vla_attc.v1.PolicyService/Act")).await;
        // Recorded at the headers already, before the body is read.
        assert_eq!(requests(&m, "Act", "INVALID_ARGUMENT"), Some(1.0));
        drain(r.into_body()).await;
        assert_eq!(requests(&m, "Act", "INVALID_ARGUMENT"), Some(1.0));
        assert_eq!(requests(&m, "Act", "OK"), Some(0.0));
    }

    #[tokio::test]
    async fn code_from_trailers_at_the_end_of_the_body() {
        let m = Metrics::new("pi0");
        let r = respond(
            &m,
            with_trailers,
            request("/vla_attc.v1.PolicyService/Sample"),
        )
        .await;
        assert_eq!(requests(&m, "Sample", "NOT_FOUND"), None);
        drain(r.into_body()).await;
        assert_eq!(requests(&m, "Sample", "NOT_FOUND"), Some(1.0));
        let text = m.render();
        let count = format!("{REQUEST_DURATION_SECONDS}_count{{rpc=\"Sample\"}}");
        assert_eq!(value(&text, &count), Some(1.0));
    }

    #[tokio::test]
    async fn a_body_dropped_before_its_trailers_is_cancelled() {
        let m = Metrics::new("pi0");
        let r = respond(
            &m,
            with_trailers,
            request("/vla_attc.v1.PolicyService/Control"),
        )
        .await;
        let mut body = Box::pin(r.into_body());
        let first = std::future::poll_fn(|cx| body.as_mut().poll_frame(cx)).await;
        assert!(first.is_some_and(|f| f.unwrap().is_data()));
        drop(body);
        assert_eq!(requests(&m, "Control", "CANCELLED"), Some(1.0));
        assert_eq!(requests(&m, "Control", "NOT_FOUND"), None);
    }

    #[tokio::test]
    async fn a_dropped_body_past_its_deadline_is_deadline_exceeded() {
        let m = Metrics::new("pi0");
        let mut req = request("/vla_attc.v1.PolicyService/Act");
        req.headers_mut()
            .insert("grpc-timeout", "1n".parse().unwrap());
        let r = respond(&m, with_trailers, req).await;
        std::thread::sleep(Duration::from_millis(1));
        drop(r);
        assert_eq!(requests(&m, "Act", "DEADLINE_EXCEEDED"), Some(1.0));
    }

    #[tokio::test]
    async fn other_services_are_not_recorded_and_unknown_methods_are_bounded() {
        let m = Metrics::new("pi0");
        let r = respond(&m, with_trailers, request("/grpc.health.v1.Health/Check")).await;
        drain(r.into_body()).await;
        let r = respond(
            &m,
            trailers_only,
            request("/vla_attc.v1.PolicyService/secret"),
        )
        .await;
        drain(r.into_body()).await;
        let text = m.render();
        assert!(
            !text.contains("Health") && !text.contains("secret"),
            "{text}"
        );
        assert_eq!(requests(&m, "unknown", "INVALID_ARGUMENT"), Some(1.0));
    }

    #[test]
    fn status_and_timeout_parsing() {
        assert_eq!(code_of(&http::HeaderMap::new()), None);
        assert_eq!(code_of(&status_map(0)), Some(OK));
        assert_eq!(code_of(&status_map(16)), Some(16));
        assert_eq!(code_of(&status_map(99)), Some(UNKNOWN));
        let mut h = http::HeaderMap::new();
        for (v, want) in [
            ("5S", Some(Duration::from_secs(5))),
            ("250m", Some(Duration::from_millis(250))),
            ("1H", Some(Duration::from_secs(3600))),
            ("123456789m", None),
            ("m", None),
            ("5x", None),
        ] {
            h.insert("grpc-timeout", v.parse().unwrap());
            assert_eq!(grpc_timeout(&h), want, "{v}");
        }
        assert_eq!(
            PATH_PREFIX,
            format!("/{}/", crate::api::server::SERVICE_NAME)
        );
        assert_eq!(rpc_of("/vla_attc.v1.PolicyService/Act"), Some(4));
        assert_eq!(rpc_of("/vla_attc.v1.PolicyService"), None);
    }
}
