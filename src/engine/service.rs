//! [`Engine`]: the transport-free handle every front end (gRPC, Control, openpi, the jobs,
//! the demo) calls. It owns the model worker, the context store and the recording of the
//! per-request metrics, and speaks only domain types: requests come in already validated
//! by the constructors of [`super::request`].
//!
//! Invariants:
//! - Requests reach the model only through the worker's bounded queue.
//! - A context id handed out by [`Engine::prefill`] is usable until it is released, evicted
//!   or unused for the TTL; after that every use is [`EngineError::NotFound`].
//! - Noise is drawn on the host (ChaCha, standard normal, `[N, H, max_action_dim]`) from the
//!   request seed unless the request carries explicit noise, so runs are reproducible.
//! - Chunks leave the engine row-major `[count, horizon, action_dim]`, in robot units; the
//!   uncertainty is computed on the normalized actions restricted to the real action dims.
//! - Every answered Act, Prefill, Sample and Compare is recorded once, here, with the
//!   caller's front end (`docs/METRICS.md`).

use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use super::calibration::{Calibration, DEFAULT_PERCENTILE};
use super::clutch::ActPlan;
use super::config::EngineConfig;
use super::contexts::ContextStore;
use super::demo;
use super::error::EngineError;
use super::request::Observation;
use super::request::{
    ActRequest, ClutchOptions, CompareRequest, ContextId, NoiseSpec, PlainNames, PrefillRequest,
    SampleRequest,
};
use super::rtc::Rtc;
use super::types::{
    ActOutput, Caller, Chunks, ClutchMode, ClutchSettings, CompareOutput, Deliberation, EngineInfo,
    EngineStats, PrefillOutput, SampleOutput, Selector, Timing,
};
use super::worker::{Acted, Command, Compared, Stages, StoredContext, Worker};
use crate::model::{ModelError, Policy, PreparedObservation, Preprocessor};
use crate::telemetry::{Metrics, Snapshot};

/// What AUTO falls back on when a request names no threshold or percentile.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ClutchDefaults {
    /// The percentile looked up in the calibration (80 when `None`).
    pub percentile: Option<f32>,
    /// The threshold used when there is no calibration.
    pub threshold: Option<f32>,
}

struct Inner {
    worker: Worker,
    /// Preprocessing runs on tokio's blocking pool, at most one per core at a time.
    preprocessor: Arc<Preprocessor>,
    preprocessing: tokio::sync::Semaphore,
    contexts: Mutex<ContextStore<StoredContext>>,
    info: EngineInfo,
    calibration: Option<Calibration>,
    defaults: ClutchDefaults,
    metrics: Arc<Metrics>,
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
        let (worker, policy, preprocessor, critic_loaded) = Worker::spawn(
            config.queue_capacity,
            config.critic,
            config.scheduler,
            Arc::clone(&config.metrics),
            load,
        )
        .await?;
        let calibration = match (config.calibration, config.demo_calibration) {
            (Some(c), _) => Some(c),
            (None, Some(d)) => Some(demo::calibration(&worker, &policy, &preprocessor, d).await?),
            (None, None) => None,
        };
        let defaults = ClutchDefaults {
            percentile: config.default_percentile,
            threshold: config.default_threshold,
        };
        // AUTO needs a threshold source; without one the default clutch is NEVER, so a
        // client that sends no clutch (openpi's, or a Control step without one) is served.
        let auto = calibration.is_some() || defaults.threshold.is_some();
        if !auto {
            tracing::warn!(
                "no calibration and no default threshold: the default clutch is NEVER (one \
                 sample per step); AUTO needs --calibration FILE or --default-threshold T"
            );
        }
        let default_clutch = ClutchSettings {
            mode: if auto {
                ClutchMode::Auto
            } else {
                ClutchMode::Never
            },
            threshold: defaults.threshold,
            percentile: calibration
                .as_ref()
                .map(|_| defaults.percentile.unwrap_or(DEFAULT_PERCENTILE)),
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
        let engine = Engine {
            inner: Arc::new(Inner {
                worker,
                preprocessor: Arc::new(preprocessor),
                preprocessing: tokio::sync::Semaphore::new(
                    std::thread::available_parallelism().map_or(2, |n| n.get()),
                ),
                contexts: Mutex::new(ContextStore::new(
                    config.context_ttl,
                    config.context_budget_bytes,
                )),
                info,
                calibration,
                defaults,
                metrics: config.metrics,
            }),
        };
        let weak = Arc::downgrade(&engine.inner);
        engine.inner.metrics.set_source(Box::new(move || {
            weak.upgrade().map(|inner| Engine { inner }.snapshot())
        }));
        Ok(engine)
    }

