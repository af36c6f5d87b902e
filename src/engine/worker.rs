//! The model worker: one dedicated OS thread owns the [`Policy`] and runs jobs one at a
//! time from a bounded queue (the text-embeddings-inference shape).
//!
//! Invariants:
//! - Only this thread ever touches the `Policy`; it is loaded here, so it need not be `Send`.
//! - The queue is bounded and never waited on: a full queue refuses the job at once
//!   (`try_send` -> [`EngineError::ResourceExhausted`]) instead of growing latency.
//! - Every job carries the caller's tracing span, its deadline and a `oneshot` reply
//!   channel. A job whose caller has gone (the reply receiver was dropped: client
//!   cancelled) or whose deadline has passed is skipped before it runs, and an Act is
//!   abandoned between its prefill and its sampling; both count in `skipped`, never in
//!   `executed`.
//! - Every job is answered: model errors become replies, and a panic inside the model is
//!   caught, counted and answered as `Internal` so one bad job cannot stop the worker.
//!
//! - The optional [`Critic`] is loaded here too, right after the policy. With a critic
//!   every prefill keeps the per-layer hidden states (`prefill_with(.., true)`; the K/V and
//!   the samples are bit-identical), and the critic's per-context K/V projections are
//!   built at most once per prefix context ([`StoredContext`]) and shared by every
//!   tournament round and every Compare on it.
//!
//! Contexts are not stored here; see [`super::contexts`] for why the store is outside.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use tokio::sync::{mpsc, oneshot};
use tracing::Span;

use super::dtw::{dtw_distance, medoid};
use super::error::EngineError;
use super::noise::NoiseStream;
use super::config::CriticSource;
use super::request::{Noise, Pick};
use super::tournament::run_tournament;
use crate::model::critic::{Critic, CriticContext};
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
        ctx: Arc<StoredContext>,
        n: usize,
        steps: usize,
        noise: Noise,
        reply: Reply<Sampled>,
    },
    /// Preprocess, prefill once and run the clutch plan on that one context; with `keep`
    /// the context is handed back for the store.
    Act {
        obs: RawObservation,
        steps: usize,
        noise: Noise,
        plan: ActPlan,
        keep: bool,
        reply: Reply<Acted>,
    },
    /// Critic `p(a_k > b_k)` for `n` pairs of real-unit chunks `[n, H, action_dim]`.
    Compare {
        ctx: Arc<StoredContext>,
        a: Vec<f32>,
        b: Vec<f32>,
        n: usize,
        symmetric: bool,
        reply: Reply<Compared>,
    },
}

impl Command {
    fn name(&self) -> &'static str {
        match self {
            Command::Prefill { .. } => "prefill",
            Command::Sample { .. } => "sample",
            Command::Act { .. } => "act",
            Command::Compare { .. } => "compare",
        }
    }

    /// Answers the job with `e` without running it.
    fn refuse(self, e: EngineError) {
        match self {
            Command::Prefill { reply, .. } => drop(reply.send(Err(e))),
            Command::Sample { reply, .. } => drop(reply.send(Err(e))),
            Command::Act { reply, .. } => drop(reply.send(Err(e))),
            Command::Compare { reply, .. } => drop(reply.send(Err(e))),
        }
    }

    fn caller_gone(&self) -> bool {
        match self {
            Command::Prefill { reply, .. } => reply.is_closed(),
            Command::Sample { reply, .. } => reply.is_closed(),
            Command::Act { reply, .. } => reply.is_closed(),
            Command::Compare { reply, .. } => reply.is_closed(),
        }
    }
}

/// Time spent in each stage of one job, in microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Stages {
    pub queue_us: u64,
    /// Preprocess and the VLM pass together.
    pub prefill_us: u64,
    /// The part of `prefill_us` spent in preprocess (decode, resize, tokenize).
    pub preprocess_us: u64,
    pub sample_us: u64,
    /// In the critic: its per-context K/V build (when not built before) and every pass.
    pub critic_us: u64,
}

/// A prefix context as the store holds it, with the critic's per-context part built
/// lazily, at most once, on the model thread.
pub(crate) struct StoredContext {
    pub ctx: PrefixContext,
    critic: OnceLock<CriticContext>,
}

impl StoredContext {
    pub(crate) fn new(ctx: PrefixContext) -> Self {
        StoredContext {
            ctx,
            critic: OnceLock::new(),
        }
    }

