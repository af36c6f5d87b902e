//! How an [`super::Engine`] starts: queue, contexts, limits, calibration, critic, metrics.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use super::admission::AdmissionLimits;
use super::types::Limits;
use crate::method::calibration::{Calibration, ClutchDefaults};
use crate::telemetry::Metrics;

/// Where the Relative Action Critic comes from (loaded on the model thread after the
/// policy, for that policy).
#[derive(Debug, Clone, PartialEq)]
pub enum CriticSource {
    /// A critic directory (`config.json` + `model.safetensors`), `serve --critic DIR`.
    Dir(PathBuf),
    /// A random critic written for the loaded policy at start-up (the embedded demo model;
    /// its preferences mean nothing).
    Random { d_model: usize, seed: u64 },
}

/// How to start an [`Engine`].
#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// Jobs that may wait for the model; more are refused with `ResourceExhausted`.
    pub queue_capacity: usize,
    /// What the requests in flight may hold, from admission (before any decoding) to their
    /// answer; past it they are refused with `ResourceExhausted` at once. With the decode
    /// permits it bounds what requests can make the server hold
    /// (`docs/API.md#memory-per-request`).
    pub admission: AdmissionLimits,
    /// How long a context lives after its last use.
    pub context_ttl: Duration,
    /// Bytes all contexts may hold together; the least recently used go first.
    pub context_budget_bytes: usize,
    /// Bytes the contexts of one caller (token identity, else peer address) may hold; past
    /// it the caller's own least recently used go first (`--context-quota-bytes`).
    pub context_quota_bytes: usize,
    pub limits: Limits,
    /// The clutch calibration (`serve --calibration`); percentiles need one.
    pub calibration: Option<Calibration>,
    /// Without a calibration: compute one at start from synthetic observations (the
    /// embedded demo model only; such a threshold means nothing for a real robot).
    pub demo_calibration: Option<DemoCalibration>,
    /// What AUTO uses when the request names no threshold or percentile.
    pub clutch_defaults: ClutchDefaults,
    /// The critic, if any; a critic that fails to load fails the start.
    pub critic: Option<CriticSource>,
    /// Where the engine records its metrics (a private registry unless the server shares
    /// its own).
    pub metrics: Arc<Metrics>,
    /// The scheduler's budgets.
    pub scheduler: SchedulerConfig,
    /// Called on the model thread at the start of every scheduler iteration with its
    /// number (from 0). A seam for fault-injection tests: a hook that panics is an
    /// iteration that panics (`tests/scheduler.rs`). `None` in every server.
    pub iteration_hook: Option<IterationHook>,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            queue_capacity: 64,
            admission: AdmissionLimits::default(),
            context_ttl: Duration::from_secs(30),
            context_budget_bytes: 4 << 30,
            context_quota_bytes: 1 << 30,
            limits: Limits::default(),
            calibration: None,
            demo_calibration: None,
            clutch_defaults: ClutchDefaults::default(),
            critic: None,
            metrics: Metrics::new(""),
            scheduler: SchedulerConfig::default(),
            iteration_hook: None,
        }
    }
}

/// A calibration computed at start from random observations: for each, two samples from
/// one prefill and their DTW.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DemoCalibration {
    pub observations: usize,
    /// Seed of the random images, states and sampling noise.
    pub seed: u64,
}

impl Default for DemoCalibration {
    fn default() -> Self {
        DemoCalibration {
            observations: 16,
            seed: 0,
        }
    }
}

/// The scheduler's budgets (`serve --max-batch-prefill-tokens --max-batch-rows
/// --max-wait-iterations`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SchedulerConfig {
    /// Prefix tokens one iteration's prefill may hold (at least one observation runs).
    pub max_batch_prefill_tokens: usize,
    /// Rows one Euler step holds when base and deliberation rows compete.
    pub max_batch_rows: usize,
    /// Times in a row ready work may be left out of an iteration before it goes first.
    pub max_wait_iterations: usize,
    /// A request is due at its deadline but at most this long after it arrived (and this
    /// long after arrival without a deadline): the order of scheduling.
    pub due_within: Duration,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        SchedulerConfig {
            max_batch_prefill_tokens: 4096,
            max_batch_rows: 16,
            max_wait_iterations: 4,
            due_within: Duration::from_secs(1),
        }
    }
}

/// Called on the model thread at the start of every iteration with its number (from 0):
/// the fault-injection seam of `EngineConfig::iteration_hook`.
#[derive(Clone)]
pub struct IterationHook(pub Arc<dyn Fn(u64) + Send + Sync>);

impl std::fmt::Debug for IterationHook {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("IterationHook")
    }
}