    /// The loaded (or demo) calibration, if any.
    pub fn calibration(&self) -> Option<&Calibration> {
        self.inner.calibration.as_ref()
    }

    /// What AUTO falls back on (see `docs/CLUTCH.md#threshold-order`).
    pub fn clutch_defaults(&self) -> ClutchDefaults {
        self.inner.defaults
    }

    /// What this engine serves.
    pub fn info(&self) -> &EngineInfo {
        &self.inner.info
    }

    /// Runs one dummy Act through the worker (black images for every camera, zero state,
    /// one step), so the first real request pays no lazy initialisation.
    pub async fn warm_up(&self) -> Result<Duration, EngineError> {
        let start = Instant::now();
        let obs = demo::observation(&self.inner.info.policy, "warm up", |_| 0, |_| 0.0)?;
        let clutch = ClutchOptions {
            num_steps: 1,
            ..ClutchOptions::mode(ClutchMode::Never)
        };
        let req = ActRequest::new(obs, clutch, NoiseSpec::Seed(0), false, self, &PlainNames)?;
        // Not a client's step: not recorded.
        self.run_act(req, &Caller::default()).await?;
        Ok(start.elapsed())
    }

    /// Runs the VLM once over the observation and keeps the context; returns its id.
    #[tracing::instrument(level = "debug", skip_all)]
    pub async fn prefill(
        &self,
        req: PrefillRequest,
        caller: &Caller,
    ) -> Result<PrefillOutput, EngineError> {
        let start = Instant::now();
        let (obs, preprocess_us) = self.preprocess(req.observation, caller).await?;
        let p = self
            .inner
            .worker
            .call(
                |reply| Command::Prefill {
                    obs,
                    preprocess_us,
                    reply,
                },
                caller.deadline,
            )
            .await?;
        let context_id = self.store(p.ctx, p.bytes, caller)?;
        let timing = timing(p.stages, start);
        self.inner
            .metrics
            .record_stages(caller.frontend, &timing.stages());
        Ok(PrefillOutput {
            context_id,
            expires_in: self.inner.info.context_ttl,
            prefix_tokens: p.prefix_tokens,
            timing,
        })
    }

    /// Draws chunks from a stored context.
    #[tracing::instrument(level = "debug", skip_all, fields(n = req.n, steps = req.steps))]
    pub async fn sample(
        &self,
        req: SampleRequest,
        caller: &Caller,
    ) -> Result<SampleOutput, EngineError> {
        let start = Instant::now();
        let SampleRequest {
            context_id,
            n,
            steps,
            noise,
            rtc,
        } = req;
        let ctx = self.context(&context_id, caller)?;
        let report = rtc.as_ref().map(Rtc::report);
        let s = self
            .inner
            .worker
            .call(
                |reply| Command::Sample {
                    ctx,
                    n,
                    steps,
                    noise,
                    rtc,
                    reply,
                },
                caller.deadline,
            )
            .await?;
        let (chunks, normalized) = self.chunks(n, s.actions, s.normalized);
        let timing = timing(s.stages, start);
        self.inner
            .metrics
            .record_stages(caller.frontend, &timing.stages());
        Ok(SampleOutput {
            chunks,
            normalized,
            uncertainty: s.uncertainty,
            timing,
            rtc: report,
        })
    }

    /// The whole pipeline for one control step: preprocess, one prefill, then the clutch
    /// (`docs/CLUTCH.md#modes`). NEVER draws one chunk (noise row 0). AUTO draws two (rows
    /// 0..2) and computes their DTW `U`; it returns chunk 0 when `U <= tau`, otherwise rows
    /// 2..N are drawn on the same context and the selector picks among all N. ALWAYS draws
    /// rows 0..N in one batch and picks.
    #[tracing::instrument(level = "debug", skip_all, fields(mode = req.clutch.mode.as_str()))]
    pub async fn act(&self, req: ActRequest, caller: &Caller) -> Result<ActOutput, EngineError> {
        let mode = req.clutch.mode;
        let out = self.run_act(req, caller).await?;
        let d = &out.deliberation;
        self.inner.metrics.record_act(
            caller.frontend,
            mode.as_str(),
            d.triggered,
            (mode != ClutchMode::Never).then_some(d.uncertainty),
            &out.timing.stages(),
        );
        Ok(out)
    }

