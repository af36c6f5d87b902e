//! Metric names, units and label tables: the contract of `docs/METRICS.md`.
//!
//! Invariant: every label value comes from a table here, never from request content, so
//! the number of series is bounded.

use metrics::Unit;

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
pub const MODEL_PANICS_TOTAL: &str = "vla_attc_model_panics_total";
pub const DELIBERATIONS_SHED_TOTAL: &str = "vla_attc_deliberations_shed_total";
pub const BATCH_ROWS: &str = "vla_attc_batch_rows";
pub const ITERATION_SECONDS: &str = "vla_attc_iteration_seconds";
pub const MODEL_UP: &str = "vla_attc_model_up";
pub const REQUESTS_IN_FLIGHT: &str = "vla_attc_requests_in_flight";

/// Every metric family a scrape lists, from the first scrape on (`docs/METRICS.md`).
pub const NAMES: [&str; 21] = [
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
    MODEL_PANICS_TOTAL,
    DELIBERATIONS_SHED_TOTAL,
    BATCH_ROWS,
    ITERATION_SECONDS,
    MODEL_UP,
    REQUESTS_IN_FLIGHT,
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

/// Upper bounds of `vla_attc_batch_rows`: observations, rows or pairs in one scheduler
/// iteration's stage, powers of two.
pub const BATCH_ROWS_BUCKETS: [f64; 10] =
    [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0];

/// The `Content-Type` of a scrape (Prometheus text format 0.0.4).
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// The RPCs of `vla_attc.v1.PolicyService`, the values of the `rpc` label.
pub const RPCS: [&str; 7] = [
    "GetInfo", "Prefill", "Sample", "Compare", "Act", "Control", "Release",
];

/// `rpc` label of a method the service does not have.
pub const UNKNOWN_RPC: &str = "unknown";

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

/// The clutch modes, the values of the `mode` label.
pub const MODES: [&str; 3] = ["auto", "never", "always"];

/// The stages of a model job, the values of the `stage` label of
/// `vla_attc_stage_duration_seconds`.
pub const STAGES: [&str; 5] = ["queue", "preprocess", "prefill", "sample", "critic"];

/// The stages of one scheduler iteration, the values of the `stage` label of
/// `vla_attc_batch_rows` and `vla_attc_iteration_seconds`.
pub const ITERATION_STAGES: [&str; 3] = ["prefill", "sample", "critic"];

/// Why a deliberation was shed, the values of the `reason` label of
/// `vla_attc_deliberations_shed_total`.
pub const SHED_REASONS: [&str; 1] = ["deadline"];

/// Context eviction reasons, the values of the `reason` label.
pub const EVICTION_REASONS: [&str; 3] = ["expired", "lru", "released"];

/// Which front end a request came through: the `frontend` label.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub enum Frontend {
    /// A unary gRPC call (Prefill, Sample, Compare, Act).
    Grpc,
    /// A step of a gRPC `Control` stream.
    Control,
    /// The openpi websocket endpoint.
    Openpi,
    /// An offline job (calibrate, curate, eval) or other in-process caller.
    #[default]
    Job,
}

impl Frontend {
    /// Every front end, in label order.
    pub const ALL: [Frontend; 4] = [
        Frontend::Grpc,
        Frontend::Control,
        Frontend::Openpi,
        Frontend::Job,
    ];

    /// The label value.
    pub fn as_str(self) -> &'static str {
        match self {
            Frontend::Grpc => "grpc",
            Frontend::Control => "control",
            Frontend::Openpi => "openpi",
            Frontend::Job => "job",
        }
    }

    pub(crate) fn index(self) -> usize {
        self as usize
    }
}

/// Registers HELP texts and units (with the local recorder installed).
pub(crate) fn describe() {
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
        "Time per pipeline stage of one model job, by front end, in seconds: queue (waiting for the model thread), preprocess (decode, resize, tokenize), prefill (the VLM pass), sample (the action expert), critic."
    );
    describe_counter!(
        ACTS_TOTAL,
        Unit::Count,
        "Act steps served, by clutch mode and front end (grpc, control, openpi, job) (count)."
    );
    describe_counter!(
        DELIBERATIONS_TOTAL,
        Unit::Count,
        "Act steps on which the clutch deliberated over N candidates, by clutch mode (auto, always) and front end (count); divided by vla_attc_acts_total of the same mode it is the deliberation rate."
    );
    describe_histogram!(
        UNCERTAINTY,
        Unit::Count,
        "DTW uncertainty U of the first two normalized samples of an Act step (AUTO and ALWAYS), by front end, dimensionless."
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
        DELIBERATIONS_SHED_TOTAL,
        Unit::Count,
        "AUTO deliberations the clutch wanted but did not run, by reason: deadline (it could not finish inside the caller's deadline at the current load; the first chunk was answered) (count)."
    );
    describe_histogram!(
        BATCH_ROWS,
        Unit::Count,
        "Work in one scheduler iteration, by stage: prefill (observations), sample (rows stepped), critic (pairs scored) (count)."
    );
    describe_histogram!(
        ITERATION_SECONDS,
        Unit::Seconds,
        "Time of one scheduler iteration's stage (prefill, sample: one Euler step, critic), in seconds."
    );
    describe_counter!(
        MODEL_PANICS_TOTAL,
        Unit::Count,
        "Model jobs whose model code panicked (a bug; answered INTERNAL) (count)."
    );
    describe_gauge!(
        MODEL_UP,
        Unit::Count,
        "1 while the model thread runs; 0 before the model is loaded and once the thread has ended (the server then reports NOT_SERVING and exits non-zero) (count)."
    );
    describe_gauge!(
        REQUESTS_IN_FLIGHT,
        Unit::Count,
        "Requests the engine holds now, from admission (before any decoding) to their answer; at most --max-in-flight (count)."
    );
}