    /// The critic's context features, built on first use. Only the model thread calls
    /// this, so two builds never race; a failed build is not cached.
    fn critic_context(
        &self,
        critic: &Critic,
        policy: &Policy,
        stats: &WorkerStats,
    ) -> Result<&CriticContext, EngineError> {
        if let Some(c) = self.critic.get() {
            return Ok(c);
        }
        let built = critic.context(policy, &self.ctx)?;
        stats
            .critic_context_builds
            .store(critic.context_builds(), Ordering::Relaxed);
        Ok(self.critic.get_or_init(|| built))
    }
}

/// A prefilled context, not yet stored.
pub(crate) struct Prefilled {
    pub ctx: StoredContext,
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

/// Critic probabilities for pairs, in pair order.
pub(crate) struct Compared {
    pub p: Vec<f32>,
    pub stages: Stages,
}

/// What an Act job draws after its prefill.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum ActPlan {
    /// One chunk (noise row 0).
    Single,
    /// Two chunks (rows 0..2); if their DTW exceeds `threshold`, draw rows
    /// `2..candidates` of the same noise on the same context and pick among all
    /// `candidates` with `pick`. With no threshold (ALWAYS) rows `0..candidates` are one
    /// draw.
    Deliberate {
        threshold: Option<f32>,
        candidates: usize,
        pick: Pick,
    },
}

/// The answer of an Act job: one chosen chunk `[H, action_dim]`.
pub(crate) struct Acted {
    pub actions: Vec<f32>,
    /// DTW of the first two normalized chunks; 0 for [`ActPlan::Single`].
    pub uncertainty: f32,
    pub triggered: bool,
    /// How many candidates the winner was chosen among (1 when not triggered).
    pub candidates: usize,
    pub winner: usize,
    /// Tournament rounds and matches (0 unless the critic picked).
    pub rounds: usize,
    pub comparisons: usize,
    pub stages: Stages,
    /// The prefix context and its byte size, when the job was asked to keep it.
    pub kept: Option<(StoredContext, usize)>,
}

struct Envelope {
    cmd: Command,
    span: Span,
    enqueued: Instant,
    deadline: Option<Instant>,
}

