//! The model worker: one dedicated OS thread owns the [`Policy`]; jobs reach it through a
//! bounded queue (the text-embeddings-inference shape) and the scheduler
//! ([`super::scheduler`]) runs them in iterations.
//!
//! Invariants:
//! - Only this thread ever touches the `Policy`; it is loaded here, so it need not be `Send`.
//! - The queue is bounded and never waited on: a full queue refuses the job at once
//!   (`try_send` -> [`EngineError::ResourceExhausted`]) instead of growing latency.
//! - Every job carries the caller's tracing span, its deadline and a `oneshot` reply
//!   channel. A job whose caller has gone (the reply receiver was dropped: client
//!   cancelled) or whose deadline has passed is dropped before its next stage (counted in
//!   `skipped`, never in `executed`).
//! - Every job is answered: model errors become replies, and a panic inside the model is
//!   caught, counted and answered as `Internal` so one bad job cannot stop the worker.
//!
//! - The optional [`Critic`] is loaded here too, right after the policy. With a critic a
//!   prefill keeps the per-layer hidden states when one of its jobs may need them (the
//!   scheduler's `Job::needs_hidden`; the K/V and the samples are bit-identical either
//!   way), and the critic's per-context K/V projections are
//!   built at most once per prefix context (`protocol::StoredContext`) and shared by every
//!   tournament round and every Compare on it.
//!
//! Contexts are not stored here; see [`super::contexts`] for why the store is outside.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::{mpsc, oneshot, watch};
use tracing::Span;

use super::config::{CriticSource, IterationHook, SchedulerConfig};
use super::error::EngineError;
use super::protocol::{deadline_exceeded, panic_message, Answer, Command, Envelope, Whose};
use super::scheduler::Scheduler;
use super::types::WorkerStats;
use crate::model::critic::Critic;
use crate::model::{ModelError, Policy, PolicyInfo, Preprocessor};
use crate::telemetry::Metrics;

/// The sending side of the model queue. Dropping every clone stops the thread once the
/// queue is drained.
#[derive(Clone)]
pub(crate) struct Worker {
    tx: mpsc::Sender<Envelope>,
    capacity: usize,
    stats: Arc<WorkerStats>,
    /// Why the model thread ended, once it has (see [`Ended`]).
    ended: watch::Receiver<Option<String>>,
}

/// Says why the model thread ended when it is dropped on that thread: the scheduler's own
/// reason, or that it panicked outside every guard, or that it stopped (its queue closed).
struct Ended {
    tx: watch::Sender<Option<String>>,
    why: Option<String>,
}

impl Drop for Ended {
    fn drop(&mut self) {
        let why = self.why.take().unwrap_or_else(|| {
            if std::thread::panicking() {
                "the model thread panicked outside the scheduler's guards".into()
            } else {
                "the model thread stopped".into()
            }
        });
        self.tx.send_replace(Some(why));
    }
}

impl Worker {
    /// Starts the model thread, runs `load` on it, then loads the critic (if any) for
    /// that policy, and returns once both are loaded, with whether a critic is.
    pub(crate) async fn spawn<F>(
        capacity: usize,
        critic: Option<CriticSource>,
        scheduler: SchedulerConfig,
        hook: Option<IterationHook>,
        metrics: Arc<Metrics>,
        load: F,
    ) -> Result<(Worker, PolicyInfo, Preprocessor, bool), EngineError>
    where
        F: FnOnce() -> Result<Policy, ModelError> + Send + 'static,
    {
        let capacity = capacity.max(1);
        let (tx, rx) = mpsc::channel(capacity);
        let (info_tx, info_rx) = oneshot::channel();
        let stats = Arc::new(WorkerStats::default());
        let thread_stats = Arc::clone(&stats);
        let (ended_tx, ended) = watch::channel(None);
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
                let loaded = loaded.and_then(|policy| {
                    let critic = match critic {
                        None => None,
                        Some(source) => Some(
                            match catch_unwind(AssertUnwindSafe(|| load_critic(&policy, &source))) {
                                Ok(r) => r?,
                                Err(panic) => {
                                    return Err(EngineError::Internal(format!(
                                        "loading the critic panicked: {}",
                                        panic_message(&*panic)
                                    )))
                                }
                            },
                        ),
                    };
                    Ok((policy, critic))
                });
                match loaded {
                    Ok((policy, critic)) => {
                        let reply = (
                            policy.info().clone(),
                            policy.preprocessor(),
                            critic.is_some(),
                        );
                        if info_tx.send(Ok(reply)).is_ok() {
                            drop(_enter);
                            let mut ended = Ended {
                                tx: ended_tx,
                                why: None,
                            };
                            let run = Scheduler::new(
                                &policy,
                                critic.as_ref(),
                                &thread_stats,
                                &metrics,
                                scheduler,
                                hook,
                            )
                            .run(rx);
                            ended.why = run.err();
                        }
                    }
                    Err(e) => {
                        let _ = info_tx.send(Err(e));
                    }
                }
            })
            .map_err(|e| EngineError::Internal(format!("cannot start the model thread: {e}")))?;
        let (info, preprocessor, critic_loaded) = info_rx
            .await
            .map_err(|_| EngineError::Internal("the model thread died while loading".into()))??;
        Ok((
            Worker {
                tx,
                capacity,
                stats,
                ended,
            },
            info,
            preprocessor,
            critic_loaded,
        ))
    }

    /// Queues a job and waits for its answer, at most until the caller's deadline: then the answer is
    /// DEADLINE_EXCEEDED and the job is skipped (or abandoned after its prefill). Dropping
    /// the returned future abandons the job too.
    pub(crate) async fn call<T: TryFrom<Answer, Error = EngineError>>(
        &self,
        cmd: Command,
        caller: Whose,
    ) -> Result<T, EngineError> {
        self.reserve()?.call(cmd, caller).await
    }

    /// Takes a place in the queue now (a full queue refuses at once), for a job that is
    /// sent later: the front ends reserve before they preprocess, so a refused request has
    /// decoded nothing.
    pub(crate) fn reserve(&self) -> Result<Slot, EngineError> {
        let permit = self.tx.clone().try_reserve_owned().map_err(|e| match e {
            mpsc::error::TrySendError::Full(_) => EngineError::ResourceExhausted(format!(
                "the model queue is full ({} jobs waiting); retry later or add replicas",
                self.capacity
            )),
            mpsc::error::TrySendError::Closed(_) => {
                EngineError::Unavailable("the model worker has stopped".into())
            }
        })?;
        Ok(Slot {
            permit,
            stats: Arc::clone(&self.stats),
            ended: self.ended.clone(),
        })
    }

    /// Why the model thread has ended; `None` while it runs.
    pub(crate) fn ended(&self) -> Option<String> {
        self.ended.borrow().clone()
    }

    /// Resolves once the model thread has ended, with why.
    pub(crate) async fn wait_ended(&self) -> String {
        let mut rx = self.ended.clone();
        let why = match rx.wait_for(Option::is_some).await {
            Ok(why) => why.clone().unwrap_or_default(),
            // The thread dropped its sender without a word: it is gone all the same.
            Err(_) => "the model thread ended".into(),
        };
        why
    }

    /// Jobs waiting in the queue (not counting the one running).
    pub(crate) fn queue_depth(&self) -> usize {
        self.stats.queued.load(Ordering::Relaxed) as usize
    }

    pub(crate) fn stats(&self) -> &Arc<WorkerStats> {
        &self.stats
    }
}

