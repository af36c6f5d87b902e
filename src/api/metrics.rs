//! Prometheus metrics (SPEC section 6): [`Metrics`], the per-server registry, the
//! [`RequestMetricsLayer`] that records every RPC of `vla_attc.v1.PolicyService` in one
//! tower layer, and [`serve_http`], the `GET /metrics` listener.
//!
//! Invariants:
//! - No global recorder: each server owns one [`Metrics`] with its own
//!   [`PrometheusRecorder`], so servers (and tests) in one process never share counters.
//! - Every SPEC section 6 name is registered and described (HELP text that states the
//!   unit, plus [`metrics::Unit`]) when the [`Metrics`] is made, with its known label
//!   values, so every scrape lists every name.
//! - Label values come from fixed tables (RPC names, gRPC code names, clutch modes,
//!   stages, eviction reasons): nothing a client sends (payloads, instructions, tokens,
//!   unknown method names) ever becomes a label, so cardinality is bounded.
//! - `vla_attc_requests_total{rpc,code}` and `vla_attc_request_duration_seconds{rpc}` are
//!   recorded only by the layer. Only PolicyService RPCs are recorded (health and
//!   reflection are not); an unknown method under that service is `rpc="unknown"`.
//!   `code` is the `grpc-status` of the response headers (trailers-only responses) or of
//!   the trailers; a response body dropped before its trailers is `CANCELLED` (or
//!   `DEADLINE_EXCEEDED` once the request's `grpc-timeout` has passed), and so is a
//!   response future dropped unanswered (tonic's own `grpc-timeout` handling sits outside
//!   the layer and drops it). The duration runs from the request until the status is
//!   known: for a Control stream, the stream's whole lifetime.
//! - `vla_attc_deliberations_total` carries the `mode` label (`auto`, `always`), so SPEC
//!   section 6's `rate(vla_attc_deliberations_total) / rate(vla_attc_acts_total{mode="auto"})`
//!   matches only the AUTO series and is exact even with ALWAYS traffic.
//! - Histogram samples are folded into their buckets on every scrape and, without
//!   scrapes, every [`UPKEEP_EVERY`] samples, so memory stays bounded.

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock, PoisonError};
use std::task::{ready, Context, Poll};
use std::time::{Duration, Instant};

use metrics::{Counter, Gauge, Histogram, Unit};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

use crate::engine::service::{ActOutput, ClutchMode, Engine, EngineStats, Timing};

pub const REQUESTS_TOTAL: &str = "vla_attc_requests_total";
pub const REQUEST_DURATION_SECONDS: &str = "vla_attc_request_duration_seconds";
pub const STAGE_DURATION_SECONDS: &str = "vla_attc_stage_duration_seconds";
pub const ACTS_TOTAL: &str = "vla_attc_acts_total";
pub const DELIBERATIONS_TOTAL: &str = "vla_attc_deliberations_total";
pub const UNCERTAINTY: &str = "vla_attc_uncertainty";
pub const CRITIC_COMPARISONS_TOTAL: &str = "vla_attc_critic_comparisons_total";
pub const QUEUE_DEPTH: &str = "vla_attc_queue_depth";
pub const CONTEXTS: &str = "vla_attc_contexts";
pub const CONTEXT_BYTES: &str = "vla_attc_context_bytes";
pub const CONTEXT_EVICTIONS_TOTAL: &str = "vla_attc_context_evictions_total";
pub const SESSIONS: &str = "vla_attc_sessions";
pub const SUPERSEDED_TOTAL: &str = "vla_attc_superseded_total";
pub const CONTROL_INTERVAL_SECONDS: &str = "vla_attc_control_interval_seconds";
pub const BUILD_INFO: &str = "vla_attc_build_info";
/// Added beyond SPEC section 6: model jobs whose model code panicked.
pub const MODEL_PANICS_TOTAL: &str = "vla_attc_model_panics_total";

/// Every name SPEC section 6 requires, as a scrape lists them.
pub const SPEC_NAMES: [&str; 15] = [
    REQUESTS_TOTAL,
    REQUEST_DURATION_SECONDS,
    STAGE_DURATION_SECONDS,
    ACTS_TOTAL,
    DELIBERATIONS_TOTAL,
    UNCERTAINTY,
    CRITIC_COMPARISONS_TOTAL,
    QUEUE_DEPTH,
    CONTEXTS,
    CONTEXT_BYTES,
    CONTEXT_EVICTIONS_TOTAL,
    SESSIONS,
    SUPERSEDED_TOTAL,
    CONTROL_INTERVAL_SECONDS,
    BUILD_INFO,
];

