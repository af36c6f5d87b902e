//! Telemetry: the Prometheus metrics every front end and the engine record into.
//!
//! A leaf: it knows metric names, label tables and the registry, and nothing of the
//! engine, the model or any transport. The engine records what every front end passes
//! through (acts, deliberations, uncertainty, stage durations, with a `frontend` label) and
//! registers itself as the source of the scrape-time gauges; the gRPC front end records its
//! RPCs (`api::metrics_layer`) and Control sessions; [`http::serve_http`] serves the scrape.
//! The metric table is `docs/METRICS.md`.

pub mod http;
pub mod names;
mod registry;

pub use names::*;
pub use registry::{Metrics, SessionGuard, Snapshot, Source, StageTimes, UPKEEP_EVERY};