/// A reserved place in the model queue ([`Worker::reserve`]); dropping it frees the place.
pub(crate) struct Slot {
    permit: mpsc::OwnedPermit<Envelope>,
    stats: Arc<WorkerStats>,
    /// A job sent into a place reserved before the thread ended stays in the channel
    /// unread (the channel lives while the engine does): waiting for its answer ends when
    /// the thread does.
    ended: watch::Receiver<Option<String>>,
}

impl Slot {
    /// Sends the job into the reserved place and waits for its answer (see
    /// [`Worker::call`]).
    pub(crate) async fn call<T: TryFrom<Answer, Error = EngineError>>(
        self,
        cmd: Command,
        caller: Whose,
    ) -> Result<T, EngineError> {
        let Whose { deadline, tenant } = caller;
        if deadline.is_some_and(|d| Instant::now() >= d) {
            self.stats.skipped.fetch_add(1, Ordering::Relaxed);
            return Err(deadline_exceeded());
        }
        let (reply, answer) = oneshot::channel();
        self.stats.queued.fetch_add(1, Ordering::Relaxed);
        self.permit.send(Envelope {
            cmd,
            reply,
            span: Span::current(),
            enqueued: Instant::now(),
            deadline,
            tenant,
        });
        let mut ended = self.ended;
        let answered = async move {
            tokio::select! {
                biased;
                answered = answer => answered.ok(),
                _ = ended.wait_for(Option::is_some) => None,
            }
        };
        let answered = match deadline {
            None => answered.await,
            Some(d) => match tokio::time::timeout_at(d.into(), answered).await {
                Ok(answered) => answered,
                // Dropping `answer` here tells the worker nobody waits for the job.
                Err(_) => return Err(deadline_exceeded()),
            },
        };
        answered
            .ok_or_else(|| {
                EngineError::Unavailable("the model worker stopped before answering".into())
            })??
            .try_into()
    }
}

/// Loads the critic for `policy` (on the model thread).
fn load_critic(policy: &Policy, source: &CriticSource) -> Result<Critic, EngineError> {
    match source {
        CriticSource::Dir(dir) => {
            let critic = Critic::load(dir, policy).map_err(|e| {
                EngineError::Internal(format!("cannot load the critic {}: {e}", dir.display()))
            })?;
            tracing::info!("loaded the critic {}", dir.display());
            Ok(critic)
        }
        CriticSource::Random { d_model, seed } => {
            let dir = tempfile::Builder::new()
                .prefix("vla-attc-demo-critic-")
                .tempdir()
                .map_err(|e| {
                    EngineError::Internal(format!(
                        "cannot make a directory for the demo critic: {e}"
                    ))
                })?;
            let fail =
                |e: ModelError| EngineError::Internal(format!("cannot make the demo critic: {e}"));
            Critic::write_random(policy, *d_model, *seed, dir.path()).map_err(fail)?;
            let critic = Critic::load(dir.path(), policy).map_err(fail)?;
            tracing::warn!(
                d_model,
                seed,
                "DEMO CRITIC: a random DEMO critic (untrained, random weights) was made for \
                 this model; its preferences are meaningless (pass --critic DIR)"
            );
            Ok(critic)
        }
    }
}