/// Upper bounds of every `*_seconds` histogram: 0.5 ms (a fast stage of one control
/// step) to 5 s (a slow deliberation or a whole short stream).
pub const SECONDS_BUCKETS: [f64; 13] = [
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0,
];

/// Upper bounds of `vla_attc_uncertainty`: DTW of two normalized chunks is a sum of up to
/// `2H - 1` per-pose L2 distances of roughly unit-scale poses, so from ~0 (the samples
/// agree) to hundreds for H = 50 (the random demo model sits near 180); a 1-2-5 series
/// over five decades.
pub const UNCERTAINTY_BUCKETS: [f64; 16] = [
    0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0,
];

/// The `Content-Type` of a scrape (Prometheus text format 0.0.4).
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// Histogram samples between two upkeeps when nobody scrapes.
pub const UPKEEP_EVERY: u64 = 1024;

/// The RPCs of `vla_attc.v1.PolicyService`, the values of the `rpc` label.
pub const RPCS: [&str; 7] = [
    "GetInfo", "Prefill", "Sample", "Compare", "Act", "Control", "Release",
];
/// `rpc` label of a method the service does not have.
const UNKNOWN_RPC: usize = RPCS.len();
const RPC_LABELS: [&str; RPCS.len() + 1] = [
    RPCS[0], RPCS[1], RPCS[2], RPCS[3], RPCS[4], RPCS[5], RPCS[6], "unknown",
];
const PATH_PREFIX: &str = "/vla_attc.v1.PolicyService/";

/// gRPC status code names, indexed by the code's number (the values of the `code` label).
pub const CODES: [&str; 17] = [
    "OK",
    "CANCELLED",
    "UNKNOWN",
    "INVALID_ARGUMENT",
    "DEADLINE_EXCEEDED",
    "NOT_FOUND",
    "ALREADY_EXISTS",
    "PERMISSION_DENIED",
    "RESOURCE_EXHAUSTED",
    "FAILED_PRECONDITION",
    "ABORTED",
    "OUT_OF_RANGE",
    "UNIMPLEMENTED",
    "INTERNAL",
    "UNAVAILABLE",
    "DATA_LOSS",
    "UNAUTHENTICATED",
];
const OK: usize = 0;
const CANCELLED: usize = 1;
const UNKNOWN: usize = 2;
const DEADLINE_EXCEEDED: usize = 4;

const MODES: [ClutchMode; 3] = [ClutchMode::Auto, ClutchMode::Never, ClutchMode::Always];

struct Stages {
    queue: Histogram,
    preprocess: Histogram,
    prefill: Histogram,
    sample: Histogram,
    critic: Histogram,
}

struct Evictions {
    expired: Counter,
    lru: Counter,
    released: Counter,
}

/// The handles registered once at start.
struct Handles {
    request_duration: Vec<Histogram>,
    stages: Stages,
    /// In [`MODES`] order.
    acts: [Counter; 3],
    /// In [`MODES`] order (the `never` one is never registered nor used).
    deliberations: [Option<Counter>; 3],
    uncertainty: Histogram,
    critic_comparisons: Counter,
    queue_depth: Gauge,
    contexts: Gauge,
    context_bytes: Gauge,
    evictions: Evictions,
    sessions: Gauge,
    superseded: Counter,
    control_interval: Histogram,
    model_panics: Counter,
}

/// One server's metrics; share it as `Arc<Metrics>`.
pub struct Metrics {
    recorder: metrics_exporter_prometheus::PrometheusRecorder,
    handle: PrometheusHandle,
    model_type: Mutex<String>,
    /// `[rpc][code]`, registered on first use.
    requests: Vec<[OnceLock<Counter>; CODES.len()]>,
    h: Handles,
    samples: AtomicU64,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Metrics").finish_non_exhaustive()
    }
}

fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram};
    describe_counter!(
        REQUESTS_TOTAL,
        Unit::Count,
        "PolicyService RPCs finished, by method and gRPC status code (count)."
    );
    describe_histogram!(
        REQUEST_DURATION_SECONDS,
        Unit::Seconds,
        "Time from request to final gRPC status per PolicyService RPC, in seconds (for Control: the stream's lifetime)."
    );
    describe_histogram!(
        STAGE_DURATION_SECONDS,
        Unit::Seconds,
        "Time per pipeline stage of one model job, in seconds: queue (waiting for the model thread), preprocess (decode, resize, tokenize), prefill (the VLM pass), sample (the action expert), critic."
    );
    describe_counter!(
        ACTS_TOTAL,
        Unit::Count,
        "Act steps served (Act and Control), by clutch mode (count)."
    );
    describe_counter!(
        DELIBERATIONS_TOTAL,
        Unit::Count,
        "Act steps on which the clutch deliberated over N candidates, by clutch mode (auto, always) (count); divided by vla_attc_acts_total of the same mode it is the deliberation rate."
    );
    describe_histogram!(
        UNCERTAINTY,
        Unit::Count,
        "DTW uncertainty U of the first two normalized samples of an Act step (AUTO and ALWAYS), dimensionless."
    );
    describe_counter!(
        CRITIC_COMPARISONS_TOTAL,
        Unit::Count,
        "Critic comparisons: tournament matches plus pairs scored by Compare (count)."
    );
    describe_gauge!(
        QUEUE_DEPTH,
        Unit::Count,
        "Model jobs waiting for the model thread at scrape time (count)."
    );
    describe_gauge!(
        CONTEXTS,
        Unit::Count,
        "Prefilled contexts held at scrape time (count)."
    );
    describe_gauge!(
        CONTEXT_BYTES,
        Unit::Bytes,
        "Memory held by prefilled contexts at scrape time, in bytes."
    );
    describe_counter!(
        CONTEXT_EVICTIONS_TOTAL,
        Unit::Count,
        "Contexts removed, by reason: expired (TTL), lru (byte budget), released (Release) (count)."
    );
    describe_gauge!(SESSIONS, Unit::Count, "Open Control streams (count).");
    describe_counter!(
        SUPERSEDED_TOTAL,
        Unit::Count,
        "Control observations superseded by a newer one before they were served (count)."
    );
    describe_histogram!(
        CONTROL_INTERVAL_SECONDS,
        Unit::Seconds,
        "Time between consecutive responses on one Control stream, in seconds."
    );
    describe_counter!(
        MODEL_PANICS_TOTAL,
        Unit::Count,
        "Model jobs whose model code panicked (a bug; answered INTERNAL) (count)."
    );
}

fn seconds_of_us(us: u64) -> f64 {
    us as f64 * 1e-6
}