/// Counters of the worker, readable from any thread. A job is counted before its answer
/// is sent, so a caller holding an answer always sees its job in the counts.
#[derive(Debug, Default)]
pub struct WorkerStats {
    executed: AtomicU64,
    skipped: AtomicU64,
    failed: AtomicU64,
    panicked: AtomicU64,
    critic_context_builds: AtomicU64,
    critic_comparisons: AtomicU64,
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

/// The sending side of the model queue. Dropping every clone stops the thread once the
/// queue is drained.
#[derive(Clone)]
pub(crate) struct Worker {
    tx: mpsc::Sender<Envelope>,
    capacity: usize,
    stats: Arc<WorkerStats>,
}

impl Worker {
    /// Starts the model thread, runs `load` on it, then loads the critic (if any) for
    /// that policy, and returns once both are loaded, with whether a critic is.
    pub(crate) async fn spawn<F>(
        capacity: usize,
        critic: Option<CriticSource>,
        load: F,
    ) -> Result<(Worker, PolicyInfo, bool), EngineError>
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
                        let reply = (policy.info().clone(), critic.is_some());
                        if info_tx.send(Ok(reply)).is_ok() {
                            drop(_enter);
                            run(&policy, critic.as_ref(), rx, &thread_stats);
                        }
                    }
                    Err(e) => {
                        let _ = info_tx.send(Err(e));
                    }
                }
            })
            .map_err(|e| EngineError::Internal(format!("cannot start the model thread: {e}")))?;
        let (info, critic_loaded) = info_rx
            .await
            .map_err(|_| EngineError::Internal("the model thread died while loading".into()))??;
        Ok((
            Worker {
                tx,
                capacity,
                stats,
            },
            info,
            critic_loaded,
        ))
    }

    /// Queues a job and waits for its answer, at most until `deadline`: then the answer is
    /// DEADLINE_EXCEEDED and the job is skipped (or abandoned after its prefill). Dropping
    /// the returned future abandons the job too.
    pub(crate) async fn call<T>(
        &self,
        make: impl FnOnce(Reply<T>) -> Command,
        deadline: Option<Instant>,
    ) -> Result<T, EngineError> {
        if deadline.is_some_and(|d| Instant::now() >= d) {
            self.stats.skipped.fetch_add(1, Ordering::Relaxed);
            return Err(deadline_exceeded());
        }
        let (reply, answer) = oneshot::channel();
        let envelope = Envelope {
            cmd: make(reply),
            span: Span::current(),
            enqueued: Instant::now(),
            deadline,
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
        let answered = match deadline {
            None => answer.await,
            Some(d) => match tokio::time::timeout_at(d.into(), answer).await {
                Ok(answered) => answered,
                // Dropping `answer` here tells the worker nobody waits for the job.
                Err(_) => return Err(deadline_exceeded()),
            },
        };
        answered.map_err(|_| {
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

/// The thread's loop: until every sender is gone.
fn run(
    policy: &Policy,
    critic: Option<&Critic>,
    mut rx: mpsc::Receiver<Envelope>,
    stats: &WorkerStats,
) {
    tracing::debug!("model worker ready");
    while let Some(Envelope {
        cmd,
        span,
        enqueued,
        deadline,
    }) = rx.blocking_recv()
    {
        let _enter = span.enter();
        let name = cmd.name();
        if cmd.caller_gone() {
            stats.skipped.fetch_add(1, Ordering::Relaxed);
            tracing::debug!(job = name, "caller gone; job skipped");
            continue;
        }
        if passed(deadline) {
            stats.skipped.fetch_add(1, Ordering::Relaxed);
            tracing::debug!(job = name, "deadline passed in the queue; job skipped");
            cmd.refuse(deadline_exceeded());
            continue;
        }
        let model = Model {
            policy,
            critic,
            stats,
        };
        execute(model, cmd, micros_since(enqueued), deadline);
    }
    tracing::debug!("model worker stopped");
}

/// What a job runs with on the model thread.
#[derive(Clone, Copy)]
struct Model<'a> {
    policy: &'a Policy,
    critic: Option<&'a Critic>,
    stats: &'a WorkerStats,
}

impl Model<'_> {
    fn critic(&self) -> Result<&Critic, EngineError> {
        self.critic.ok_or_else(|| {
            EngineError::FailedPrecondition(
                "no critic loaded; start serve with --critic DIR".into(),
            )
        })
    }
}

/// Whether a deadline is set and has passed.
fn passed(deadline: Option<Instant>) -> bool {
    deadline.is_some_and(|d| Instant::now() >= d)
}

fn deadline_exceeded() -> EngineError {
    EngineError::DeadlineExceeded(
        "the request's deadline passed before the model got to it; the work was skipped \
         (allow more time, or lower num_candidates / num_steps)"
            .into(),
    )
}

/// Runs one job and answers it.
fn execute(m: Model<'_>, cmd: Command, queue_us: u64, deadline: Option<Instant>) {
    let stats = m.stats;
    let stages = Stages {
        queue_us,
        ..Stages::default()
    };
    match cmd {
        Command::Prefill { obs, reply } => {
            answer(stats, reply, guarded(stats, || prefill(m, &obs, queue_us)))
        }
        Command::Sample {
            ctx,
            n,
            steps,
            noise,
            reply,
        } => answer(
            stats,
            reply,
            guarded(stats, || {
                sample(m.policy, &ctx.ctx, n, steps, noise, stages)
            }),
        ),
        Command::Act {
            obs,
            steps,
            noise,
            plan,
            keep,
            reply,
        } => {
            let prefilled = match guarded(stats, || prefill(m, &obs, queue_us)) {
                Ok(p) => p,
                Err(e) => return answer(stats, reply, Err(e)),
            };
            // The prefill is the first half of the work; don't do the second for nobody.
            if reply.is_closed() || passed(deadline) {
                tracing::debug!("caller gone or deadline passed after prefill; act abandoned");
                stats.skipped.fetch_add(1, Ordering::Relaxed);
                let _ = reply.send(Err(deadline_exceeded()));
                return;
            }
            let gone = || reply.is_closed() || passed(deadline);
            let result = guarded(stats, || {
                act(
                    m,
                    &prefilled.ctx,
                    steps,
                    noise,
                    plan,
                    prefilled.stages,
                    &gone,
                )
            });
            if let Err(EngineError::DeadlineExceeded(_)) = result {
                tracing::debug!("caller gone or deadline passed after two samples; act abandoned");
                stats.skipped.fetch_add(1, Ordering::Relaxed);
                let _ = reply.send(result);
                return;
            }
            let result = result.map(|mut acted| {
                if keep {
                    acted.kept = Some((prefilled.ctx, prefilled.bytes));
                }
                acted
            });
            answer(stats, reply, result)
        }
        Command::Compare {
            ctx,
            a,
            b,
            n,
            symmetric,
            reply,
        } => answer(
            stats,
            reply,
            guarded(stats, || compare(m, &ctx, &a, &b, n, symmetric, stages)),
        ),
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

fn prefill(m: Model<'_>, obs: &RawObservation, queue_us: u64) -> Result<Prefilled, EngineError> {
    let start = Instant::now();
    let prepared = m.policy.preprocess(obs)?;
    let preprocess_us = micros_since(start);
    // The critic reads each VLM layer's hidden states; keeping them changes nothing else.
    let ctx = m.policy.prefill_with(&prepared, m.critic.is_some())?;
    Ok(Prefilled {
        prefix_tokens: ctx.prefix_tokens(),
        bytes: ctx.byte_size(),
        ctx: StoredContext::new(ctx),
        stages: Stages {
            queue_us,
            prefill_us: micros_since(start),
            preprocess_us,
            ..Stages::default()
        },
    })
}

/// Scores `n` pairs of real-unit chunks in one batched critic pass.
fn compare(
    m: Model<'_>,
    ctx: &StoredContext,
    a: &[f32],
    b: &[f32],
    n: usize,
    symmetric: bool,
    mut stages: Stages,
) -> Result<Compared, EngineError> {
    let critic = m.critic()?;
    let start = Instant::now();
    let a = m.policy.normalize_actions(a);
    let b = m.policy.normalize_actions(b);
    let cctx = ctx.critic_context(critic, m.policy, m.stats)?;
    let p = critic.compare(cctx, &a, &b, n, symmetric)?;
    m.stats
        .critic_comparisons
        .fetch_add(n as u64, Ordering::Relaxed);
    stages.critic_us = micros_since(start).max(1);
    Ok(Compared { p, stages })
}

/// The critic tournament over `count` normalized candidates `[count, len]`: each round's
/// pairs go through one batched `compare`.
fn tournament(
    m: Model<'_>,
    ctx: &StoredContext,
    normalized: &[f32],
    count: usize,
    len: usize,
    symmetric: bool,
) -> Result<(usize, usize, usize), EngineError> {
    let critic = m.critic()?;
    let cctx = ctx.critic_context(critic, m.policy, m.stats)?;
    let chunk = |i: usize| {
        normalized
            .get(i * len..(i + 1) * len)
            .ok_or_else(|| EngineError::Internal(format!("candidate {i} was not drawn")))
    };
    let result = run_tournament(count, |pairs| -> Result<Vec<f32>, EngineError> {
        let mut a = Vec::with_capacity(pairs.len() * len);
        let mut b = Vec::with_capacity(pairs.len() * len);
        for &(i, j) in pairs {
            a.extend_from_slice(chunk(i)?);
            b.extend_from_slice(chunk(j)?);
        }
        Ok(critic.compare(cctx, &a, &b, pairs.len(), symmetric)?)
    })?;
    m.stats
        .critic_comparisons
        .fetch_add(u64::from(result.comparisons), Ordering::Relaxed);
    Ok((
        result.winner,
        result.rounds as usize,
        result.comparisons as usize,
    ))
}

fn sample(
    policy: &Policy,
    ctx: &PrefixContext,
    n: usize,
    steps: usize,
    noise: Noise,
    mut stages: Stages,
) -> Result<Sampled, EngineError> {
    let start = Instant::now();
    let info = policy.info();
    let (h, ad) = (info.horizon, info.action_dim);
    let noise = NoiseSource::new(noise, h, info.max_action_dim).next(n)?;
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

/// The clutch on one prefilled context (`docs/CLUTCH.md#modes`): the first draw is rows 0..k of
/// the noise (k = 1 or 2; N for ALWAYS), a deliberation draws rows k..N of the same noise,
/// so the first chunks are what a NEVER act or a plain Sample with the same seed gives.
fn act(
    m: Model<'_>,
    stored: &StoredContext,
    steps: usize,
    noise: Noise,
    plan: ActPlan,
    mut stages: Stages,
    gone: &dyn Fn() -> bool,
) -> Result<Acted, EngineError> {
    let start = Instant::now();
    let policy = m.policy;
    let ctx = &stored.ctx;
    let info = policy.info();
    let (h, ad, d) = (info.horizon, info.action_dim, info.max_action_dim);
    let len = h * ad;
    let (first, total) = match plan {
        ActPlan::Single => (1, 1),
        // ALWAYS: no decision waits on the first two, so all N rows are one batch (one
        // pass over the expert's weights per step instead of two); rows 0 and 1 still
        // give the uncertainty.
        ActPlan::Deliberate {
            threshold: None,
            candidates,
            ..
        } => (candidates.max(2), candidates.max(2)),
        ActPlan::Deliberate { candidates, .. } => (2, candidates.max(2)),
    };
    let mut source = NoiseSource::new(noise, h, d);
    let draw = |source: &mut NoiseSource, n: usize| -> Result<Vec<f32>, EngineError> {
        let noise = source.next(n)?;
        let padded = policy.sample(ctx, &noise, n, steps)?;
        Ok(policy.slice_actions(&padded, n))
    };
    let mut normalized = draw(&mut source, first)?;
    let uncertainty = if first >= 2 && ad > 0 {
        dtw_distance(&normalized[..len], &normalized[len..2 * len], ad)
    } else {
        0.0
    };
    let (triggered, pick) = match plan {
        ActPlan::Single => (false, Pick::Medoid),
        ActPlan::Deliberate {
            threshold, pick, ..
        } => (threshold.is_none_or(|tau| uncertainty > tau), pick),
    };
    let (candidates, winner, rounds, comparisons) = if triggered {
        // The clutch engaged: the N-2 more draws are most of the work; not for nobody.
        if gone() {
            return Err(deadline_exceeded());
        }
        if total > first {
            normalized.extend(draw(&mut source, total - first)?);
        }
        stages.sample_us = micros_since(start);
        match pick {
            Pick::Medoid => {
                let chunks: Vec<&[f32]> = normalized.chunks_exact(len.max(1)).collect();
                let winner = if ad > 0 { medoid(&chunks, ad) } else { 0 };
                (total, winner, 0, 0)
            }
            Pick::Critic { symmetric } => {
                let t = Instant::now();
                let (winner, rounds, comparisons) =
                    tournament(m, stored, &normalized, total, len, symmetric)?;
                stages.critic_us = micros_since(t).max(1);
                (total, winner, rounds, comparisons)
            }
        }
    } else {
        stages.sample_us = micros_since(start);
        (1, 0, 0, 0)
    };
    let chosen = normalized
        .get(winner * len..(winner + 1) * len)
        .ok_or_else(|| EngineError::Internal(format!("candidate {winner} was not drawn")))?
        .to_vec();
    let actions = policy.unnormalize_actions(&chosen);
    Ok(Acted {
        actions,
        uncertainty,
        triggered,
        candidates,
        winner,
        rounds,
        comparisons,
        stages,
        kept: None,
    })
}

/// Noise handed out a few chunks at a time: a seeded stream continues where it left off,
/// explicit noise (validated to hold every row) is read row by row.
enum NoiseSource {
    Stream(Box<NoiseStream>, usize, usize),
    Explicit(Vec<f32>, usize, usize),
}

impl NoiseSource {
    fn new(noise: Noise, h: usize, d: usize) -> Self {
        match noise {
            Noise::Seed(seed) => NoiseSource::Stream(Box::new(NoiseStream::new(seed)), h, d),
            Noise::Explicit(values) => NoiseSource::Explicit(values, 0, h * d),
        }
    }

    /// The next `n` chunks `[n, h, d]`.
    fn next(&mut self, n: usize) -> Result<Vec<f32>, EngineError> {
        match self {
            NoiseSource::Stream(stream, h, d) => Ok(stream.next_chunks(n, *h, *d)),
            NoiseSource::Explicit(values, used, row) => {
                let end = *used + n * *row;
                let out = values
                    .get(*used..end)
                    .ok_or_else(|| EngineError::Internal("explicit noise has too few rows".into()))?
                    .to_vec();
                *used = end;
                Ok(out)
            }
        }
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
