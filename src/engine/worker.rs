//! The model worker: one dedicated OS thread owns the [`Policy`] and runs jobs one at a
//! time from a bounded queue (the text-embeddings-inference shape).
//!
//! Invariants:
//! - Only this thread ever touches the `Policy`; it is loaded here, so it need not be `Send`.
//! - The queue is bounded and never waited on: a full queue refuses the job at once
//!   (`try_send` -> [`EngineError::ResourceExhausted`]) instead of growing latency.
//! - Every job carries the caller's tracing span and a `oneshot` reply channel. A job whose
//!   caller has gone (the reply receiver was dropped: client cancelled, deadline passed) is
//!   skipped before it runs, and an Act is abandoned between its prefill and its sampling.
//! - Every job is answered: model errors become replies, and a panic inside the model is
//!   caught, counted and answered as `Internal` so one bad job cannot stop the worker.
//!
//! Contexts are not stored here; see [`super::contexts`] for why the store is outside.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::{mpsc, oneshot};
use tracing::Span;

use super::dtw::dtw_distance;
use super::error::EngineError;
use super::noise::NoiseStream;
use super::service::NoiseSpec;
use crate::model::{ModelError, Policy, PolicyInfo, PrefixContext, RawObservation};

/// Where a reply goes.
pub(crate) type Reply<T> = oneshot::Sender<Result<T, EngineError>>;

/// A job for the model thread.
pub(crate) enum Command {
    /// Preprocess and prefill one observation.
    Prefill {
        obs: RawObservation,
        reply: Reply<Prefilled>,
    },
    /// Draw `n` chunks from a context with `steps` Euler steps.
    Sample {
        ctx: Arc<PrefixContext>,
        n: usize,
        steps: usize,
        noise: NoiseSpec,
        reply: Reply<Sampled>,
    },
    /// Preprocess, prefill and draw one chunk (mode NEVER).
    Act {
        obs: RawObservation,
        steps: usize,
        noise: NoiseSpec,
        reply: Reply<Sampled>,
    },
}

impl Command {
    fn name(&self) -> &'static str {
        match self {
            Command::Prefill { .. } => "prefill",
            Command::Sample { .. } => "sample",
            Command::Act { .. } => "act",
        }
    }

    fn caller_gone(&self) -> bool {
        match self {
            Command::Prefill { reply, .. } => reply.is_closed(),
            Command::Sample { reply, .. } | Command::Act { reply, .. } => reply.is_closed(),
        }
    }
}

/// Time spent in each stage of one job, in microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Stages {
    pub queue_us: u64,
    pub prefill_us: u64,
    pub sample_us: u64,
}

/// A prefilled context, not yet stored.
pub(crate) struct Prefilled {
    pub ctx: PrefixContext,
    pub prefix_tokens: usize,
    pub bytes: usize,
    pub stages: Stages,
}

/// Drawn chunks, `[n, H, action_dim]` both normalized and in real units.
pub(crate) struct Sampled {
    pub normalized: Vec<f32>,
    pub actions: Vec<f32>,
    /// DTW of the first two normalized chunks; 0 when `n < 2`.
    pub uncertainty: f32,
    pub stages: Stages,
}

struct Envelope {
    cmd: Command,
    span: Span,
    enqueued: Instant,
}

/// Counters of the worker, readable from any thread. A job is counted before its answer
/// is sent, so a caller holding an answer always sees its job in the counts.
#[derive(Debug, Default)]
pub struct WorkerStats {
    executed: AtomicU64,
    skipped: AtomicU64,
    failed: AtomicU64,
    panicked: AtomicU64,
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
}

impl WorkerStats {
    /// The current values.
    pub fn snapshot(&self) -> WorkerCounters {
        WorkerCounters {
            executed: self.executed.load(Ordering::Relaxed),
            skipped: self.skipped.load(Ordering::Relaxed),
            failed: self.failed.load(Ordering::Relaxed),
            panicked: self.panicked.load(Ordering::Relaxed),
        }
    }
}

/// The sending side of the model queue. Dropping every clone stops the thread once the
/// queue is drained.
#[derive(Clone)]
pub(crate) struct Worker {
    tx: mpsc::Sender<Envelope>,
    capacity: usize,
    stats: Arc<WorkerStats>,
}