impl Metrics {
    /// A registry with every SPEC section 6 metric registered; `model_type` labels
    /// `vla_attc_build_info` (may be empty until the model is known: see
    /// [`Metrics::set_model_type`]).
    pub fn new(model_type: &str) -> Arc<Metrics> {
        let recorder = PrometheusBuilder::new()
            .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), &SECONDS_BUCKETS)
            .and_then(|b| {
                b.set_buckets_for_metric(Matcher::Full(UNCERTAINTY.into()), &UNCERTAINTY_BUCKETS)
            })
            .expect("the bucket lists are not empty")
            .build_recorder();
        let h = metrics::with_local_recorder(&recorder, || {
            describe();
            let stage = |s: &'static str| metrics::histogram!(STAGE_DURATION_SECONDS, "stage" => s);
            let eviction =
                |r: &'static str| metrics::counter!(CONTEXT_EVICTIONS_TOTAL, "reason" => r);
            Handles {
                request_duration: RPC_LABELS
                    .iter()
                    .map(|&rpc| metrics::histogram!(REQUEST_DURATION_SECONDS, "rpc" => rpc))
                    .collect(),
                stages: Stages {
                    queue: stage("queue"),
                    preprocess: stage("preprocess"),
                    prefill: stage("prefill"),
                    sample: stage("sample"),
                    critic: stage("critic"),
                },
                acts: MODES.map(|m| metrics::counter!(ACTS_TOTAL, "mode" => m.as_str())),
                deliberations: MODES.map(|m| {
                    (m != ClutchMode::Never)
                        .then(|| metrics::counter!(DELIBERATIONS_TOTAL, "mode" => m.as_str()))
                }),
                uncertainty: metrics::histogram!(UNCERTAINTY),
                critic_comparisons: metrics::counter!(CRITIC_COMPARISONS_TOTAL),
                queue_depth: metrics::gauge!(QUEUE_DEPTH),
                contexts: metrics::gauge!(CONTEXTS),
                context_bytes: metrics::gauge!(CONTEXT_BYTES),
                evictions: Evictions {
                    expired: eviction("expired"),
                    lru: eviction("lru"),
                    released: eviction("released"),
                },
                sessions: metrics::gauge!(SESSIONS),
                superseded: metrics::counter!(SUPERSEDED_TOTAL),
                control_interval: metrics::histogram!(CONTROL_INTERVAL_SECONDS),
                model_panics: metrics::counter!(MODEL_PANICS_TOTAL),
            }
        });
        let metrics = Metrics {
            handle: recorder.handle(),
            recorder,
            model_type: Mutex::new(model_type.to_owned()),
            requests: RPC_LABELS
                .iter()
                .map(|_| std::array::from_fn(|_| OnceLock::new()))
                .collect(),
            h,
            samples: AtomicU64::new(0),
        };
        // The (rpc, OK) series of every real RPC exist from the start.
        for rpc in 0..RPCS.len() {
            metrics.request_counter(rpc, OK);
        }
        Arc::new(metrics)
    }

    /// Sets the `model_type` label of `vla_attc_build_info` (once the model is loaded).
    pub fn set_model_type(&self, model_type: &str) {
        let mut current = self
            .model_type
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        if *current != model_type {
            model_type.clone_into(&mut current);
        }
    }

    /// One Act step (Act or a Control step): `acts_total{mode}`, `deliberations_total{mode}`
    /// when the clutch deliberated, `uncertainty` when the mode drew two samples (AUTO,
    /// ALWAYS), and the stage durations of `out.timing`.
    pub fn record_act(&self, mode: ClutchMode, out: &ActOutput) {
        let i = MODES.iter().position(|m| *m == mode).unwrap_or(0);
        self.h.acts[i].increment(1);
        let d = &out.deliberation;
        if d.triggered {
            if let Some(c) = &self.h.deliberations[i] {
                c.increment(1);
            }
        }
        if mode != ClutchMode::Never && d.uncertainty.is_finite() {
            self.h.uncertainty.record(f64::from(d.uncertainty));
            self.sampled(1);
        }
        self.record_timing(&out.timing);
    }

    /// The stage durations of one model job (Prefill, Sample, Compare, Act): queue always,
    /// the others when they ran (prefill is the VLM pass without preprocess).
    pub fn record_timing(&self, t: &Timing) {
        let s = &self.h.stages;
        s.queue.record(seconds_of_us(t.queue_us));
        let mut n = 1;
        if t.prefill_us > 0 {
            s.preprocess.record(seconds_of_us(t.preprocess_us));
            s.prefill
                .record(seconds_of_us(t.prefill_us.saturating_sub(t.preprocess_us)));
            n += 2;
        }
        if t.sample_us > 0 {
            s.sample.record(seconds_of_us(t.sample_us));
            n += 1;
        }
        if t.critic_us > 0 {
            s.critic.record(seconds_of_us(t.critic_us));
            n += 1;
        }
        self.sampled(n);
    }

    /// `n` Control observations superseded by newer ones.
    pub fn superseded(&self, n: u64) {
        self.h.superseded.increment(n);
    }

    /// The time between two consecutive responses on one Control stream.
    pub fn control_interval(&self, d: Duration) {
        self.h.control_interval.record(d.as_secs_f64());
        self.sampled(1);
    }

    /// A Control stream opened: `vla_attc_sessions` is one higher until the guard drops.
    pub fn session_opened(&self) -> SessionGuard {
        self.h.sessions.increment(1.0);
        SessionGuard {
            sessions: self.h.sessions.clone(),
        }
    }

    /// The scrape: first sets the gauges and the absolute counters the engine keeps
    /// (queue depth, contexts, context bytes, evictions, critic comparisons, model panics)
    /// from `stats`, then renders the Prometheus text format.
    pub fn render(&self, stats: Option<&EngineStats>) -> String {
        if let Some(s) = stats {
            self.h.queue_depth.set(s.queue_depth as f64);
            self.h.contexts.set(s.contexts as f64);
            self.h.context_bytes.set(s.context_bytes as f64);
            self.h.evictions.expired.absolute(s.evictions.expired);
            self.h.evictions.lru.absolute(s.evictions.lru);
            self.h.evictions.released.absolute(s.evictions.released);
            self.h
                .critic_comparisons
                .absolute(s.worker.critic_comparisons);
            self.h.model_panics.absolute(s.worker.panicked);
        }
        let mut out = self.handle.render();
        let model_type = self
            .model_type
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone();
        // Hand-written so that its `model_type` label can be set once the model is known
        // without leaving a stale series behind.
        out.push_str(&format!(
            "# HELP {BUILD_INFO} Build and model of this server; the value is always 1.\n\
             # TYPE {BUILD_INFO} gauge\n\
             {BUILD_INFO}{{version=\"{}\",model_type=\"{}\"}} 1\n",
            escape_label(env!("CARGO_PKG_VERSION")),
            escape_label(&model_type),
        ));
        out
    }

    /// One finished PolicyService RPC (`rpc` indexes [`RPC_LABELS`], `code` [`CODES`]).
    fn record_request(&self, rpc: usize, code: usize, elapsed: Duration) {
        self.request_counter(rpc, code).increment(1);
        if let Some(h) = self.h.request_duration.get(rpc) {
            h.record(elapsed.as_secs_f64());
            self.sampled(1);
        }
    }

    fn request_counter(&self, rpc: usize, code: usize) -> &Counter {
        let rpc = rpc.min(UNKNOWN_RPC);
        let code = if code < CODES.len() { code } else { UNKNOWN };
        self.requests[rpc][code].get_or_init(|| {
            metrics::with_local_recorder(&self.recorder, || {
                metrics::counter!(REQUESTS_TOTAL, "rpc" => RPC_LABELS[rpc], "code" => CODES[code])
            })
        })
    }

    /// Counts histogram samples; folds them into buckets every [`UPKEEP_EVERY`].
    fn sampled(&self, n: u64) {
        let before = self.samples.fetch_add(n, Ordering::Relaxed);
        if before / UPKEEP_EVERY != (before + n) / UPKEEP_EVERY {
            self.handle.run_upkeep();
        }
    }
}