    async fn run_act(&self, req: ActRequest, caller: &Caller) -> Result<ActOutput, EngineError> {
        let start = Instant::now();
        let ActRequest {
            observation,
            clutch,
            noise,
            keep_context,
            rtc,
        } = req;
        let report = rtc.as_ref().map(Rtc::report);
        let plan = match clutch.mode {
            ClutchMode::Never => ActPlan::Single,
            ClutchMode::Auto | ClutchMode::Always => ActPlan::Deliberate {
                threshold: clutch.threshold,
                candidates: clutch.candidates,
                pick: clutch.pick,
            },
        };
        let (obs, preprocess_us) = self.preprocess(observation, caller).await?;
        let Acted {
            actions,
            uncertainty,
            triggered,
            shed,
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
                    preprocess_us,
                    steps: clutch.steps,
                    noise,
                    plan,
                    keep: keep_context,
                    rtc,
                    reply,
                },
                caller.deadline,
            )
            .await?;
        let context_id = match kept {
            Some((ctx, bytes)) => Some(ContextId::issued(self.store(ctx, bytes, caller)?)),
            None => None,
        };
        let (chunk, _) = self.chunks(1, actions, Vec::new());
        let timing = timing(stages, start);
        Ok(ActOutput {
            chunk,
            deliberation: Deliberation {
                triggered,
                uncertainty,
                threshold: clutch.threshold.unwrap_or(0.0),
                candidates,
                rounds,
                comparisons,
                winner,
                selector: clutch.selector,
                shed,
            },
            timing,
            context_id,
            rtc: report,
        })
    }

    /// Decodes, resizes, normalizes and tokenizes an observation off the model thread (on
    /// the blocking pool, at most one per core at a time), within the caller's deadline.
    async fn preprocess(
        &self,
        obs: Observation,
        caller: &Caller,
    ) -> Result<(PreparedObservation, u64), EngineError> {
        let work = async {
            let _permit = self
                .inner
                .preprocessing
                .acquire()
                .await
                .map_err(|_| EngineError::Unavailable("the engine is stopping".into()))?;
            let pre = Arc::clone(&self.inner.preprocessor);
            let raw = obs.into_raw();
            let (prepared, took) = tokio::task::spawn_blocking(move || {
                let t = Instant::now();
                let prepared = pre.preprocess(&raw);
                (prepared, t.elapsed())
            })
            .await
            .map_err(|e| EngineError::Internal(format!("preprocessing failed: {e}")))?;
            Ok((
                prepared?,
                u64::try_from(took.as_micros()).unwrap_or(u64::MAX),
            ))
        };
        match caller.deadline {
            None => work.await,
            Some(d) => tokio::time::timeout_at(d.into(), work)
                .await
                .map_err(|_| super::worker::deadline_exceeded())?,
        }
    }

    /// Critic probabilities `p(a_k > b_k)` for pairs of real-unit chunks on a stored
    /// context, in one batched pass; the critic's per-context part is built once per
    /// context and reused by later calls.
    #[tracing::instrument(level = "debug", skip_all, fields(pairs = req.count))]
    pub async fn compare(
        &self,
        req: CompareRequest,
        caller: &Caller,
    ) -> Result<CompareOutput, EngineError> {
        let start = Instant::now();
        let CompareRequest {
            context_id,
            count,
            a,
            b,
            symmetric,
        } = req;
        let ctx = self.context(&context_id, caller)?;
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
        let timing = timing(stages, start);
        self.inner
            .metrics
            .record_stages(caller.frontend, &timing.stages());
        Ok(CompareOutput { p, timing })
    }

    /// Frees a context now.
    pub async fn release(&self, id: &ContextId, caller: &Caller) -> Result<(), EngineError> {
        if self
            .contexts()
            .remove(id.as_str(), caller.owner.as_ref(), Instant::now())
        {
            Ok(())
        } else {
            Err(not_found(id.as_str()))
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

    /// What a scrape reads.
    fn snapshot(&self) -> Snapshot {
        let s = self.stats();
        Snapshot {
            model_type: self.inner.info.policy.kind.as_str(),
            queue_depth: s.queue_depth,
            contexts: s.contexts,
            context_bytes: s.context_bytes,
            evictions_expired: s.evictions.expired,
            evictions_lru: s.evictions.lru,
            evictions_released: s.evictions.released,
            critic_comparisons: s.worker.critic_comparisons,
            model_panics: s.worker.panicked,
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

    fn context(&self, id: &ContextId, caller: &Caller) -> Result<Arc<StoredContext>, EngineError> {
        self.contexts()
            .get(id.as_str(), caller.owner.as_ref(), Instant::now())
            .ok_or_else(|| not_found(id.as_str()))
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
