//! [`Engine`]: the transport-free handle every front end (gRPC, the demo, the load tester)
//! calls. It owns the model worker and the context store and speaks only domain types.
//!
//! Invariants:
//! - Requests reach the model only through the worker's bounded queue.
//! - A context id handed out by [`Engine::prefill`] is usable until it is released, evicted
//!   or unused for the TTL; after that every use is [`EngineError::NotFound`].
//! - Noise is drawn on the host (ChaCha, standard normal, `[N, H, max_action_dim]`) from the
//!   request seed unless the request carries explicit noise, so runs are reproducible.
//! - Chunks leave the engine row-major `[count, horizon, action_dim]`, in robot units; the
//!   uncertainty is computed on the normalized actions restricted to the real action dims.

use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::calibration::{
    resolve_threshold, Calibration, ThresholdError, ThresholdErrorKind, DEFAULT_PERCENTILE,
};
use super::contexts::{ContextStore, Evictions};
use super::error::EngineError;
use super::worker::{
    ActPlan, Acted, Command, Compared, Pick, Stages, StoredContext, Worker, WorkerCounters,
};
use crate::model::{ModelError, Pixels, Policy, PolicyInfo, RawImage, RawObservation};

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

/// Where the initial noise of a draw comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum NoiseSpec {
    /// Drawn on the host from this seed.
    Seed(u64),
    /// Given by the caller, `[count, horizon, max_action_dim]` row-major.
    Explicit(Vec<f32>),
}

impl NoiseSpec {
    /// The noise of a request that may or may not carry a seed: without one, a random seed.
    pub fn seed_or_random(seed: Option<u64>) -> Self {
        NoiseSpec::Seed(seed.unwrap_or_else(rand::random))
    }
}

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
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Selector {
    /// `Critic` when a critic is loaded, else `Medoid`.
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
    pub max_pairs: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_samples: 64,
            max_candidates: 64,
            max_steps: 100,
            max_image_side: 4096,
            max_instruction_bytes: 4096,
            max_pairs: 256,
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

/// How to start an [`Engine`].
#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// Jobs that may wait for the model; more are refused with `ResourceExhausted`.
    pub queue_capacity: usize,
    /// How long a context lives after its last use.
    pub context_ttl: Duration,
    /// Bytes all contexts may hold together; the least recently used go first.
    pub context_budget_bytes: usize,
    pub limits: Limits,
    /// The clutch calibration (`serve --calibration`); percentiles need one.
    pub calibration: Option<Calibration>,
    /// Without a calibration: compute one at start from synthetic observations (the
    /// embedded demo model only; such a threshold means nothing for a real robot).
    pub demo_calibration: Option<DemoCalibration>,
    /// The percentile AUTO uses when the request names none (80 when `None`).
    pub default_percentile: Option<f32>,
    /// The threshold AUTO uses when neither the request nor a calibration gives one.
    pub default_threshold: Option<f32>,
    /// The critic, if any; a critic that fails to load fails the start.
    pub critic: Option<CriticSource>,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            queue_capacity: 64,
            context_ttl: Duration::from_secs(30),
            context_budget_bytes: 4 << 30,
            limits: Limits::default(),
            calibration: None,
            demo_calibration: None,
            default_percentile: None,
            default_threshold: None,
            critic: None,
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

/// Where the time of one request went, in microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Timing {
    pub queue_us: u64,
    /// Preprocess and the VLM pass together.
    pub prefill_us: u64,
    /// The part of `prefill_us` spent in preprocess (decode, resize, tokenize); not in the
    /// proto's `Timing`.
    pub preprocess_us: u64,
    pub sample_us: u64,
    pub critic_us: u64,
    pub total_us: u64,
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

/// What one Act asks for. Zeros and `None` mean the server default.
#[derive(Debug, Clone, PartialEq)]
pub struct ActOptions {
    pub mode: ClutchMode,
    pub threshold: Option<f32>,
    pub percentile: Option<f32>,
    pub num_candidates: usize,
    pub selector: Selector,
    pub symmetric: bool,
    /// Euler steps; 0 = the model's default.
    pub steps: usize,
    pub noise: NoiseSpec,
    /// Keep the prefix context in the store (its id comes back in
    /// [`ActOutput::context_id`]) for later Sample / Compare calls.
    pub keep_context: bool,
}

/// Who asks and until when: the identity contexts are bound to (when auth is on) and the
/// client's deadline, past which the work is skipped and DEADLINE_EXCEEDED answered.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Caller {
    pub owner: Option<Arc<str>>,
    pub deadline: Option<Instant>,
}

