//! [`Metrics`]: one server's Prometheus registry.
//!
//! Invariants:
//! - No global recorder: each server owns one [`Metrics`] with its own
//!   [`PrometheusRecorder`], so servers (and tests) in one process never share counters.
//! - Every name of [`NAMES`] is registered and described (HELP text that states the unit,
//!   plus [`metrics::Unit`]) when the [`Metrics`] is made, with its known label values, so
//!   every scrape lists every name.
//! - `vla_attc_deliberations_total` carries the `mode` label (`auto`, `always`), so
//!   `rate(vla_attc_deliberations_total{mode="auto"}) / rate(vla_attc_acts_total{mode="auto"})`
//!   is the deliberation rate, exact even with ALWAYS traffic.
//! - Gauges and the counters the engine keeps itself are read from the [`Source`] at
//!   scrape time; the source is weak, so a registry never keeps an engine alive.
//! - Histogram samples are folded into their buckets on every scrape and, without
//!   scrapes, every [`UPKEEP_EVERY`] samples, so memory stays bounded.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock, PoisonError};
use std::time::Duration;

use metrics::{Counter, Gauge, Histogram};
use metrics_exporter_prometheus::{
    Matcher, PrometheusBuilder, PrometheusHandle, PrometheusRecorder,
};

use super::names::*;

/// Histogram samples between two upkeeps when nobody scrapes.
pub const UPKEEP_EVERY: u64 = 1024;

/// What the engine reports at scrape time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Snapshot {
    pub model_type: &'static str,
    pub queue_depth: usize,
    pub contexts: usize,
    pub context_bytes: usize,
    pub evictions_expired: u64,
    pub evictions_lru: u64,
    pub evictions_released: u64,
    pub critic_comparisons: u64,
    pub model_panics: u64,
    /// Whether the model thread still runs.
    pub model_up: bool,
    pub requests_in_flight: usize,
}

/// Reads a [`Snapshot`]; `None` once the engine behind it is gone.
pub type Source = Box<dyn Fn() -> Option<Snapshot> + Send + Sync>;

/// The stages one model job ran, in microseconds; `None` = the stage did not run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StageTimes {
    pub queue_us: u64,
    pub preprocess_us: Option<u64>,
    /// The VLM pass alone (without preprocess).
    pub prefill_us: Option<u64>,
    pub sample_us: Option<u64>,
    pub critic_us: Option<u64>,
}

/// `[frontend]` of one metric.
type PerFrontend<T> = [T; Frontend::ALL.len()];

/// The handles registered once at start.
struct Handles {
    request_duration: Vec<Histogram>,
    /// `[frontend][stage]` in [`STAGES`] order.
    stages: PerFrontend<[Histogram; STAGES.len()]>,
    /// `[frontend][mode]` in [`MODES`] order.
    acts: PerFrontend<[Counter; MODES.len()]>,
    /// `[frontend][mode]`; `never` is not registered (it never deliberates).
    deliberations: PerFrontend<[Option<Counter>; MODES.len()]>,
    uncertainty: PerFrontend<Histogram>,
    critic_comparisons: Counter,
    queue_depth: Gauge,
    contexts: Gauge,
    context_bytes: Gauge,
    /// In [`EVICTION_REASONS`] order.
    evictions: [Counter; EVICTION_REASONS.len()],
    sessions: Gauge,
    superseded: Counter,
    control_interval: Histogram,
    model_panics: Counter,
    model_up: Gauge,
    requests_in_flight: Gauge,
    /// In [`SHED_REASONS`] order.
    shed: [Counter; SHED_REASONS.len()],
    /// `[stage]` in [`ITERATION_STAGES`] order.
    batch_rows: [Histogram; ITERATION_STAGES.len()],
    iteration: [Histogram; ITERATION_STAGES.len()],
}

/// One server's metrics; share it as `Arc<Metrics>`.
pub struct Metrics {
    recorder: PrometheusRecorder,
    handle: PrometheusHandle,
    model_type: Mutex<String>,
    source: Mutex<Option<Source>>,
    /// `[rpc][code]` (the last rpc row is `unknown`), registered on first use.
    requests: Vec<[OnceLock<Counter>; CODES.len()]>,
    h: Handles,
    samples: AtomicU64,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Metrics").finish_non_exhaustive()
    }
}

fn seconds_of_us(us: u64) -> f64 {
    us as f64 * 1e-6
}

fn rpc_label(rpc: usize) -> &'static str {
    RPCS.get(rpc).copied().unwrap_or(UNKNOWN_RPC)
}