impl Worker {
    /// Starts the model thread, runs `load` on it and returns once the policy is loaded.
    pub(crate) async fn spawn<F>(
        capacity: usize,
        load: F,
    ) -> Result<(Worker, PolicyInfo), EngineError>
    where
        F: FnOnce() -> Result<Policy, ModelError> + Send + 'static,
    {
        let capacity = capacity.max(1);
        let (tx, rx) = mpsc::channel(capacity);
        let (info_tx, info_rx) = oneshot::channel();
        let stats = Arc::new(WorkerStats::default());
        let thread_stats = Arc::clone(&stats);
        let span = Span::current();
        std::thread::Builder::new()
            .name("vla-attc-model".into())
            .spawn(move || {
                let _enter = span.enter();
                let loaded = match catch_unwind(AssertUnwindSafe(load)) {
                    Ok(Ok(policy)) => Ok(policy),
                    Ok(Err(e)) => Err(EngineError::Internal(format!(
                        "cannot load the policy: {e}"
                    ))),
                    Err(panic) => Err(EngineError::Internal(format!(
                        "loading the policy panicked: {}",
                        panic_message(&*panic)
                    ))),
                };
                match loaded {
                    Ok(policy) => {
                        if info_tx.send(Ok(policy.info().clone())).is_ok() {
                            drop(_enter);
                            run(&policy, rx, &thread_stats);
                        }
                    }
                    Err(e) => {
                        let _ = info_tx.send(Err(e));
                    }
                }
            })
            .map_err(|e| EngineError::Internal(format!("cannot start the model thread: {e}")))?;
        let info = info_rx
            .await
            .map_err(|_| EngineError::Internal("the model thread died while loading".into()))??;
        Ok((
            Worker {
                tx,
                capacity,
                stats,
            },
            info,
        ))
    }

    /// Queues a job and waits for its answer. Dropping the returned future abandons the job.
    pub(crate) async fn call<T>(
        &self,
        make: impl FnOnce(Reply<T>) -> Command,
    ) -> Result<T, EngineError> {
        let (reply, answer) = oneshot::channel();
        let envelope = Envelope {
            cmd: make(reply),
            span: Span::current(),
            enqueued: Instant::now(),
        };
        self.tx.try_send(envelope).map_err(|e| match e {
            mpsc::error::TrySendError::Full(_) => EngineError::ResourceExhausted(format!(
                "the model queue is full ({} jobs waiting); retry later or add replicas",
                self.capacity
            )),
            mpsc::error::TrySendError::Closed(_) => {
                EngineError::Unavailable("the model worker has stopped".into())
            }
        })?;
        answer.await.map_err(|_| {
            EngineError::Unavailable("the model worker stopped before answering".into())
        })?
    }

    /// Jobs waiting in the queue (not counting the one running).
    pub(crate) fn queue_depth(&self) -> usize {
        self.capacity - self.tx.capacity()
    }

    pub(crate) fn stats(&self) -> &Arc<WorkerStats> {
        &self.stats
    }
}

/// The thread's loop: until every sender is gone.
fn run(policy: &Policy, mut rx: mpsc::Receiver<Envelope>, stats: &WorkerStats) {
    tracing::debug!("model worker ready");
    while let Some(Envelope {
        cmd,
        span,
        enqueued,
    }) = rx.blocking_recv()
    {
        let _enter = span.enter();
        let name = cmd.name();
        if cmd.caller_gone() {
            stats.skipped.fetch_add(1, Ordering::Relaxed);
            tracing::debug!(job = name, "caller gone; job skipped");
            continue;
        }
        execute(policy, cmd, micros_since(enqueued), stats);
    }
    tracing::debug!("model worker stopped");
}