impl ActOptions {
    /// `mode` with the given noise and server defaults for everything else.
    pub fn new(mode: ClutchMode, noise: NoiseSpec) -> Self {
        ActOptions {
            mode,
            threshold: None,
            percentile: None,
            num_candidates: 0,
            selector: Selector::Default,
            symmetric: false,
            steps: 0,
            noise,
            keep_context: false,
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
}

/// The answer of [`Engine::act`].
#[derive(Debug, Clone)]
pub struct ActOutput {
    /// One chunk, in robot units.
    pub chunk: Chunks,
    pub deliberation: Deliberation,
    pub timing: Timing,
    /// The kept prefix context, when [`ActOptions::keep_context`] asked for it.
    pub context_id: Option<String>,
}

/// Counters and gauges of an engine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EngineStats {
    pub worker: WorkerCounters,
    pub queue_depth: usize,
    pub contexts: usize,
    pub context_bytes: usize,
    pub evictions: Evictions,
}

struct Inner {
    worker: Worker,
    contexts: Mutex<ContextStore<StoredContext>>,
    info: EngineInfo,
    calibration: Option<Calibration>,
    default_percentile: Option<f32>,
    default_threshold: Option<f32>,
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
                vocab_size,
                tokenizer_max_length: 48,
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

/// The engine handle; cheap to clone. The model thread stops when the last clone drops.
#[derive(Clone)]
pub struct Engine {
    inner: Arc<Inner>,
}

impl Engine {
    /// Starts the model thread, loads the policy on it with `load` and returns when it is
    /// loaded (not yet warmed up: see [`Engine::warm_up`]).
    pub async fn start<F>(config: EngineConfig, load: F) -> Result<Engine, EngineError>
    where
        F: FnOnce() -> Result<Policy, ModelError> + Send + 'static,
    {
        let (worker, policy, critic_loaded) =
            Worker::spawn(config.queue_capacity, config.critic, load).await?;
        let calibration = match (config.calibration, config.demo_calibration) {
            (Some(c), _) => Some(c),
            (None, Some(demo)) => Some(demo_calibration(&worker, &policy, demo).await?),
            (None, None) => None,
        };
        let default_percentile = config.default_percentile;
        let default_threshold = config.default_threshold;
        let default_clutch = ClutchSettings {
            mode: ClutchMode::Auto,
            threshold: default_threshold,
            percentile: calibration
                .as_ref()
                .map(|_| default_percentile.unwrap_or(DEFAULT_PERCENTILE)),
            num_candidates: 16.min(config.limits.max_candidates),
            num_steps: policy.default_steps,
            selector: if critic_loaded {
                Selector::Critic
            } else {
                Selector::Medoid
            },
            symmetric: false,
        };
        let info = EngineInfo {
            policy,
            critic_loaded,
            calibration_loaded: calibration.is_some(),
            default_clutch,
            limits: config.limits,
            context_ttl: config.context_ttl,
        };
        Ok(Engine {
            inner: Arc::new(Inner {
                worker,
                contexts: Mutex::new(ContextStore::new(
                    config.context_ttl,
                    config.context_budget_bytes,
                )),
                info,
                calibration,
                default_percentile,
                default_threshold,
            }),
        })
    }

