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

use super::admission::{Admission, Admitted};
use super::clutch::ActPlan;
use super::config::EngineConfig;
use super::contexts::ContextStore;
use super::demo;
use super::error::EngineError;
use super::fields::PlainNames;
use super::lanes::{self, Lanes};
use super::protocol::{
    deadline_exceeded, Acted, Command, Compared, Prefilled, Sampled, StoredContext, Whose,
};
use super::request::{
    ActRequest, ClutchOptions, CompareRequest, NoiseSpec, Observation, PrefillRequest, Rules,
    SampleRequest,
};
use super::rtc::Rtc;
use super::types::{
    micros, ActOutput, Caller, Chunks, ClutchMode, ClutchSettings, CompareOutput, ContextId,
    EngineInfo, EngineStats, PrefillOutput, SampleOutput, Selector,
};
use super::worker::Worker;
use crate::method::calibration::{Calibration, ClutchDefaults};
use crate::model::{ModelError, Policy, PreparedObservation, Preprocessor};
use crate::telemetry::{Metrics, Snapshot};

struct Inner {
    worker: Worker,
    /// What requests in flight may hold, taken before anything is decoded, so a flood is
    /// refused at once instead of queueing memory.
    admission: Arc<Admission>,
    /// Preprocessing runs in two lanes of bounded decodes, a caller's one at a time
    /// ([`Lanes`]). The permits move into the decoding task, so a caller whose deadline
    /// passes mid-decode frees its admission but not the decode's permits: no more decodes
    /// run than permits.
    preprocessor: Arc<Preprocessor>,
    lanes: Lanes,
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
            config.iteration_hook,
            Arc::clone(&config.metrics),
            load,
        )
        .await?;
        let calibration = match (config.calibration, config.demo_calibration) {
            (Some(c), _) => Some(c),
            (None, Some(d)) => Some(demo::calibration(&worker, &policy, &preprocessor, d).await?),
            (None, None) => None,
        };
        let defaults = config.clutch_defaults;
        // AUTO needs a threshold source; without one the default clutch is NEVER, so a
        // client that sends no clutch (openpi's, or a Control step without one) is served.
        let auto = calibration.is_some() || defaults.threshold().is_some();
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
            threshold: defaults.threshold(),
            percentile: calibration.as_ref().map(|_| defaults.percentile()),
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
                admission: Admission::new(config.admission),
                preprocessor: Arc::new(preprocessor),
                lanes: Lanes::new(),
                contexts: Mutex::new(ContextStore::new(
                    config.context_ttl,
                    config.context_budget_bytes,
                    config.context_quota_bytes,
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

    /// What this engine's requests are checked against (the request constructors take it):
    /// with the calibration, what AUTO falls back on (`docs/CLUTCH.md#threshold-order`).
    pub fn rules(&self) -> Rules<'_> {
        Rules {
            info: self.info(),
            calibration: self.calibration(),
            defaults: self.inner.defaults,
        }
    }

    /// Why the model thread has ended (a broken model: every call now fails); `None`
    /// while it runs. The server turns NOT_SERVING and exits non-zero then (`cli::serve`).
    pub fn model_thread_ended(&self) -> Option<String> {
        self.inner.worker.ended()
    }

    /// Resolves once the model thread has ended, with why.
    pub async fn wait_model_thread_ended(&self) -> String {
        self.inner.worker.wait_ended().await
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
        let admitted = Arc::new(self.admit(caller, req.observation.in_flight_bytes())?);
        let slot = self.inner.worker.reserve()?;
        let (obs, preprocess_us) = self.preprocess(req.observation, caller, &admitted).await?;
        let p: Prefilled = slot
            .call(Command::Prefill { obs, preprocess_us }, whose(caller))
            .await?;
        let prefix_tokens = p.ctx.ctx.prefix_tokens();
        let context_id = self.store(p.ctx, caller)?;
        let timing = p.timing.finished(start);
        self.inner
            .metrics
            .record_stages(caller.frontend, &timing.stages());
        Ok(PrefillOutput {
            context_id,
            expires_in: self.inner.info.context_ttl,
            prefix_tokens,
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
        let _admitted = self.admit(caller, self.chunk_bytes(n))?;
        let ctx = self.context(&context_id, caller)?;
        let report = rtc.as_ref().map(Rtc::report);
        let s: Sampled = self
            .inner
            .worker
            .call(
                Command::Sample {
                    ctx,
                    n,
                    steps,
                    noise,
                    rtc,
                },
                whose(caller),
            )
            .await?;
        let (chunks, normalized) = self.chunks(n, s.actions, s.normalized);
        let timing = s.timing.finished(start);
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
        let plan = ActPlan::of(&clutch);
        let bytes = observation.in_flight_bytes() + self.chunk_bytes(clutch.candidates);
        let admitted = Arc::new(self.admit(caller, bytes)?);
        let slot = self.inner.worker.reserve()?;
        let (obs, preprocess_us) = self.preprocess(observation, caller, &admitted).await?;
        let Acted {
            actions,
            deliberation,
            timing,
            kept,
        } = slot
            .call(
                Command::Act {
                    obs,
                    preprocess_us,
                    steps: clutch.steps,
                    noise,
                    plan,
                    keep: keep_context,
                    rtc,
                },
                whose(caller),
            )
            .await?;
        let context_id = match kept {
            Some(ctx) => Some(ContextId::issued(self.store(ctx, caller)?)),
            None => None,
        };
        let (chunk, _) = self.chunks(1, actions, Vec::new());
        let timing = timing.finished(start);
        Ok(ActOutput {
            chunk,
            deliberation,
            timing,
            context_id,
            rtc: report,
        })
    }

    /// A place among the requests in flight for one of `bytes`, held for the whole call;
    /// none left is RESOURCE_EXHAUSTED at once, before anything is decoded or queued
    /// ([`super::admission`]).
    fn admit(&self, caller: &Caller, bytes: usize) -> Result<Admitted, EngineError> {
        self.inner.admission.admit(&caller.tenant(), bytes)
    }

    /// What drawing `n` chunks holds in flight: noise, normalized and real-unit chunks.
    fn chunk_bytes(&self, n: usize) -> usize {
        let p = &self.inner.info.policy;
        3 * n * p.horizon * p.max_action_dim * 4
    }

    /// Decodes, resizes, normalizes and tokenizes an observation off the model thread (on
    /// the blocking pool, in its decode lane), within the caller's deadline.
    /// The decode permit and the admission place are owned by the blocking task too: a
    /// deadline that fires mid-decode answers the caller but both stay taken until the
    /// decode ends, so abandoned decodes cannot pile up (each holds its observation and up
    /// to a whole decoded image).
    async fn preprocess(
        &self,
        obs: Observation,
        caller: &Caller,
        admitted: &Arc<Admitted>,
    ) -> Result<(PreparedObservation, u64), EngineError> {
        let large = lanes::is_large(obs.decoded_pixels());
        let tenant = caller.tenant();
        let acquire = self.inner.lanes.turn(&tenant, large);
        let turn = match caller.deadline {
            None => acquire.await,
            Some(d) => tokio::time::timeout_at(d.into(), acquire)
                .await
                .map_err(|_| deadline_exceeded())?,
        }
        .map_err(|_| EngineError::Unavailable("the engine is stopping".into()))?;
        let pre = Arc::clone(&self.inner.preprocessor);
        let raw = obs.into_raw();
        // The admission place stays taken while the decode runs, though its caller may
        // have gone: the observation is held until then.
        let held = Arc::clone(admitted);
        let (tx, rx) = tokio::sync::oneshot::channel();
        let work = move || {
            let _turn = turn;
            let _held = held;
            let t = Instant::now();
            let prepared = pre.preprocess(&raw);
            drop(raw);
            let _ = tx.send((prepared, t.elapsed()));
        };
        // A decode that panics drops `tx`: the caller hears it below.
        let spawned = lanes::spawn(large, work);
        let decode = async move {
            spawned.map_err(|e| format!("cannot start a decode thread: {e}"))?;
            rx.await.map_err(|_| "the decode panicked".to_owned())
        };
        let (prepared, took) = match caller.deadline {
            None => decode.await,
            Some(d) => tokio::time::timeout_at(d.into(), decode)
                .await
                .map_err(|_| deadline_exceeded())?,
        }
        .map_err(|e| EngineError::Internal(format!("preprocessing failed: {e}")))?;
        Ok((prepared?, micros(took)))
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
        let _admitted = self.admit(caller, 4 * (a.len() + b.len()))?;
        let ctx = self.context(&context_id, caller)?;
        let Compared { p, timing } = self
            .inner
            .worker
            .call(
                Command::Compare {
                    ctx,
                    a,
                    b,
                    n: count,
                    symmetric,
                },
                whose(caller),
            )
            .await?;
        let timing = timing.finished(start);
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
            in_flight: self.inner.admission.requests(),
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
            model_up: self.inner.worker.ended().is_none(),
            requests_in_flight: s.in_flight,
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

    /// Puts a prefilled context in the store for `caller`, charged at its size; returns
    /// its id.
    fn store(&self, ctx: Arc<StoredContext>, caller: &Caller) -> Result<String, EngineError> {
        let bytes = ctx.ctx.byte_size();
        self.contexts()
            .insert(
                ctx,
                bytes,
                caller.owner.as_ref(),
                &caller.tenant(),
                Instant::now(),
            )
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

fn whose(caller: &Caller) -> Whose {
    Whose {
        deadline: caller.deadline,
        tenant: caller.tenant().into(),
    }
}

fn not_found(id: &str) -> EngineError {
    EngineError::NotFound(format!(
        "context_id: no context `{id}` (unknown, expired or released); run Prefill again"
    ))
}

impl<'a> From<&'a Engine> for Rules<'a> {
    fn from(engine: &'a Engine) -> Self {
        engine.rules()
    }
}
