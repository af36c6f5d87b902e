//! The engine's domain types: what it serves ([`EngineInfo`]), the clutch's modes and
//! selectors, and what it answers (chunks, deliberation, timing); the value types the
//! engine's files share (context ids, shed reasons, RTC reports, the worker's counters).
//! A leaf: it uses no other file of the engine but `error`, `fields` and `contexts`.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::contexts::Evictions;
use super::error::EngineError;
use super::fields::{invalid, Field, FieldNames};
use crate::model::PolicyInfo;
use crate::telemetry::{Frontend, StageTimes};

/// How much test-time compute a step gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClutchMode {
    /// Deliberate only when the uncertainty exceeds the threshold.
    Auto,
    /// One sample, plain PI0.
    Never,
    /// Always deliberate (the paper's "Full").
    Always,
}

impl ClutchMode {
    /// A short stable label for metrics and logs.
    pub fn as_str(&self) -> &'static str {
        match self {
            ClutchMode::Auto => "auto",
            ClutchMode::Never => "never",
            ClutchMode::Always => "always",
        }
    }
}

/// How a winner is chosen among candidates.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Selector {
    /// `Critic` when a critic is loaded, else `Medoid`.
    #[default]
    Default,
    /// The Relative Action Critic tournament.
    Critic,
    /// The candidate with the least summed DTW to the others.
    Medoid,
}

/// Bounds on requests, enforced by the API and reported by GetInfo.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    pub max_samples: usize,
    pub max_candidates: usize,
    pub max_steps: usize,
    pub max_image_side: u32,
    pub max_instruction_bytes: usize,
    /// `token_ids` an observation may carry (the ids past the model's
    /// `tokenizer_max_length` are dropped, as before).
    pub max_token_ids: usize,
    pub max_pairs: usize,
    /// Decoded pixels (width x height, summed over the images) one observation may need;
    /// checked from the headers before anything is decoded.
    pub max_decoded_pixels: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_samples: 64,
            max_candidates: 64,
            max_steps: 100,
            max_image_side: 4096,
            max_instruction_bytes: 4096,
            max_token_ids: 4096,
            max_pairs: 256,
            // Four 1920x1080 cameras fit; a 4096x4096 image (16.8 M) does not.
            max_decoded_pixels: 1 << 23,
        }
    }
}

/// Clutch settings; in [`EngineInfo::default_clutch`] they are what zeros resolve to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClutchSettings {
    pub mode: ClutchMode,
    pub threshold: Option<f32>,
    pub percentile: Option<f32>,
    pub num_candidates: usize,
    pub num_steps: usize,
    pub selector: Selector,
    pub symmetric: bool,
}

/// What the engine serves.
#[derive(Debug, Clone)]
pub struct EngineInfo {
    pub policy: PolicyInfo,
    pub critic_loaded: bool,
    pub calibration_loaded: bool,
    pub default_clutch: ClutchSettings,
    pub limits: Limits,
    /// How long a context lives after its last use.
    pub context_ttl: Duration,
}

/// Action chunks: `[count, horizon, action_dim]` row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunks {
    pub count: usize,
    pub horizon: usize,
    pub action_dim: usize,
    pub values: Vec<f32>,
}

impl Chunks {
    /// Chunk `i`, `[horizon, action_dim]`.
    pub fn chunk(&self, i: usize) -> &[f32] {
        let len = self.horizon * self.action_dim;
        &self.values[i * len..(i + 1) * len]
    }
}

/// A duration in whole microseconds, as [`Timing`] counts (saturating).
pub(crate) fn micros(d: Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX)
}

/// Where the time of one request went, in microseconds. The model thread fills in the
/// stages; [`Timing::finished`] adds the total when the answer leaves the engine.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Timing {
    pub queue_us: u64,
    /// Preprocess and the VLM pass together.
    pub prefill_us: u64,
    /// The part of `prefill_us` spent in preprocess (decode, resize, tokenize); not in the
    /// proto's `Timing`.
    pub preprocess_us: u64,
    pub sample_us: u64,
    /// In the critic: its per-context K/V build (when not built before) and every pass.
    pub critic_us: u64,
    pub total_us: u64,
}

impl Timing {
    /// With the total: the time since `start` (the request's arrival at the engine).
    pub fn finished(self, start: Instant) -> Timing {
        Timing {
            total_us: micros(start.elapsed()),
            ..self
        }
    }