    /// The loaded (or demo) calibration, if any.
    pub fn calibration(&self) -> Option<&Calibration> {
        self.inner.calibration.as_ref()
    }

    /// What this engine serves.
    pub fn info(&self) -> &EngineInfo {
        &self.inner.info
    }

    /// Runs one dummy Act through the worker (black images for every camera, zero state,
    /// one step), so the first real request pays no lazy initialisation.
    pub async fn warm_up(&self) -> Result<Duration, EngineError> {
        let start = Instant::now();
        let p = &self.inner.info.policy;
        let side = u32::try_from(p.image_size).map_err(|_| {
            EngineError::Internal(format!("image size {} out of range", p.image_size))
        })?;
        let images = p
            .cameras
            .iter()
            .map(|camera| RawImage {
                camera: camera.clone(),
                pixels: Pixels::Rgb8 {
                    height: side,
                    width: side,
                    data: vec![0; p.image_size * p.image_size * 3],
                },
            })
            .collect();
        let obs = RawObservation {
            images,
            state: vec![0.0; p.state_dim],
            instruction: "warm up".into(),
            token_ids: Vec::new(),
        };
        let mut opts = ActOptions::new(ClutchMode::Never, NoiseSpec::Seed(0));
        opts.steps = 1;
        self.act(obs, opts, &Caller::default()).await?;
        Ok(start.elapsed())
    }

    /// Runs the VLM once over `obs` and keeps the context; returns its id.
    #[tracing::instrument(level = "debug", skip_all)]
    pub async fn prefill(
        &self,
        obs: RawObservation,
        caller: &Caller,
    ) -> Result<PrefillOutput, EngineError> {
        let start = Instant::now();
        let p = self
            .inner
            .worker
            .call(|reply| Command::Prefill { obs, reply }, caller.deadline)
            .await?;
        let context_id = self.store(p.ctx, p.bytes, caller)?;
        Ok(PrefillOutput {
            context_id,
            expires_in: self.inner.info.context_ttl,
            prefix_tokens: p.prefix_tokens,
            timing: timing(p.stages, start),
        })
    }

    /// Draws `n` chunks from a stored context with `steps` Euler steps (0 = default).
    #[tracing::instrument(level = "debug", skip_all, fields(n, steps))]
    pub async fn sample(
        &self,
        context_id: &str,
        n: usize,
        steps: usize,
        noise: NoiseSpec,
        caller: &Caller,
    ) -> Result<SampleOutput, EngineError> {
        let start = Instant::now();
        let limits = &self.inner.info.limits;
        if n == 0 || n > limits.max_samples {
            return Err(EngineError::invalid(
                "num_samples",
                format!("must be in 1..={}, got {n}", limits.max_samples),
            ));
        }
        let steps = self.resolve_steps(steps)?;
        self.check_noise(&noise, n)?;
        let ctx = self.context(context_id, caller)?;
        let s = self
            .inner
            .worker
            .call(
                |reply| Command::Sample {
                    ctx,
                    n,
                    steps,
                    noise,
                    reply,
                },
                caller.deadline,
            )
            .await?;
        let (chunks, normalized) = self.chunks(n, s.actions, s.normalized);
        Ok(SampleOutput {
            chunks,
            normalized,
            uncertainty: s.uncertainty,
            timing: timing(s.stages, start),
        })
    }