/// Runs one job and answers it.
fn execute(policy: &Policy, cmd: Command, queue_us: u64, stats: &WorkerStats) {
    match cmd {
        Command::Prefill { obs, reply } => answer(
            stats,
            reply,
            guarded(stats, || prefill(policy, &obs, queue_us)),
        ),
        Command::Sample {
            ctx,
            n,
            steps,
            noise,
            reply,
        } => {
            let stages = Stages {
                queue_us,
                ..Stages::default()
            };
            answer(
                stats,
                reply,
                guarded(stats, || sample(policy, &ctx, n, steps, noise, stages)),
            )
        }
        Command::Act {
            obs,
            steps,
            noise,
            reply,
        } => {
            let prefilled = match guarded(stats, || prefill(policy, &obs, queue_us)) {
                Ok(p) => p,
                Err(e) => return answer(stats, reply, Err(e)),
            };
            // The prefill is the first half of the work; don't do the second for nobody.
            if reply.is_closed() {
                tracing::debug!("caller gone after prefill; act abandoned");
                stats.skipped.fetch_add(1, Ordering::Relaxed);
                return;
            }
            let result = guarded(stats, || {
                sample(policy, &prefilled.ctx, 1, steps, noise, prefilled.stages)
            });
            answer(stats, reply, result)
        }
    }
}

/// Runs model code, turning a panic (a bug) into an `Internal` answer.
fn guarded<T>(
    stats: &WorkerStats,
    f: impl FnOnce() -> Result<T, EngineError>,
) -> Result<T, EngineError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(result) => result,
        Err(panic) => {
            stats.panicked.fetch_add(1, Ordering::Relaxed);
            let msg = panic_message(&*panic);
            tracing::error!("model code panicked: {msg}");
            Err(EngineError::Internal(format!("the model panicked: {msg}")))
        }
    }
}

/// Counts the job, then sends its answer: a caller holding an answer sees it counted.
fn answer<T>(stats: &WorkerStats, reply: Reply<T>, result: Result<T, EngineError>) {
    if let Err(e) = &result {
        tracing::debug!(kind = e.kind(), "job failed: {e}");
        stats.failed.fetch_add(1, Ordering::Relaxed);
    }
    stats.executed.fetch_add(1, Ordering::Relaxed);
    // A caller that left meanwhile is not an error of the job.
    let _ = reply.send(result);
}

fn prefill(policy: &Policy, obs: &RawObservation, queue_us: u64) -> Result<Prefilled, EngineError> {
    let start = Instant::now();
    let prepared = policy.preprocess(obs)?;
    let ctx = policy.prefill(&prepared)?;
    Ok(Prefilled {
        prefix_tokens: ctx.prefix_tokens(),
        bytes: ctx.byte_size(),
        ctx,
        stages: Stages {
            queue_us,
            prefill_us: micros_since(start),
            sample_us: 0,
        },
    })
}

fn sample(
    policy: &Policy,
    ctx: &PrefixContext,
    n: usize,
    steps: usize,
    noise: NoiseSpec,
    mut stages: Stages,
) -> Result<Sampled, EngineError> {
    let start = Instant::now();
    let info = policy.info();
    let (h, ad) = (info.horizon, info.action_dim);
    let noise = materialize(noise, n, h, info.max_action_dim)?;
    let padded = policy.sample(ctx, &noise, n, steps)?;
    let normalized = policy.slice_actions(&padded, n);
    let actions = policy.unnormalize_actions(&normalized);
    let uncertainty = if n >= 2 && ad > 0 {
        let len = h * ad;
        dtw_distance(&normalized[..len], &normalized[len..2 * len], ad)
    } else {
        0.0
    };
    stages.sample_us = micros_since(start);
    Ok(Sampled {
        normalized,
        actions,
        uncertainty,
        stages,
    })
}

/// The initial noise `[n, h, d]` of a job.
fn materialize(noise: NoiseSpec, n: usize, h: usize, d: usize) -> Result<Vec<f32>, EngineError> {
    match noise {
        NoiseSpec::Seed(seed) => Ok(NoiseStream::new(seed).next_chunks(n, h, d)),
        NoiseSpec::Explicit(values) if values.len() == n * h * d => Ok(values),
        NoiseSpec::Explicit(values) => Err(EngineError::invalid(
            "noise.values",
            format!(
                "must hold count*horizon*dim = {n}*{h}*{d} = {} values, got {}",
                n * h * d,
                values.len()
            ),
        )),
    }
}

fn micros_since(t: Instant) -> u64 {
    u64::try_from(t.elapsed().as_micros()).unwrap_or(u64::MAX)
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = panic.downcast_ref::<&str>() {
        (*s).to_owned()
    } else if let Some(s) = panic.downcast_ref::<String>() {
        s.clone()
    } else {
        "(non-string panic payload)".to_owned()
    }
}