    /// The stages that ran, for the metrics (prefill is the VLM pass without preprocess).
    pub fn stages(&self) -> StageTimes {
        let ran = |us: u64| (us > 0).then_some(us);
        StageTimes {
            queue_us: self.queue_us,
            preprocess_us: ran(self.prefill_us).map(|_| self.preprocess_us),
            prefill_us: ran(self.prefill_us).map(|us| us.saturating_sub(self.preprocess_us)),
            sample_us: ran(self.sample_us),
            critic_us: ran(self.critic_us),
        }
    }
}

/// The answer of [`Engine::prefill`].
#[derive(Debug, Clone)]
pub struct PrefillOutput {
    pub context_id: String,
    pub expires_in: Duration,
    pub prefix_tokens: usize,
    pub timing: Timing,
}

/// The answer of [`Engine::sample`].
#[derive(Debug, Clone)]
pub struct SampleOutput {
    /// In robot units.
    pub chunks: Chunks,
    /// The same chunks normalized (the space of DTW and the critic).
    pub normalized: Chunks,
    /// DTW of the first two normalized chunks; 0 with one sample.
    pub uncertainty: f32,
    pub timing: Timing,
    /// What real-time chunking did, when the request had it.
    pub rtc: Option<RtcReport>,
}

/// Pairs of chunks for [`Engine::compare`]: `a` and `b` are each `[count, horizon,
/// action_dim]` row-major, in robot units.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkPairs {
    pub count: usize,
    pub a: Vec<f32>,
    pub b: Vec<f32>,
}

/// The answer of [`Engine::compare`].
#[derive(Debug, Clone)]
pub struct CompareOutput {
    /// `p(a_k > b_k)` per pair, in order.
    pub p: Vec<f32>,
    pub timing: Timing,
}

/// Who asks and until when: the identity contexts are bound to (when auth is on) and the
/// client's deadline, past which the work is skipped and DEADLINE_EXCEEDED answered.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Caller {
    pub owner: Option<Arc<str>>,
    pub deadline: Option<Instant>,
    /// The front end the request came through (the `frontend` metric label).
    pub frontend: Frontend,
    /// The client's address, when the front end knows it (the context quota's tenant
    /// without auth).
    pub peer: Option<std::net::IpAddr>,
}

impl Caller {
    /// Whose share of the context store this caller uses: its token identity, else its
    /// peer address, else the one anonymous tenant.
    pub fn tenant(&self) -> String {
        match (&self.owner, self.peer) {
            (Some(owner), _) => format!("id:{owner}"),
            (None, Some(ip)) => format!("ip:{ip}"),
            (None, None) => "anonymous".into(),
        }
    }

    /// A caller of `frontend` with no owner and no deadline.
    pub fn of(frontend: Frontend) -> Self {
        Caller {
            frontend,
            ..Caller::default()
        }
    }
}

/// What the clutch did on one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Deliberation {
    pub triggered: bool,
    pub uncertainty: f32,
    pub threshold: f32,
    pub candidates: usize,
    pub rounds: usize,
    pub comparisons: usize,
    pub winner: usize,
    pub selector: Selector,
    /// Why a deliberation the clutch wanted did not run (`triggered` is then false).
    pub shed: Option<Shed>,
}

/// The answer of [`Engine::act`].
#[derive(Debug, Clone)]
pub struct ActOutput {
    /// One chunk, in robot units.
    pub chunk: Chunks,
    pub deliberation: Deliberation,
    pub timing: Timing,
    /// The kept prefix context, when the request asked to keep it.
    pub context_id: Option<ContextId>,
    /// What real-time chunking did, when the request had it.
    pub rtc: Option<RtcReport>,
}

/// Counters and gauges of an engine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EngineStats {
    pub worker: WorkerCounters,
    /// Requests admitted and not yet answered (at most `--max-in-flight`).
    pub in_flight: usize,
    pub queue_depth: usize,
    pub contexts: usize,
    pub context_bytes: usize,
    pub evictions: Evictions,
}

impl EngineInfo {
    /// A PI0-shaped description (cameras `base_0_rgb`, `left_wrist_0_rgb`; state 8,
    /// actions 7, horizon 50, 224 px, 10 steps, MEDOID) with default limits and no model
    /// behind it: for testing the layers above the engine.
    #[doc(hidden)]
    pub fn example_pi0(vocab_size: usize) -> EngineInfo {
        EngineInfo {
            policy: PolicyInfo {
                kind: crate::model::PolicyKind::Pi0,
                cameras: vec!["base_0_rgb".into(), "left_wrist_0_rgb".into()],
                state_dim: 8,
                action_dim: 7,
                horizon: 50,
                max_state_dim: 32,
                max_action_dim: 32,
                default_steps: 10,
                image_size: 224,
                image_pad: crate::model::image::Pad::Centre,
                vocab_size,
                tokenizer_max_length: 48,
                prefix: crate::model::PrefixLayout {
                    per_camera: 256,
                    per_empty_camera: 0,
                    empty_cameras: 0,
                    trailing: 0,
                },
            },
            critic_loaded: false,
            calibration_loaded: false,
            default_clutch: ClutchSettings {
                mode: ClutchMode::Auto,
                threshold: None,
                percentile: None,
                num_candidates: 16,
                num_steps: 10,
                selector: Selector::Medoid,
                symmetric: false,
            },
            limits: Limits::default(),
            context_ttl: Duration::from_secs(30),
        }
    }
}