    /// The whole pipeline for one control step: preprocess, one prefill, then the clutch
    /// (SPEC section 4). NEVER draws one chunk (noise row 0). AUTO and ALWAYS draw two
    /// (rows 0..2) and compute their DTW `U`; AUTO returns chunk 0 when `U <= tau`,
    /// otherwise (and ALWAYS always) rows 2..N are drawn on the same context and the
    /// selector picks among all N.
    #[tracing::instrument(level = "debug", skip_all, fields(mode = opts.mode.as_str()))]
    pub async fn act(
        &self,
        obs: RawObservation,
        opts: ActOptions,
        caller: &Caller,
    ) -> Result<ActOutput, EngineError> {
        let start = Instant::now();
        let steps = self.resolve_steps(opts.steps)?;
        let (plan, threshold, selector) = self.plan(&opts)?;
        let count = match plan {
            ActPlan::Single => 1,
            ActPlan::Deliberate { candidates, .. } => candidates,
        };
        self.check_noise(&opts.noise, count)?;
        let noise = opts.noise;
        let keep = opts.keep_context;
        let Acted {
            actions,
            uncertainty,
            triggered,
            candidates,
            winner,
            rounds,
            comparisons,
            stages,
            kept,
        } = self
            .inner
            .worker
            .call(
                |reply| Command::Act {
                    obs,
                    steps,
                    noise,
                    plan,
                    keep,
                    reply,
                },
                caller.deadline,
            )
            .await?;
        let context_id = match kept {
            Some((ctx, bytes)) => Some(self.store(ctx, bytes, caller)?),
            None => None,
        };
        let (chunk, _) = self.chunks(1, actions, Vec::new());
        Ok(ActOutput {
            chunk,
            deliberation: Deliberation {
                triggered,
                uncertainty,
                threshold: threshold.unwrap_or(0.0),
                candidates,
                rounds,
                comparisons,
                winner,
                selector,
            },
            timing: timing(stages, start),
            context_id,
        })
    }

    /// The worker plan, the threshold (AUTO only) and the selector of an Act.
    fn plan(&self, opts: &ActOptions) -> Result<(ActPlan, Option<f32>, Selector), EngineError> {
        if opts.mode == ClutchMode::Never {
            return Ok((ActPlan::Single, None, Selector::Default));
        }
        let critic_loaded = self.inner.info.critic_loaded;
        let (selector, pick) = match opts.selector {
            Selector::Medoid => (Selector::Medoid, Pick::Medoid),
            Selector::Default if !critic_loaded => (Selector::Medoid, Pick::Medoid),
            Selector::Critic | Selector::Default if critic_loaded => (
                Selector::Critic,
                Pick::Critic {
                    symmetric: opts.symmetric,
                },
            ),
            Selector::Critic | Selector::Default => {
                return Err(EngineError::FailedPrecondition(
                    "clutch.selector: no critic loaded; start serve with --critic DIR (or use \
                     SELECTOR_MEDOID)"
                        .into(),
                ))
            }
        };
        let max = self.inner.info.limits.max_candidates;
        let candidates = match opts.num_candidates {
            0 => self.inner.info.default_clutch.num_candidates,
            n => n,
        };
        if candidates < 2 || candidates > max {
            return Err(EngineError::invalid(
                "clutch.num_candidates",
                format!("must be in 2..={max} (0 = default), got {candidates}"),
            ));
        }
        let threshold = match opts.mode {
            ClutchMode::Auto => {
                let (tau, _source) = resolve_threshold(
                    opts.threshold,
                    opts.percentile,
                    self.inner.calibration.as_ref(),
                    self.inner.default_percentile,
                    self.inner.default_threshold,
                )
                .map_err(|e| match (&e, e.kind()) {
                    (ThresholdError::InvalidThreshold { .. }, _) => {
                        EngineError::invalid("clutch.threshold", e.to_string())
                    }
                    (_, ThresholdErrorKind::InvalidArgument) => {
                        EngineError::invalid("clutch.percentile", e.to_string())
                    }
                    (_, ThresholdErrorKind::FailedPrecondition) => {
                        EngineError::FailedPrecondition(e.to_string())
                    }
                })?;
                Some(tau)
            }
            ClutchMode::Always | ClutchMode::Never => None,
        };
        Ok((
            ActPlan::Deliberate {
                threshold,
                candidates,
                pick,
            },
            threshold,
            selector,
        ))
    }