fn escape_label(v: &str) -> String {
    v.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

/// Keeps `vla_attc_sessions` one higher while it lives.
#[derive(Debug)]
pub struct SessionGuard {
    sessions: Gauge,
}

impl Drop for SessionGuard {
    fn drop(&mut self) {
        self.sessions.decrement(1.0);
    }
}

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

#[derive(Clone)]
struct Scrape {
    metrics: Arc<Metrics>,
    engine: Arc<OnceLock<Engine>>,
}

async fn scrape(
    axum::extract::State(s): axum::extract::State<Scrape>,
) -> ([(http::header::HeaderName, &'static str); 1], String) {
    let engine = s.engine.get();
    if let Some(e) = engine {
        s.metrics.set_model_type(e.info().policy.kind.as_str());
    }
    let stats = engine.map(Engine::stats);
    (
        [(http::header::CONTENT_TYPE, CONTENT_TYPE)],
        s.metrics.render(stats.as_ref()),
    )
}

/// Serves `GET /metrics` on `listener` (with the engine's stats once it is loaded) until
/// `shutdown` resolves.
pub async fn serve_http(
    listener: tokio::net::TcpListener,
    metrics: Arc<Metrics>,
    engine: Arc<OnceLock<Engine>>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = axum::Router::new()
        .route("/metrics", axum::routing::get(scrape))
        .with_state(Scrape { metrics, engine });
    axum::serve(listener, app)
        .with_graceful_shutdown(shutdown)
        .await
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;
    use std::convert::Infallible;

    use http_body::{Body, Frame};
    use tower::{Layer, Service};

    use super::*;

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
            &m.render(None),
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
        let text = m.render(None);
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
        let text = m.render(None);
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

    #[test]
    fn every_name_is_listed_with_help_and_type_before_any_traffic() {
        let m = Metrics::new("pi05");
        let _session = m.session_opened();
        let text = m.render(None);
        for name in SPEC_NAMES.iter().chain([&MODEL_PANICS_TOTAL]) {
            assert!(
                text.contains(&format!("# HELP {name} ")),
                "{name} HELP\n{text}"
            );
            assert!(
                text.contains(&format!("# TYPE {name} ")),
                "{name} TYPE\n{text}"
            );
        }
        assert_eq!(value(&text, "vla_attc_sessions"), Some(1.0));
        assert!(text.contains("model_type=\"pi05\""));
        drop(_session);
        assert_eq!(value(&m.render(None), "vla_attc_sessions"), Some(0.0));
        for mode in ["auto", "never", "always"] {
            let series = format!("{ACTS_TOTAL}{{mode=\"{mode}\"}}");
            assert_eq!(value(&text, &series), Some(0.0), "{series}");
        }
        for le in ["0.0005", "5"] {
            let series = format!("{STAGE_DURATION_SECONDS}_bucket{{stage=\"queue\",le=\"{le}\"}}");
            assert_eq!(value(&text, &series), Some(0.0), "{series}\n{text}");
        }
    }

    #[test]
    fn record_act_counts_by_mode() {
        use crate::engine::service::{Chunks, Deliberation, Selector};
        let m = Metrics::new("pi0");
        let out = |triggered| ActOutput {
            chunk: Chunks {
                count: 1,
                horizon: 1,
                action_dim: 1,
                values: vec![0.0],
            },
            deliberation: Deliberation {
                triggered,
                uncertainty: 3.0,
                threshold: 2.0,
                candidates: 4,
                rounds: 2,
                comparisons: 3,
                winner: 1,
                selector: Selector::Medoid,
            },
            timing: Timing {
                queue_us: 10,
                prefill_us: 3000,
                preprocess_us: 1000,
                sample_us: 4000,
                critic_us: 0,
                total_us: 7100,
            },
            context_id: None,
        };
        m.record_act(ClutchMode::Never, &out(false));
        m.record_act(ClutchMode::Auto, &out(false));
        m.record_act(ClutchMode::Auto, &out(true));
        m.record_act(ClutchMode::Always, &out(true));
        let text = m.render(None);
        for (series, want) in [
            ("vla_attc_acts_total{mode=\"never\"}", 1.0),
            ("vla_attc_acts_total{mode=\"auto\"}", 2.0),
            ("vla_attc_acts_total{mode=\"always\"}", 1.0),
            ("vla_attc_deliberations_total{mode=\"auto\"}", 1.0),
            ("vla_attc_deliberations_total{mode=\"always\"}", 1.0),
            // NEVER draws one sample: no uncertainty.
            ("vla_attc_uncertainty_count", 3.0),
            ("vla_attc_uncertainty_bucket{le=\"5\"}", 3.0),
            ("vla_attc_uncertainty_bucket{le=\"2\"}", 0.0),
            (
                "vla_attc_stage_duration_seconds_count{stage=\"critic\"}",
                0.0,
            ),
            (
                "vla_attc_stage_duration_seconds_sum{stage=\"prefill\"}",
                4.0 * 0.002,
            ),
            (
                "vla_attc_stage_duration_seconds_sum{stage=\"preprocess\"}",
                4.0 * 0.001,
            ),
        ] {
            let got = value(&text, series).unwrap_or(f64::NAN);
            assert!(
                (got - want).abs() < 1e-9,
                "{series}: {got} != {want}\n{text}"
            );
        }
        assert!(!text.contains("vla_attc_deliberations_total{mode=\"never\"}"));
    }

    #[test]
    fn histograms_are_folded_without_scrapes() {
        let m = Metrics::new("pi0");
        for _ in 0..3 * UPKEEP_EVERY {
            m.control_interval(Duration::from_millis(20));
        }
        let text = m.render(None);
        let series = format!("{CONTROL_INTERVAL_SECONDS}_count");
        assert_eq!(value(&text, &series), Some((3 * UPKEEP_EVERY) as f64));
        let series = format!("{CONTROL_INTERVAL_SECONDS}_bucket{{le=\"0.01\"}}");
        assert_eq!(value(&text, &series), Some(0.0));
    }
}