/// Why a triggered deliberation was not run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shed {
    /// It could not finish inside the caller's deadline at the current load.
    Deadline,
}

impl Shed {
    /// The `reason` label and the `Deliberation.shed` value.
    pub fn as_str(&self) -> &'static str {
        match self {
            Shed::Deadline => "deadline",
        }
    }
}

/// The longest context id accepted (ids handed out are 32 hex digits).
pub const MAX_CONTEXT_ID_BYTES: usize = 64;

/// A context id of plausible shape (whether it exists is the store's business).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ContextId(String);

impl ContextId {
    pub fn new(id: String, names: &dyn FieldNames) -> Result<Self, EngineError> {
        if id.is_empty() {
            return Err(invalid(
                names,
                Field::ContextId,
                "is required (the id returned by Prefill)",
            ));
        }
        if id.len() > MAX_CONTEXT_ID_BYTES {
            return Err(invalid(
                names,
                Field::ContextId,
                format!(
                    "must be at most {MAX_CONTEXT_ID_BYTES} bytes, got {}",
                    id.len()
                ),
            ));
        }
        Ok(ContextId(id))
    }

    /// An id the context store handed out.
    pub(crate) fn issued(id: String) -> Self {
        ContextId(id)
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

/// What RTC did for one answer.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RtcReport {
    pub guided: bool,
    /// The delay d the guidance assumed (the robot's estimate or the stream's).
    pub inference_delay: usize,
    /// The execution horizon used, clamped to the left-over.
    pub execution_horizon: usize,
    /// Steps of the left-over.
    pub left_over: usize,
    /// Empty, or why the answer was not guided.
    pub reason: String,
}

/// Counters of the worker, readable from any thread. A job is counted before its answer
/// is sent, so a caller holding an answer always sees its job in the counts.
#[derive(Debug, Default)]
pub struct WorkerStats {
    pub(crate) executed: AtomicU64,
    pub(crate) skipped: AtomicU64,
    pub(crate) failed: AtomicU64,
    pub(crate) panicked: AtomicU64,
    pub(crate) critic_context_builds: AtomicU64,
    pub(crate) critic_comparisons: AtomicU64,
    /// Jobs sent into the queue and not yet taken by the scheduler (places reserved for
    /// jobs still preprocessing are not counted).
    pub(crate) queued: AtomicU64,
}

/// A snapshot of [`WorkerStats`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorkerCounters {
    /// Jobs run to completion (successfully or with an error reply).
    pub executed: u64,
    /// Jobs dropped unrun because their caller had gone (including an Act abandoned
    /// between its prefill and its sampling).
    pub skipped: u64,
    /// Executed jobs that answered an error.
    pub failed: u64,
    /// Executed jobs whose model code panicked (a bug; also counted in `failed`).
    pub panicked: u64,
    /// The critic's own count of per-context K/V builds ([`Critic::context_builds`]).
    pub critic_context_builds: u64,
    /// Tournament matches decided plus pairs scored by Compare.
    pub critic_comparisons: u64,
}

impl WorkerStats {
    /// The current values.
    pub fn snapshot(&self) -> WorkerCounters {
        WorkerCounters {
            executed: self.executed.load(Ordering::Relaxed),
            skipped: self.skipped.load(Ordering::Relaxed),
            failed: self.failed.load(Ordering::Relaxed),
            panicked: self.panicked.load(Ordering::Relaxed),
            critic_context_builds: self.critic_context_builds.load(Ordering::Relaxed),
            critic_comparisons: self.critic_comparisons.load(Ordering::Relaxed),
        }
    }
}

/// How a deliberating Act picks its winner.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pick {
    /// The least summed DTW to the others.
    Medoid,
    /// The critic tournament (a critic is loaded).
    Critic { symmetric: bool },
}

impl Pick {
    /// The selector that picks this way (what `Deliberation.selector` reports).
    pub fn selector(&self) -> Selector {
        match self {
            Pick::Medoid => Selector::Medoid,
            Pick::Critic { .. } => Selector::Critic,
        }
    }
}