    /// Critic probabilities `p(a_k > b_k)` for pairs of real-unit chunks on a stored
    /// context, in one batched pass; the critic's per-context part is built once per
    /// context and reused by later calls.
    #[tracing::instrument(level = "debug", skip_all, fields(pairs = pairs.count))]
    pub async fn compare(
        &self,
        context_id: &str,
        pairs: ChunkPairs,
        symmetric: bool,
        caller: &Caller,
    ) -> Result<CompareOutput, EngineError> {
        let start = Instant::now();
        if !self.inner.info.critic_loaded {
            return Err(EngineError::FailedPrecondition(
                "Compare needs a critic; start serve with --critic DIR".into(),
            ));
        }
        let max = self.inner.info.limits.max_pairs;
        let ChunkPairs { count, a, b } = pairs;
        if count == 0 || count > max {
            return Err(EngineError::invalid(
                "pairs",
                format!("must hold 1..={max} pairs, got {count}"),
            ));
        }
        let p = &self.inner.info.policy;
        let want = count * p.horizon * p.action_dim;
        for (field, v) in [("pairs.a", &a), ("pairs.b", &b)] {
            if v.len() != want {
                return Err(EngineError::invalid(
                    field,
                    format!(
                        "must hold pairs*horizon*action_dim = {count}*{}*{} = {want} values, got {}",
                        p.horizon,
                        p.action_dim,
                        v.len()
                    ),
                ));
            }
        }
        let ctx = self.context(context_id, caller)?;
        let Compared { p, stages } = self
            .inner
            .worker
            .call(
                |reply| Command::Compare {
                    ctx,
                    a,
                    b,
                    n: count,
                    symmetric,
                    reply,
                },
                caller.deadline,
            )
            .await?;
        Ok(CompareOutput {
            p,
            timing: timing(stages, start),
        })
    }

    /// Frees a context now.
    pub async fn release(&self, context_id: &str, caller: &Caller) -> Result<(), EngineError> {
        if self
            .contexts()
            .remove(context_id, caller.owner.as_ref(), Instant::now())
        {
            Ok(())
        } else {
            Err(not_found(context_id))
        }
    }

    /// Current counters and gauges.
    pub fn stats(&self) -> EngineStats {
        let (contexts, context_bytes, evictions) = {
            let mut store = self.contexts();
            store.expire(Instant::now());
            (store.len(), store.bytes(), store.evictions())
        };
        EngineStats {
            worker: self.inner.worker.stats().snapshot(),
            queue_depth: self.inner.worker.queue_depth(),
            contexts,
            context_bytes,
            evictions,
        }
    }

    fn contexts(&self) -> MutexGuard<'_, ContextStore<StoredContext>> {
        // The store's operations cannot leave it half-updated on a panic worth
        // propagating (they do not call out), so a poisoned lock is still usable.
        self.inner
            .contexts
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }

    fn context(&self, id: &str, caller: &Caller) -> Result<Arc<StoredContext>, EngineError> {
        self.contexts()
            .get(id, caller.owner.as_ref(), Instant::now())
            .ok_or_else(|| not_found(id))
    }

    /// Puts a prefilled context in the store for `caller`; returns its id.
    fn store(
        &self,
        ctx: StoredContext,
        bytes: usize,
        caller: &Caller,
    ) -> Result<String, EngineError> {
        self.contexts()
            .insert(Arc::new(ctx), bytes, caller.owner.as_ref(), Instant::now())
            .map_err(|e| EngineError::ResourceExhausted(e.to_string()))
    }

    fn resolve_steps(&self, steps: usize) -> Result<usize, EngineError> {
        let max = self.inner.info.limits.max_steps;
        match steps {
            0 => Ok(self.inner.info.policy.default_steps),
            s if s <= max => Ok(s),
            s => Err(EngineError::invalid(
                "num_steps",
                format!("must be in 1..={max} (0 = default), got {s}"),
            )),
        }
    }