impl Metrics {
    /// A registry with every metric of [`NAMES`] registered; `model_type` labels
    /// `vla_attc_build_info` (may be empty until the model is known).
    pub fn new(model_type: &str) -> Arc<Metrics> {
        let recorder = PrometheusBuilder::new()
            .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), &SECONDS_BUCKETS)
            .and_then(|b| {
                b.set_buckets_for_metric(Matcher::Full(UNCERTAINTY.into()), &UNCERTAINTY_BUCKETS)
            })
            .and_then(|b| {
                b.set_buckets_for_metric(Matcher::Full(BATCH_ROWS.into()), &BATCH_ROWS_BUCKETS)
            })
            .expect("the bucket lists are not empty")
            .build_recorder();
        let h = metrics::with_local_recorder(&recorder, || {
            describe();
            Handles {
                request_duration: (0..=RPCS.len())
                    .map(|rpc| metrics::histogram!(REQUEST_DURATION_SECONDS, "rpc" => rpc_label(rpc)))
                    .collect(),
                stages: Frontend::ALL.map(|f| {
                    STAGES.map(|s| {
                        metrics::histogram!(STAGE_DURATION_SECONDS, "stage" => s, "frontend" => f.as_str())
                    })
                }),
                acts: Frontend::ALL.map(|f| {
                    MODES.map(|m| metrics::counter!(ACTS_TOTAL, "mode" => m, "frontend" => f.as_str()))
                }),
                deliberations: Frontend::ALL.map(|f| {
                    MODES.map(|m| {
                        (m != "never").then(|| {
                            metrics::counter!(DELIBERATIONS_TOTAL, "mode" => m, "frontend" => f.as_str())
                        })
                    })
                }),
                uncertainty: Frontend::ALL
                    .map(|f| metrics::histogram!(UNCERTAINTY, "frontend" => f.as_str())),
                critic_comparisons: metrics::counter!(CRITIC_COMPARISONS_TOTAL),
                queue_depth: metrics::gauge!(QUEUE_DEPTH),
                contexts: metrics::gauge!(CONTEXTS),
                context_bytes: metrics::gauge!(CONTEXT_BYTES),
                evictions: EVICTION_REASONS
                    .map(|r| metrics::counter!(CONTEXT_EVICTIONS_TOTAL, "reason" => r)),
                sessions: metrics::gauge!(SESSIONS),
                superseded: metrics::counter!(SUPERSEDED_TOTAL),
                control_interval: metrics::histogram!(CONTROL_INTERVAL_SECONDS),
                model_panics: metrics::counter!(MODEL_PANICS_TOTAL),
                model_up: metrics::gauge!(MODEL_UP),
                requests_in_flight: metrics::gauge!(REQUESTS_IN_FLIGHT),
                shed: SHED_REASONS.map(|r| metrics::counter!(DELIBERATIONS_SHED_TOTAL, "reason" => r)),
                batch_rows: ITERATION_STAGES.map(|s| metrics::histogram!(BATCH_ROWS, "stage" => s)),
                iteration: ITERATION_STAGES
                    .map(|s| metrics::histogram!(ITERATION_SECONDS, "stage" => s)),
            }
        });
        let metrics = Metrics {
            handle: recorder.handle(),
            recorder,
            model_type: Mutex::new(model_type.to_owned()),
            source: Mutex::new(None),
            requests: (0..=RPCS.len())
                .map(|_| std::array::from_fn(|_| OnceLock::new()))
                .collect(),
            h,
            samples: AtomicU64::new(0),
        };
        // The (rpc, OK) series of every real RPC exist from the start.
        for rpc in 0..RPCS.len() {
            metrics.request_counter(rpc, 0);
        }
        Arc::new(metrics)
    }

    /// Sets where the scrape-time gauges come from (the engine, once it is loaded).
    pub fn set_source(&self, source: Source) {
        *self.source.lock().unwrap_or_else(PoisonError::into_inner) = Some(source);
    }

    /// One Act step: `acts_total{mode,frontend}`, `deliberations_total{mode,frontend}` when
    /// the clutch deliberated, `uncertainty{frontend}` when the step drew two samples, and
    /// the stage durations. `mode` is one of [`MODES`].
    pub fn record_act(
        &self,
        frontend: Frontend,
        mode: &str,
        deliberated: bool,
        uncertainty: Option<f32>,
        stages: &StageTimes,
    ) {
        let f = frontend.index();
        let Some(m) = MODES.iter().position(|x| *x == mode) else {
            debug_assert!(false, "unknown mode label {mode}");
            return;
        };
        self.h.acts[f][m].increment(1);
        if deliberated {
            if let Some(c) = &self.h.deliberations[f][m] {
                c.increment(1);
            }
        }
        if let Some(u) = uncertainty.filter(|u| u.is_finite()) {
            self.h.uncertainty[f].record(f64::from(u));
            self.sampled(1);
        }
        self.record_stages(frontend, stages);
    }

    /// The stage durations of one model job (Prefill, Sample, Compare, Act).
    pub fn record_stages(&self, frontend: Frontend, t: &StageTimes) {
        let s = &self.h.stages[frontend.index()];
        let ran = [
            Some(t.queue_us),
            t.preprocess_us,
            t.prefill_us,
            t.sample_us,
            t.critic_us,
        ];
        let mut n = 0;
        for (h, us) in s.iter().zip(ran) {
            if let Some(us) = us {
                h.record(seconds_of_us(us));
                n += 1;
            }
        }
        self.sampled(n);
    }

    /// One stage of a scheduler iteration: `rows` of work in `took` (`stage` is one of
    /// [`ITERATION_STAGES`]).
    pub fn record_iteration(&self, stage: &str, rows: usize, took: Duration) {
        let Some(i) = ITERATION_STAGES.iter().position(|s| *s == stage) else {
            debug_assert!(false, "unknown stage label {stage}");
            return;
        };
        self.h.batch_rows[i].record(rows as f64);
        self.h.iteration[i].record(took.as_secs_f64());
        self.sampled(2);
    }

    /// A deliberation shed for `reason` (one of [`SHED_REASONS`]).
    pub fn record_shed(&self, reason: &str) {
        if let Some(i) = SHED_REASONS.iter().position(|r| *r == reason) {
            self.h.shed[i].increment(1);
        }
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

    /// One finished PolicyService RPC: `rpc` indexes [`RPCS`] (past the end: `unknown`),
    /// `code` is the gRPC code number (past [`CODES`]: `UNKNOWN`).
    pub fn record_request(&self, rpc: usize, code: usize, elapsed: Duration) {
        self.request_counter(rpc, code).increment(1);
        let rpc = rpc.min(RPCS.len());
        self.h.request_duration[rpc].record(elapsed.as_secs_f64());
        self.sampled(1);
    }

    /// The scrape: first sets the gauges and the absolute counters the engine keeps from
    /// the [`Source`], then renders the Prometheus text format.
    pub fn render(&self) -> String {
        let snapshot = self
            .source
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .as_ref()
            .and_then(|s| s());
        if let Some(s) = snapshot {
            self.set_model_type(s.model_type);
            self.h.queue_depth.set(s.queue_depth as f64);
            self.h.contexts.set(s.contexts as f64);
            self.h.context_bytes.set(s.context_bytes as f64);
            let [expired, lru, released] = &self.h.evictions;
            expired.absolute(s.evictions_expired);
            lru.absolute(s.evictions_lru);
            released.absolute(s.evictions_released);
            self.h.critic_comparisons.absolute(s.critic_comparisons);
            self.h.model_panics.absolute(s.model_panics);
            self.h.model_up.set(if s.model_up { 1.0 } else { 0.0 });
            self.h.requests_in_flight.set(s.requests_in_flight as f64);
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

    fn set_model_type(&self, model_type: &str) {
        let mut current = self
            .model_type
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        if *current != model_type {
            model_type.clone_into(&mut current);
        }
    }

    fn request_counter(&self, rpc: usize, code: usize) -> &Counter {
        let rpc = rpc.min(RPCS.len());
        // 2 = UNKNOWN
        let code = if code < CODES.len() { code } else { 2 };
        self.requests[rpc][code].get_or_init(|| {
            metrics::with_local_recorder(&self.recorder, || {
                metrics::counter!(REQUESTS_TOTAL, "rpc" => rpc_label(rpc), "code" => CODES[code])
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The value of one exact series line (`name{labels}`) of a scrape.
    fn value(text: &str, series: &str) -> Option<f64> {
        text.lines()
            .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
    }

    #[test]
    fn every_name_is_listed_with_help_and_type_before_any_traffic() {
        let m = Metrics::new("pi05");
        let session = m.session_opened();
        let text = m.render();
        for name in NAMES {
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
        drop(session);
        assert_eq!(value(&m.render(), "vla_attc_sessions"), Some(0.0));
        for f in Frontend::ALL {
            for mode in MODES {
                let series = format!(
                    "{ACTS_TOTAL}{{mode=\"{mode}\",frontend=\"{}\"}}",
                    f.as_str()
                );
                assert_eq!(value(&text, &series), Some(0.0), "{series}");
            }
        }
        for le in ["0.0005", "5"] {
            let series = format!(
                "{STAGE_DURATION_SECONDS}_bucket{{stage=\"queue\",frontend=\"openpi\",le=\"{le}\"}}"
            );
            assert_eq!(value(&text, &series), Some(0.0), "{series}\n{text}");
        }
    }

    #[test]
    fn record_act_counts_by_mode_and_frontend() {
        let m = Metrics::new("pi0");
        let stages = StageTimes {
            queue_us: 10,
            preprocess_us: Some(1000),
            prefill_us: Some(2000),
            sample_us: Some(4000),
            critic_us: None,
        };
        m.record_act(Frontend::Grpc, "never", false, None, &stages);
        m.record_act(Frontend::Grpc, "auto", false, Some(3.0), &stages);
        m.record_act(Frontend::Openpi, "auto", true, Some(3.0), &stages);
        m.record_act(Frontend::Control, "always", true, Some(3.0), &stages);
        let text = m.render();
        for (series, want) in [
            ("vla_attc_acts_total{mode=\"never\",frontend=\"grpc\"}", 1.0),
            ("vla_attc_acts_total{mode=\"auto\",frontend=\"grpc\"}", 1.0),
            (
                "vla_attc_acts_total{mode=\"auto\",frontend=\"openpi\"}",
                1.0,
            ),
            (
                "vla_attc_acts_total{mode=\"always\",frontend=\"control\"}",
                1.0,
            ),
            (
                "vla_attc_deliberations_total{mode=\"auto\",frontend=\"openpi\"}",
                1.0,
            ),
            (
                "vla_attc_deliberations_total{mode=\"auto\",frontend=\"grpc\"}",
                0.0,
            ),
            (
                "vla_attc_deliberations_total{mode=\"always\",frontend=\"control\"}",
                1.0,
            ),
            ("vla_attc_uncertainty_count{frontend=\"grpc\"}", 1.0),
            (
                "vla_attc_uncertainty_bucket{frontend=\"openpi\",le=\"5\"}",
                1.0,
            ),
            (
                "vla_attc_uncertainty_bucket{frontend=\"openpi\",le=\"2\"}",
                0.0,
            ),
            (
                "vla_attc_stage_duration_seconds_count{stage=\"critic\",frontend=\"grpc\"}",
                0.0,
            ),
            (
                "vla_attc_stage_duration_seconds_sum{stage=\"prefill\",frontend=\"grpc\"}",
                2.0 * 0.002,
            ),
            (
                "vla_attc_stage_duration_seconds_sum{stage=\"preprocess\",frontend=\"openpi\"}",
                0.001,
            ),
        ] {
            let got = value(&text, series).unwrap_or(f64::NAN);
            assert!(
                (got - want).abs() < 1e-9,
                "{series}: {got} != {want}\n{text}"
            );
        }
        assert!(!text.contains("vla_attc_deliberations_total{mode=\"never\""));
    }

    #[test]
    fn the_source_sets_gauges_at_scrape_time_and_a_gone_source_is_ignored() {
        let m = Metrics::new("");
        m.set_source(Box::new(|| {
            Some(Snapshot {
                model_type: "pi0",
                queue_depth: 3,
                contexts: 2,
                context_bytes: 4096,
                evictions_lru: 5,
                critic_comparisons: 7,
                ..Snapshot::default()
            })
        }));
        let text = m.render();
        assert_eq!(value(&text, QUEUE_DEPTH), Some(3.0));
        assert_eq!(value(&text, CONTEXT_BYTES), Some(4096.0));
        assert_eq!(
            value(&text, "vla_attc_context_evictions_total{reason=\"lru\"}"),
            Some(5.0)
        );
        assert_eq!(value(&text, CRITIC_COMPARISONS_TOTAL), Some(7.0));
        assert!(text.contains("model_type=\"pi0\""));
        m.set_source(Box::new(|| None));
        assert_eq!(value(&m.render(), QUEUE_DEPTH), Some(3.0));
    }

    #[test]
    fn unknown_rpcs_and_codes_are_bounded() {
        let m = Metrics::new("pi0");
        m.record_request(99, 3, Duration::from_millis(1));
        m.record_request(4, 99, Duration::from_millis(1));
        let text = m.render();
        assert_eq!(
            value(
                &text,
                "vla_attc_requests_total{rpc=\"unknown\",code=\"INVALID_ARGUMENT\"}"
            ),
            Some(1.0)
        );
        assert_eq!(
            value(
                &text,
                "vla_attc_requests_total{rpc=\"Act\",code=\"UNKNOWN\"}"
            ),
            Some(1.0)
        );
    }

    #[test]
    fn histograms_are_folded_without_scrapes() {
        let m = Metrics::new("pi0");
        for _ in 0..3 * UPKEEP_EVERY {
            m.control_interval(Duration::from_millis(20));
        }
        let text = m.render();
        let series = format!("{CONTROL_INTERVAL_SECONDS}_count");
        assert_eq!(value(&text, &series), Some((3 * UPKEEP_EVERY) as f64));
        let series = format!("{CONTROL_INTERVAL_SECONDS}_bucket{{le=\"0.01\"}}");
        assert_eq!(value(&text, &series), Some(0.0));
    }
}