    fn check_noise(&self, noise: &NoiseSpec, count: usize) -> Result<(), EngineError> {
        let p = &self.inner.info.policy;
        let want = count * p.horizon * p.max_action_dim;
        match noise {
            NoiseSpec::Explicit(v) if v.len() != want => Err(EngineError::invalid(
                "noise.values",
                format!(
                    "must hold count*horizon*dim = {count}*{}*{} = {want} values, got {}",
                    p.horizon,
                    p.max_action_dim,
                    v.len()
                ),
            )),
            _ => Ok(()),
        }
    }

    fn chunks(&self, count: usize, actions: Vec<f32>, normalized: Vec<f32>) -> (Chunks, Chunks) {
        let p = &self.inner.info.policy;
        let make = |values| Chunks {
            count,
            horizon: p.horizon,
            action_dim: p.action_dim,
            values,
        };
        (make(actions), make(normalized))
    }
}

/// Computes the demo calibration: random images and states from `demo.seed`, one prefill
/// and two samples each (default steps), the DTW of the pair.
async fn demo_calibration(
    worker: &Worker,
    policy: &PolicyInfo,
    demo: DemoCalibration,
) -> Result<Calibration, EngineError> {
    let start = Instant::now();
    let mut rng = ChaCha8Rng::seed_from_u64(demo.seed);
    let side = u32::try_from(policy.image_size).map_err(|_| {
        EngineError::Internal(format!("image size {} too large", policy.image_size))
    })?;
    let mut values = Vec::with_capacity(demo.observations);
    for k in 0..demo.observations.max(1) {
        let images = policy
            .cameras
            .iter()
            .map(|camera| RawImage {
                camera: camera.clone(),
                pixels: Pixels::Rgb8 {
                    height: side,
                    width: side,
                    data: (0..policy.image_size * policy.image_size * 3)
                        .map(|_| rng.random::<u8>())
                        .collect(),
                },
            })
            .collect();
        let obs = RawObservation {
            images,
            state: (0..policy.state_dim)
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect(),
            instruction: format!("demo calibration {k}"),
            token_ids: Vec::new(),
        };
        let noise = NoiseSpec::Seed(rng.random());
        let acted = worker
            .call(
                |reply| Command::Act {
                    obs,
                    steps: policy.default_steps,
                    noise,
                    plan: ActPlan::Deliberate {
                        threshold: Some(f32::INFINITY),
                        candidates: 2,
                        pick: Pick::Medoid,
                    },
                    keep: false,
                    reply,
                },
                None,
            )
            .await?;
        values.push(acted.uncertainty);
    }
    let steps = u32::try_from(policy.default_steps).unwrap_or(u32::MAX);
    let cal = Calibration::from_samples(&values, steps, "embedded demo model (random weights)")
        .map_err(|e| EngineError::Internal(format!("cannot build the demo calibration: {e}")))?;
    tracing::warn!(
        observations = values.len(),
        p50 = cal.threshold_at(50.0),
        p80 = cal.threshold_at(DEFAULT_PERCENTILE),
        "DEMO CALIBRATION: computed in {:?} from synthetic random observations of the demo \
         model; its thresholds are meaningless for a real policy (pass --calibration FILE)",
        start.elapsed()
    );
    Ok(cal)
}

fn not_found(id: &str) -> EngineError {
    EngineError::NotFound(format!(
        "context_id: no context `{id}` (unknown, expired or released); run Prefill again"
    ))
}

fn timing(stages: Stages, start: Instant) -> Timing {
    Timing {
        queue_us: stages.queue_us,
        prefill_us: stages.prefill_us,
        preprocess_us: stages.preprocess_us,
        sample_us: stages.sample_us,
        critic_us: stages.critic_us,
        total_us: u64::try_from(start.elapsed().as_micros()).unwrap_or(u64::MAX),
    }
}
