//! The iteration-level scheduler on the model thread (the Orca / vLLM / TGI idea, applied to
//! flow matching). Every admitted request is a [`Job`] in [`Scheduler::jobs`], in one
//! [`Stage`] at a time, each stage holding what it works on: an observation awaiting its
//! prefill, row groups sampling on a prefix context, a round awaiting the critic. Each
//! iteration runs
//!
//! 1. one batched prefill over observations awaiting it, up to a token budget;
//! 2. one Euler step over sampling rows of many requests, each request's rows on its own
//!    prefix context at its own time `t`, up to a row budget;
//! 3. one critic pass over the pending tournament rounds and Compare pairs.
//!
//! and each stage is decided (a pure choice of what runs: [`choose_prefill`],
//! [`choose_rows`]), run (one batched model call) and applied (the jobs move on to their
//! next stage, or are answered and removed), as vLLM's `schedule` / `update_from_output`.
//! New requests are admitted between iterations, so a request that arrives mid-way joins at
//! the next step instead of waiting for the others to finish.
//!
//! Policy (`docs/ARCHITECTURE.md#the-scheduler`):
//! - Between callers, fair shares of the model's time ([`super::share`]): the work of a
//!   caller more than two iterations' cost ahead of the least-served caller present waits,
//!   and each caller's work in an iteration stays within what keeps it inside that (its
//!   most urgent item at least). Everything below orders the work within the shares.
//! - Order is earliest due first (FIFO among equals): a request is due at its deadline,
//!   but at most `due_within` after it arrived, which is also when a request without a
//!   deadline is due. So a tight deadline goes ahead, while a lax one (a client's 60 s
//!   timeout) and none (openpi, Control streams) share the model first come, first
//!   served: every front end gets the same share in the same mode. Prefill takes up to
//!   `max_batch_prefill_tokens` prefix tokens (at least one observation; `serve` makes it
//!   one observation on CPU, where a batched prefill costs each observation what it costs
//!   alone: a batch there only makes the iteration, and the memory it holds, larger).
//! - Rows: base rows (a request's first one or two: every step needs them) go ahead of
//!   deliberation rows. Deliberation rows join an iteration that has base rows only while
//!   it stays within `max_batch_rows`; an iteration without base rows takes every
//!   deliberation.
//! - Fairness: work that is ready but left out of an iteration is left out at most
//!   `max_wait_iterations` times in a row; then it goes first, whatever its kind or
//!   deadline. So no request waits more than `max_wait_iterations + 1` iterations for its
//!   next stage, one stream flooding ALWAYS cannot starve another's NEVER (base rows go
//!   first), and it is not starved itself.
//! - Load-aware clutch: an AUTO step whose deliberation cannot finish before its deadline
//!   at the measured iteration costs answers its first chunk instead (shed, `deadline`).
//!   ALWAYS never sheds.
//!
//! Invariants kept from the one-job worker: a request whose caller has gone is dropped
//! before its next stage and one whose deadline passed is answered DEADLINE_EXCEEDED (both
//! `skipped`, never `executed`); every other request is answered exactly once, when it
//! leaves the map ([`Scheduler::finish`]); a panic in the model fails the requests of that
//! batch with `Internal` and the thread lives on.

use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::Tensor;
use tokio::sync::mpsc;
use tracing::Span;

use super::batch::{self, StepRows};
use super::clutch::{ActMachine, Draw, Next, NoiseSource, Round, RowKind};
use super::config::{IterationHook, SchedulerConfig};
use super::error::EngineError;
use super::protocol::{
    deadline_exceeded, panic_message, Acted, Answer, Command, Compared, Envelope, Prefilled, Reply,
    Sampled, StoredContext,
};
use super::share::Shares;
use super::types::{micros, Shed, Timing, WorkerStats};
use crate::method::dtw::dtw_distance;
use crate::method::tournament::rounds_for;
use crate::model::critic::Critic;
use crate::model::preprocess::prefix_tokens;
use crate::model::{Guidance, Policy, PrefixContext, PreparedObservation};
use crate::telemetry::Metrics;

/// Rows of one request integrated together.
struct Group {
    kind: RowKind,
    /// `[rows, H, max_action_dim]`.
    x: Tensor,
    rows: usize,
    /// The next Euler step.
    k: usize,
    /// Iterations left out in a row.
    waited: usize,
}

impl Group {
    /// The rows of a draw, at step 0.
    fn new(policy: &Policy, draw: Draw) -> Result<Group, EngineError> {
        let Draw { kind, rows, noise } = draw;
        let shape = (rows, policy.info().horizon, policy.info().max_action_dim);
        Ok(Group {
            kind,
            x: Tensor::from_vec(noise, shape, policy.device())
                .map_err(|e| EngineError::Internal(e.to_string()))?,
            rows,
            k: 0,
            waited: 0,
        })
    }
}

/// Where a job is, with what that stage works on.
enum Stage {
    /// Awaiting its prefill (a Prefill, an Act).
    Prefill(PreparedObservation),
    /// Its row groups sampling on its context (a Sample; an Act after its prefill, with one
    /// group, or two at once in ALWAYS).
    Sampling(Vec<Group>),
    /// Awaiting a critic pass over its round (a Compare; an Act's tournament).
    Critic(Round),
}

/// What a job is, with what it keeps through its stages.
enum Work {
    Prefill,
    Sample,
    Act {
        /// Hand the context back for the store.
        keep: bool,
        machine: Box<ActMachine>,
    },
    Compare,
}

/// One admitted request, in [`Scheduler::jobs`] until it is answered or skipped.
struct Job {
    span: Span,
    reply: Reply,
    enqueued: Instant,
    deadline: Option<Instant>,
    /// When it is due, for the order of scheduling ([`SchedulerConfig::due_within`]).
    due: Instant,
    /// Whose share of the model it uses ([`with_caller_ranks`]).
    tenant: Arc<str>,
    /// Euler steps of its chunks.
    steps: usize,
    /// Iterations its prefill was ready but left out, in a row.
    waited: usize,
    /// The prefix context its rows and critic rounds run on (an Act's once prefilled).
    ctx: Option<Arc<StoredContext>>,
    /// Real-time chunking guidance for every row of the job.
    guidance: Option<Guidance>,
    timing: Timing,
    /// When its first stage, its first Euler step and its first critic pass started.
    started: Option<Instant>,
    sample_start: Option<Instant>,
    critic_start: Option<Instant>,
    stage: Stage,
    work: Work,
}

impl Job {
    /// `Some(false)`: its caller has gone; `Some(true)`: its deadline passed.
    fn gone_or_late(&self) -> Option<bool> {
        if self.reply.is_closed() {
            Some(false)
        } else if self.deadline.is_some_and(|d| Instant::now() >= d) {
            Some(true)
        } else {
            None
        }
    }

    /// Whether its context must keep the VLM's hidden states (the critic's raw features):
    /// a context stored for later calls (a Prefill, or an Act that keeps it) may be
    /// compared on, and an Act whose clutch may play a critic tournament needs them. A
    /// NEVER step or a medoid pick does not, and its prefill skips the last VLM layer's
    /// attention and MLP and the copies.
    fn needs_hidden(&self) -> bool {
        match &self.work {
            Work::Prefill => true,
            Work::Act { keep, machine } => *keep || machine.round_count() > 0,
            Work::Sample | Work::Compare => false,
        }
    }

    /// Its timing as answered now: queued until its first stage started; in the critic
    /// from its first pass (or the tournament's start) until now.
    fn timing(&self) -> Timing {
        let mut t = self.timing;
        if let Some(s) = self.started {
            t.queue_us = micros(s.saturating_duration_since(self.enqueued));
        }
        if let Some(s) = self.critic_start {
            t.critic_us = micros(s.elapsed()).max(1);
        }
        t
    }
}

/// Sends a job's answer (it ran: `executed`, and `failed` on an error).
fn send(stats: &WorkerStats, span: &Span, reply: Reply, answer: Result<Answer, EngineError>) {
    if let Err(e) = &answer {
        tracing::debug!(parent: span, kind = e.kind(), "job failed: {e}");
        stats.failed.fetch_add(1, Ordering::Relaxed);
    }
    stats.executed.fetch_add(1, Ordering::Relaxed);
    let _ = reply.send(answer);
}

fn internal(e: impl std::fmt::Display) -> EngineError {
    EngineError::Internal(e.to_string())
}

/// One item a stage may run: `key` (a job, or one of its groups) of job `job`, of `size`
/// (prefix tokens, rows), base or deliberation, left out `waited` times in a row.
struct Candidate<K> {
    key: K,
    job: u64,
    size: usize,
    base: bool,
    waited: usize,
}

/// What the choice of an iteration's work sees of one ready item (a row group, or an
/// observation waiting for its prefill).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Ready {
    /// Rows (a group) or prefix tokens (an observation).
    pub size: usize,
    /// Base rows (or an observation: every request needs its prefill).
    pub base: bool,
    /// Iterations it was left out of, in a row.
    pub waited: usize,
    /// When it is due (its deadline, at most `due_within` after arrival).
    pub due: Instant,
    /// Admission order.
    pub seq: u64,
    /// How many of its caller's ready items of the same kind come before it (earliest due
    /// first): [`with_caller_ranks`] sets it.
    pub rank: usize,
    /// How many callers present used less of the model than its caller
    /// ([`Shares::order`]): among items of the same rank the least-served caller's go first.
    pub served: usize,
}

/// Sets each item's [`Ready::rank`] among the items of the same caller (`tenants[k]` is
/// item k's) and kind, ordered by due time then admission. Ordering by rank first is fair
/// queuing between callers: each caller's most urgent ready work goes before anyone's
/// second, so one client flooding requests delays another's by one item at most per
/// iteration; within one caller the order stays earliest due first.
pub(crate) fn with_caller_ranks(mut ready: Vec<Ready>, tenants: &[&str]) -> Vec<Ready> {
    let mut order: Vec<usize> = (0..ready.len()).collect();
    order.sort_by_key(|&k| (tenants[k], ready[k].base, ready[k].due, ready[k].seq));
    let mut prev: Option<(&str, bool)> = None;
    let mut rank = 0;
    for k in order {
        let class = (tenants[k], ready[k].base);
        rank = if prev == Some(class) { rank + 1 } else { 0 };
        prev = Some(class);
        ready[k].rank = rank;
    }
    ready
}

/// Most urgent first: starving (left out `bound` times), then base before deliberation,
/// then each caller's first before anyone's second ([`with_caller_ranks`]), the
/// least-served caller's first among those, then earliest due, then admission order.
fn urgency(r: &Ready, bound: usize) -> (bool, bool, usize, usize, Instant, u64) {
    (r.waited < bound, !r.base, r.rank, r.served, r.due, r.seq)
}

/// The observations of one prefill (indices into `ready`): the most urgent within
/// `max_tokens`, at least one.
pub(crate) fn choose_prefill(ready: &[Ready], max_tokens: usize, bound: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..ready.len()).collect();
    order.sort_by_key(|&i| urgency(&ready[i], bound));
    let mut chosen = Vec::new();
    let mut tokens = 0;
    for i in order {
        let r = &ready[i];
        if !chosen.is_empty() && tokens + r.size > max_tokens && r.waited < bound {
            continue;
        }
        tokens += r.size;
        chosen.push(i);
    }
    chosen
}

/// The row groups of one Euler step (indices into `ready`): starving groups always; then
/// base groups while the base rows stay within `max_rows` (at least one group); then
/// deliberation groups while the whole step stays within `max_rows`, or without limit when
/// the step has no base rows.
pub(crate) fn choose_rows(ready: &[Ready], max_rows: usize, bound: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..ready.len()).collect();
    order.sort_by_key(|&i| urgency(&ready[i], bound));
    let (mut chosen, mut rows, mut base_rows) = (Vec::new(), 0usize, 0usize);
    for i in order {
        let r = &ready[i];
        let take = r.waited >= bound
            || chosen.is_empty()
            || if r.base {
                base_rows + r.size <= max_rows
            } else {
                rows + r.size <= max_rows || base_rows == 0
            };
        if take {
            rows += r.size;
            if r.base {
                base_rows += r.size;
            }
            chosen.push(i);
        }
    }
    chosen
}

/// Exponentially weighted averages of what iterations cost, for the load-aware clutch.
#[derive(Debug, Clone, Copy)]
struct Costs {
    /// Seconds of a whole iteration.
    iteration: f64,
    /// Seconds of the sample stage per row it stepped (its fixed part included, so an
    /// estimate from it errs long).
    per_row: f64,
    /// Seconds of the prefill stage per prefix token it ran.
    per_token: f64,
    /// Iterations from one step of a deliberation group to its next.
    deliberation_every: f64,
    /// Seconds of one critic stage.
    critic: f64,
}

impl Default for Costs {
    fn default() -> Self {
        Costs {
            iteration: 0.0,
            per_row: 0.0,
            per_token: 0.0,
            deliberation_every: 1.0,
            critic: 0.0,
        }
    }
}

fn ewma(v: &mut f64, x: f64) {
    *v = if *v == 0.0 { x } else { 0.8 * *v + 0.2 * x };
}

/// Runs model code, turning a panic (a bug) into an `Internal` error.
fn guarded<T>(
    stats: &WorkerStats,
    f: impl FnOnce() -> Result<T, EngineError>,
) -> Result<T, EngineError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(panic) => {
            stats.panicked.fetch_add(1, Ordering::Relaxed);
            let msg = panic_message(&*panic);
            tracing::error!("model code panicked: {msg}");
            Err(EngineError::Internal(format!("the model panicked: {msg}")))
        }
    }
}

/// The scheduler's state on the model thread.
pub(crate) struct Scheduler<'a> {
    policy: &'a Policy,
    critic: Option<&'a Critic>,
    stats: &'a WorkerStats,
    metrics: &'a Metrics,
    config: SchedulerConfig,
    hook: Option<IterationHook>,
    /// The jobs admitted and not yet answered, by admission order.
    jobs: BTreeMap<u64, Job>,
    next_seq: u64,
    /// Iterations started.
    iterations: u64,
    costs: Costs,
    /// Model time each tenant present has used ([`Shares`]).
    shares: Shares,
    /// Tenants whose work waits this iteration (ahead of their share), set at its start.
    waiting: Vec<Arc<str>>,
}

/// Iterations in a row that may panic before the scheduler gives up and the model thread
/// ends (one panic fails its requests and the next iteration goes on).
pub(crate) const MAX_PANICKED_ITERATIONS: usize = 3;

impl<'a> Scheduler<'a> {
    pub(crate) fn new(
        policy: &'a Policy,
        critic: Option<&'a Critic>,
        stats: &'a WorkerStats,
        metrics: &'a Metrics,
        config: SchedulerConfig,
        hook: Option<IterationHook>,
    ) -> Self {
        Scheduler {
            policy,
            critic,
            stats,
            metrics,
            config,
            hook,
            jobs: BTreeMap::new(),
            next_seq: 0,
            iterations: 0,
            costs: Costs::default(),
            shares: Shares::default(),
            waiting: Vec::new(),
        }
    }

    /// Runs until every sender is gone and every admitted request is answered; or, with
    /// an error saying why, after [`MAX_PANICKED_ITERATIONS`] iterations in a row panicked
    /// (the model is broken: the process should be restarted, see `cli::serve`).
    pub(crate) fn run(mut self, mut rx: mpsc::Receiver<Envelope>) -> Result<(), String> {
        tracing::debug!("model scheduler ready");
        let mut open = true;
        let mut panicked_in_a_row = 0;
        loop {
            if self.jobs.is_empty() {
                if !open {
                    break;
                }
                match rx.blocking_recv() {
                    Some(e) => self.admit_guarded(e),
                    None => break,
                }
            }
            while open {
                match rx.try_recv() {
                    Ok(e) => self.admit_guarded(e),
                    Err(mpsc::error::TryRecvError::Empty) => break,
                    Err(mpsc::error::TryRecvError::Disconnected) => open = false,
                }
            }
            match catch_unwind(AssertUnwindSafe(|| self.iterate())) {
                Ok(()) => panicked_in_a_row = 0,
                Err(panic) => {
                    panicked_in_a_row += 1;
                    let msg = panic_message(&*panic);
                    self.abandon_iteration(&msg);
                    if panicked_in_a_row >= MAX_PANICKED_ITERATIONS {
                        let why = format!(
                            "{panicked_in_a_row} scheduler iterations in a row panicked (the \
                             last: {msg}); the model thread stops"
                        );
                        tracing::error!("{why}");
                        return Err(why);
                    }
                }
            }
        }
        tracing::debug!("model scheduler stopped");
        Ok(())
    }

    /// Admits a job; a panic while admitting it (a bug) drops that job alone, whose caller
    /// then hears UNAVAILABLE, and is counted and logged.
    fn admit_guarded(&mut self, e: Envelope) {
        if let Err(panic) = catch_unwind(AssertUnwindSafe(|| self.admit(e))) {
            self.stats.panicked.fetch_add(1, Ordering::Relaxed);
            let msg = panic_message(&*panic);
            tracing::error!("admitting a job panicked: {msg}; the job was dropped");
        }
    }

    /// After a panic anywhere in an iteration (a bug): every job of it is answered
    /// INTERNAL and dropped, since its state may be half-updated; the next iteration starts
    /// clean with the requests admitted after it.
    fn abandon_iteration(&mut self, msg: &str) {
        self.stats.panicked.fetch_add(1, Ordering::Relaxed);
        tracing::error!(
            jobs = self.jobs.len(),
            "a scheduler iteration panicked: {msg}; its requests fail"
        );
        for job in std::mem::take(&mut self.jobs).into_values() {
            let e = EngineError::Internal(format!(
                "the model thread panicked in this request's iteration ({msg}); the request \
                 was dropped and the server goes on: retry it"
            ));
            send(self.stats, &job.span, job.reply, Err(e));
        }
    }

    /// A command becomes a job in the stage it starts at: Prefill and Act await their
    /// prefill, a Sample samples its rows, a Compare awaits the critic.
    fn admit(&mut self, e: Envelope) {
        self.stats.queued.fetch_sub(1, Ordering::Relaxed);
        let Envelope {
            cmd,
            reply,
            span,
            enqueued,
            deadline,
            tenant,
        } = e;
        let policy = self.policy;
        let info = policy.info();
        let (h, ad, max_ad) = (info.horizon, info.action_dim, info.max_action_dim);
        let mut rtc = None;
        let (steps, preprocess_us, ctx, stage, work) = match cmd {
            Command::Prefill { obs, preprocess_us } => (
                0,
                preprocess_us,
                None,
                Ok(Stage::Prefill(obs)),
                Work::Prefill,
            ),
            Command::Sample {
                ctx,
                n,
                steps,
                noise,
                rtc: r,
            } => {
                rtc = r;
                let group = NoiseSource::new(noise, h, max_ad)
                    .next(n)
                    .and_then(|noise| {
                        let kind = RowKind::Base;
                        Group::new(
                            policy,
                            Draw {
                                kind,
                                rows: n,
                                noise,
                            },
                        )
                    });
                let stage = group.map(|g| Stage::Sampling(vec![g]));
                (steps, 0, Some(ctx), stage, Work::Sample)
            }
            Command::Act {
                obs,
                preprocess_us,
                steps,
                noise,
                plan,
                keep,
                rtc: r,
            } => {
                rtc = r;
                let machine = ActMachine::new(plan, NoiseSource::new(noise, h, max_ad), h, ad);
                let work = Work::Act {
                    keep,
                    machine: Box::new(machine),
                };
                (steps, preprocess_us, None, Ok(Stage::Prefill(obs)), work)
            }
            Command::Compare {
                ctx,
                a,
                b,
                n,
                symmetric,
            } => {
                let round = Round {
                    a: policy.normalize_actions(&a),
                    b: policy.normalize_actions(&b),
                    pairs: n,
                    symmetric,
                };
                (0, 0, Some(ctx), Ok(Stage::Critic(round)), Work::Compare)
            }
        };
        // The left-over in the model's normalized space, on its device, once per job.
        let guidance = rtc
            .map(|r| {
                guarded(self.stats, || {
                    let prev = policy.normalize_actions(&r.left_over);
                    Ok(policy.guidance(&prev, r.len, &r.config)?)
                })
            })
            .transpose();
        let (stage, guidance) = match (stage, guidance) {
            (Ok(stage), Ok(guidance)) => (stage, guidance),
            (Err(e), _) | (_, Err(e)) => return send(self.stats, &span, reply, Err(e)),
        };
        let latest = enqueued + self.config.due_within;
        self.shares.join(&tenant);
        self.jobs.insert(
            self.next_seq,
            Job {
                span,
                reply,
                enqueued,
                deadline,
                due: deadline.map_or(latest, |d| d.min(latest)),
                tenant,
                steps,
                waited: 0,
                ctx,
                guidance,
                timing: Timing {
                    preprocess_us,
                    ..Timing::default()
                },
                started: None,
                sample_start: None,
                critic_start: None,
                stage,
                work,
            },
        );
        self.next_seq += 1;
    }

    /// Answers job `id` and removes it; a job already answered is not answered again.
    fn finish(&mut self, id: u64, answer: Result<Answer, EngineError>) {
        if let Some(job) = self.jobs.remove(&id) {
            send(self.stats, &job.span, job.reply, answer);
        }
    }

    /// Removes job `id` unfinished (`skipped`): its caller left, or (`late`) its deadline
    /// passed, which is answered.
    fn skip(&mut self, id: u64, late: bool) {
        let Some(job) = self.jobs.remove(&id) else {
            return;
        };
        tracing::debug!(parent: &job.span, late, "caller gone or deadline passed; job skipped");
        self.stats.skipped.fetch_add(1, Ordering::Relaxed);
        if late {
            let _ = job.reply.send(Err(deadline_exceeded()));
        }
    }

    /// One iteration: drop what nobody waits for, then prefill, one Euler step and one
    /// critic pass, each decided, run and applied.
    fn iterate(&mut self) {
        let start = Instant::now();
        if let Some(hook) = &self.hook {
            (hook.0)(self.iterations);
        }
        self.iterations += 1;
        let gone: Vec<(u64, bool)> = self
            .jobs
            .iter()
            .filter_map(|(&id, j)| {
                let hopeless = || self.cannot_finish_in_time(j).then_some(true);
                j.gone_or_late().or_else(hopeless).map(|late| (id, late))
            })
            .collect();
        for (id, late) in gone {
            self.skip(id, late);
        }
        self.waiting = self.tenants_ahead();
        let prefill = self.prefill_stage();
        let sample = self.sample_stage();
        let critic = self.critic_stage();
        let jobs = &self.jobs;
        self.shares
            .update(|t| jobs.values().any(|j| &*j.tenant == t), Instant::now());
        for (stage, ran) in [("prefill", prefill), ("sample", sample), ("critic", critic)] {
            if let Some((rows, took)) = ran {
                self.metrics.record_iteration(stage, rows, took);
            }
        }
        if let Some((_, took)) = critic {
            ewma(&mut self.costs.critic, took.as_secs_f64());
        }
        if let Some((rows, took)) = sample.filter(|(rows, _)| *rows > 0) {
            ewma(&mut self.costs.per_row, took.as_secs_f64() / rows as f64);
        }
        if prefill.is_some() || sample.is_some() || critic.is_some() {
            ewma(&mut self.costs.iteration, start.elapsed().as_secs_f64());
        }
    }

    /// Whether a job awaiting its prefill cannot finish before its deadline even alone:
    /// its prefill and its chunk's Euler steps (one row) at the measured rates take longer
    /// than the time left. Such a job is answered DEADLINE_EXCEEDED before it starts
    /// instead of spending the model's time on an answer its caller will not read (a
    /// deadline flood of large images whose decode leaves too little time: before this, a
    /// third of them were prefilled and then dropped, `tests/abuse.rs`). For one row and
    /// one observation the rates err short or are exact (measured over batches, whose cost
    /// per row and per token is at most one's alone), so a job that would make it is not
    /// refused, noise aside; until the rates are measured nothing is.
    fn cannot_finish_in_time(&self, job: &Job) -> bool {
        let (Some(deadline), Stage::Prefill(obs)) = (job.deadline, &job.stage) else {
            return false;
        };
        let tokens = prefix_tokens(self.policy.info(), obs) as f64;
        let least = self.costs.per_token * tokens + self.costs.per_row * job.steps as f64;
        Instant::now() + Duration::from_secs_f64(least) > deadline
    }

    /// How far a tenant may run ahead of the least-served one, in seconds: two iterations
    /// at their measured cost.
    fn share_slack(&self) -> f64 {
        2.0 * self.costs.iteration
    }

    /// The tenants more than [`Self::share_slack`] ahead of the least-served one present:
    /// their work waits this iteration ([`Shares`]).
    fn tenants_ahead(&self) -> Vec<Arc<str>> {
        let slack = self.share_slack();
        let mut ahead: Vec<Arc<str>> = Vec::new();
        for job in self.jobs.values() {
            if !ahead.contains(&job.tenant) && self.shares.ahead(&job.tenant, slack) {
                ahead.push(Arc::clone(&job.tenant));
            }
        }
        ahead
    }

    /// The jobs whose tenant does not wait this iteration.
    fn runnable(&self) -> impl Iterator<Item = (u64, &Job)> {
        self.jobs
            .iter()
            .filter(|(_, j)| !self.waiting.contains(&j.tenant))
            .map(|(&id, j)| (id, j))
    }

    /// Decides a stage's work: of the ready `items`, each tenant's within its headroom
    /// (most urgent first, earliest due then admission: what it may use beyond its count
    /// before it is more than the slack ahead of the least-served, [`Shares::headroom`],
    /// at `per_unit` seconds per unit of size; each tenant's first always) are offered, and
    /// `choose` picks among those. Returns what was offered and what was chosen.
    fn decide<K: Copy>(
        &self,
        mut items: Vec<Candidate<K>>,
        per_unit: f64,
        choose: impl FnOnce(&[Ready]) -> Vec<usize>,
    ) -> (Vec<Candidate<K>>, Vec<K>) {
        let slack = self.share_slack();
        items.sort_by(|a, b| {
            let (ja, jb) = (&self.jobs[&a.job], &self.jobs[&b.job]);
            (&ja.tenant, ja.due, a.job).cmp(&(&jb.tenant, jb.due, b.job))
        });
        // The tenant being walked, its headroom and what its items so far would use.
        let mut current: Option<(&str, f64, f64)> = None;
        items.retain(|item| {
            let tenant = &*self.jobs[&item.job].tenant;
            let cost = per_unit * item.size as f64;
            match &mut current {
                Some((t, headroom, spent)) if *t == tenant => {
                    *spent += cost;
                    *spent <= *headroom
                }
                _ => {
                    current = Some((tenant, self.shares.headroom(tenant, slack), cost));
                    true
                }
            }
        });
        items.sort_by_key(|item| item.job);
        let ready: Vec<Ready> = items
            .iter()
            .map(|item| {
                let job = &self.jobs[&item.job];
                Ready {
                    size: item.size,
                    base: item.base,
                    waited: item.waited,
                    due: job.due,
                    seq: item.job,
                    rank: 0,
                    served: self.shares.order(&job.tenant),
                }
            })
            .collect();
        let tenants: Vec<&str> = items.iter().map(|i| &*self.jobs[&i.job].tenant).collect();
        let chosen = choose(&with_caller_ranks(ready, &tenants));
        let chosen = chosen.into_iter().map(|k| items[k].key).collect();
        (items, chosen)
    }

    /// One batched prefill over the most urgent observations within the token budget.
    /// Returns `(observations, time)`.
    fn prefill_stage(&mut self) -> Option<(usize, Duration)> {
        // Decide.
        let info = self.policy.info();
        let items: Vec<Candidate<u64>> = self
            .runnable()
            .filter_map(|(id, job)| match &job.stage {
                Stage::Prefill(obs) => Some(Candidate {
                    key: id,
                    job: id,
                    size: prefix_tokens(info, obs),
                    base: true,
                    waited: job.waited,
                }),
                _ => None,
            })
            .collect();
        if items.is_empty() {
            return None;
        }
        let (max_tokens, bound) = (
            self.config.max_batch_prefill_tokens,
            self.config.max_wait_iterations,
        );
        let (offered, chosen) = self.decide(items, self.costs.per_token, |ready| {
            choose_prefill(ready, max_tokens, bound)
        });
        for item in &offered {
            let job = self
                .jobs
                .get_mut(&item.key)
                .expect("offered jobs are admitted");
            job.waited = if chosen.contains(&item.key) {
                0
            } else {
                job.waited + 1
            };
        }
        // Run.
        let start = Instant::now();
        let keep_hidden =
            self.critic.is_some() && chosen.iter().any(|id| self.jobs[id].needs_hidden());
        let observations: Vec<&PreparedObservation> = chosen
            .iter()
            .filter_map(|id| match &self.jobs[id].stage {
                Stage::Prefill(obs) => Some(obs),
                _ => None,
            })
            .collect();
        let policy = self.policy;
        let batched = guarded(self.stats, || {
            Ok(batch::prefill(policy, &observations, keep_hidden)?)
        });
        let results: Vec<Result<PrefixContext, EngineError>> = match batched {
            Ok(v) => v.into_iter().map(Ok).collect(),
            // One observation must not fail its neighbours: each again on its own.
            Err(_) if observations.len() > 1 => observations
                .iter()
                .map(|o| guarded(self.stats, || Ok(policy.prefill_with(o, keep_hidden)?)))
                .collect(),
            Err(e) => vec![Err(e)],
        };
        let took = start.elapsed();
        // Apply.
        let tokens: Vec<(u64, usize)> = offered
            .iter()
            .filter(|item| chosen.contains(&item.key))
            .map(|item| (item.key, item.size))
            .collect();
        let jobs = &self.jobs;
        let charged = tokens
            .iter()
            .map(|&(id, size)| (&*jobs[&id].tenant, size.max(1)));
        self.shares.charge(took.as_secs_f64(), charged);
        let total: usize = tokens.iter().map(|t| t.1).sum();
        if total > 0 {
            ewma(&mut self.costs.per_token, took.as_secs_f64() / total as f64);
        }
        for (&id, result) in chosen.iter().zip(results) {
            let job = self.jobs.get_mut(&id).expect("chosen jobs are admitted");
            job.started.get_or_insert(start);
            job.timing.prefill_us = job.timing.preprocess_us + micros(took);
            match result {
                Err(e) => self.finish(id, Err(e)),
                Ok(ctx) => self.prefilled(id, ctx),
            }
        }
        Some((chosen.len(), took))
    }

    /// A job's prefill is done: a Prefill is answered, an Act starts sampling.
    fn prefilled(&mut self, id: u64, ctx: PrefixContext) {
        let policy = self.policy;
        let Some(job) = self.jobs.get_mut(&id) else {
            return;
        };
        let ctx = Arc::new(StoredContext::new(ctx));
        match &mut job.work {
            Work::Prefill => {
                let answer = Prefilled {
                    ctx,
                    timing: job.timing(),
                };
                self.finish(id, Ok(Answer::Prefilled(answer)));
            }
            Work::Act { machine, .. } => {
                let groups = machine
                    .start()
                    .and_then(|draws| draws.into_iter().map(|d| Group::new(policy, d)).collect());
                job.ctx = Some(ctx);
                match groups {
                    Ok(groups) => job.stage = Stage::Sampling(groups),
                    Err(e) => self.finish(id, Err(e)),
                }
            }
            Work::Sample | Work::Compare => {}
        }
    }

    /// One Euler step over the chosen groups. Returns `(rows, time)`.
    fn sample_stage(&mut self) -> Option<(usize, Duration)> {
        // Decide.
        let mut items: Vec<Candidate<(u64, usize)>> = Vec::new();
        for (id, job) in self.runnable() {
            if let Stage::Sampling(groups) = &job.stage {
                items.extend(groups.iter().enumerate().map(|(g, group)| Candidate {
                    key: (id, g),
                    job: id,
                    size: group.rows,
                    base: group.kind == RowKind::Base,
                    waited: group.waited,
                }));
            }
        }
        if items.is_empty() {
            return None;
        }
        let (max_rows, bound) = (self.config.max_batch_rows, self.config.max_wait_iterations);
        let (offered, chosen) = self.decide(items, self.costs.per_row, |ready| {
            choose_rows(ready, max_rows, bound)
        });
        let rows: usize = offered
            .iter()
            .filter(|item| chosen.contains(&item.key))
            .map(|item| item.size)
            .sum();
        // Run.
        let start = Instant::now();
        let result = {
            let mut step: Vec<StepRows<'_>> = Vec::with_capacity(chosen.len());
            for (&id, job) in self.jobs.iter_mut() {
                let (Some(ctx), Stage::Sampling(groups)) = (&job.ctx, &mut job.stage) else {
                    continue;
                };
                for (g, group) in groups.iter_mut().enumerate() {
                    if chosen.contains(&(id, g)) {
                        step.push(StepRows {
                            ctx: &ctx.ctx,
                            x: &mut group.x,
                            k: group.k,
                            steps: job.steps,
                            guidance: job.guidance.as_ref(),
                        });
                    }
                }
            }
            let policy = self.policy;
            guarded(self.stats, || Ok(batch::euler_step(policy, &mut step)?))
        };
        let took = start.elapsed();
        // Apply.
        let jobs = &self.jobs;
        let charged = offered
            .iter()
            .filter(|item| chosen.contains(&item.key))
            .map(|item| (&*jobs[&item.job].tenant, item.size));
        self.shares.charge(took.as_secs_f64(), charged);
        for &(id, _) in &chosen {
            let job = self.jobs.get_mut(&id).expect("chosen jobs are admitted");
            job.started.get_or_insert(start);
            job.sample_start.get_or_insert(start);
        }
        if let Err(e) = result {
            for &(id, _) in &chosen {
                self.finish(id, Err(e.clone()));
            }
            return Some((rows, took));
        }
        // Advance the chosen groups; count the wait of the others offered (what waits for
        // its caller's share was not offered: that is not the starvation bound's).
        let mut finished: Vec<(u64, usize)> = Vec::new();
        for item in &offered {
            let (id, g) = item.key;
            let job = self.jobs.get_mut(&id).expect("offered jobs are admitted");
            let Stage::Sampling(groups) = &mut job.stage else {
                continue;
            };
            let group = &mut groups[g];
            if chosen.contains(&item.key) {
                if group.kind == RowKind::Deliberation {
                    let every = (group.waited + 1) as f64;
                    ewma(&mut self.costs.deliberation_every, every);
                }
                group.waited = 0;
                group.k += 1;
                if group.k >= job.steps {
                    finished.push(item.key);
                }
            } else {
                group.waited += 1;
            }
        }
        // Highest group index first, so removing one keeps the others' indices.
        finished.sort_by(|a, b| b.cmp(a));
        for (id, g) in finished {
            let group = match self.jobs.get_mut(&id).map(|j| &mut j.stage) {
                Some(Stage::Sampling(groups)) => groups.remove(g),
                _ => continue,
            };
            self.drawn(id, group, start + took);
        }
        Some((rows, took))
    }

    /// A group finished its steps: a Sample is answered, an Act's machine says what next.
    fn drawn(&mut self, id: u64, group: Group, at: Instant) {
        let policy = self.policy;
        let normalized = match group
            .x
            .to_dtype(candle_core::DType::F32)
            .and_then(|x| x.flatten_all())
            .and_then(|x| x.to_vec1::<f32>())
        {
            Ok(padded) => policy.slice_actions(&padded, group.rows),
            Err(e) => return self.finish(id, Err(internal(e))),
        };
        let Some(job) = self.jobs.get_mut(&id) else {
            return;
        };
        if let Some(s) = job.sample_start {
            job.timing.sample_us = micros(at.saturating_duration_since(s));
        }
        match &mut job.work {
            Work::Sample => self.sampled(id, group.rows, normalized),
            Work::Act { machine, .. } => {
                let next = machine.drawn(group.kind, normalized);
                self.act_next(id, next);
            }
            Work::Prefill | Work::Compare => {}
        }
    }

    /// A Sample has its `n` rows: their uncertainty, and the answer.
    fn sampled(&mut self, id: u64, n: usize, normalized: Vec<f32>) {
        let info = self.policy.info();
        let len = info.horizon * info.action_dim;
        let uncertainty = if n >= 2 && info.action_dim > 0 {
            dtw_distance(
                &normalized[..len],
                &normalized[len..2 * len],
                info.action_dim,
            )
        } else {
            0.0
        };
        let Some(job) = self.jobs.get(&id) else {
            return;
        };
        let answer = Sampled {
            actions: self.policy.unnormalize_actions(&normalized),
            normalized,
            uncertainty,
            timing: job.timing(),
        };
        self.finish(id, Ok(Answer::Sampled(answer)));
    }

    /// Moves an Act on after its machine said `next`.
    fn act_next(&mut self, id: u64, next: Next) {
        match next {
            Next::Wait => {}
            Next::Decide => self.deliberate_or_shed(id),
            Next::Critic => {
                let Some(job) = self.jobs.get_mut(&id) else {
                    return;
                };
                job.critic_start.get_or_insert_with(Instant::now);
                let Work::Act { machine, .. } = &job.work else {
                    return;
                };
                match machine.round() {
                    Some(round) => job.stage = Stage::Critic(round),
                    None => self.finish(id, Err(internal("the tournament has no round due"))),
                }
            }
            Next::Done => self.answer_act(id),
        }
    }

    /// AUTO's uncertainty exceeded the threshold: deliberate, unless nobody waits or the
    /// deliberation cannot finish before the deadline (shed).
    fn deliberate_or_shed(&mut self, id: u64) {
        let (policy, costs) = (self.policy, self.costs);
        let Some(job) = self.jobs.get_mut(&id) else {
            return;
        };
        if let Some(late) = job.gone_or_late() {
            return self.skip(id, late);
        }
        let steps = job.steps as f64;
        let Work::Act { machine, .. } = &mut job.work else {
            return;
        };
        let rounds = match machine.round_count() {
            0 => 0.0,
            n => f64::from(rounds_for(n)),
        };
        let rows = machine.deliberation_rows() as f64;
        // What the rest costs at the current load: the deliberation's steps, each as long
        // as an iteration now plus what its rows add, at the rate deliberation rows have
        // been stepping; then the tournament's critic passes.
        let per_step = costs.iteration + costs.per_row * rows;
        let estimate = steps * per_step * costs.deliberation_every + rounds * costs.critic;
        let late = job
            .deadline
            .is_some_and(|d| Instant::now() + Duration::from_secs_f64(estimate) > d);
        if late && costs.iteration > 0.0 {
            machine.shed(Shed::Deadline);
            self.metrics.record_shed(Shed::Deadline.as_str());
            return self.answer_act(id);
        }
        let next = match machine.deliberate() {
            Err(e) => return self.finish(id, Err(e)),
            Ok(Draw { rows: 0, .. }) => machine.nothing_more_to_draw(),
            Ok(draw) => match (Group::new(policy, draw), &mut job.stage) {
                (Ok(group), Stage::Sampling(groups)) => {
                    groups.push(group);
                    Next::Wait
                }
                (Ok(_), _) => return self.finish(id, Err(internal("an act is not sampling"))),
                (Err(e), _) => return self.finish(id, Err(e)),
            },
        };
        self.act_next(id, next);
    }

    /// Answers a finished Act.
    fn answer_act(&mut self, id: u64) {
        let Some(job) = self.jobs.get(&id) else {
            return;
        };
        let Work::Act { keep, machine } = &job.work else {
            return;
        };
        let answer = machine.answer().map(|chosen| {
            let comparisons = chosen.deliberation.comparisons as u64;
            self.stats
                .critic_comparisons
                .fetch_add(comparisons, Ordering::Relaxed);
            let kept = job.ctx.as_ref().filter(|_| *keep).map(Arc::clone);
            Answer::Acted(Acted {
                actions: self.policy.unnormalize_actions(&chosen.normalized),
                deliberation: chosen.deliberation,
                timing: job.timing(),
                kept,
            })
        });
        self.finish(id, answer);
    }

    /// One critic pass over every pending round and Compare. Returns `(pairs, time)`.
    fn critic_stage(&mut self) -> Option<(usize, Duration)> {
        // Decide: every round due, of the tenants within their share.
        let due: Vec<u64> = self
            .runnable()
            .filter(|(_, job)| matches!(job.stage, Stage::Critic(_)))
            .map(|(id, _)| id)
            .collect();
        if due.is_empty() {
            return None;
        }
        let start = Instant::now();
        let Some(critic) = self.critic else {
            for id in due {
                let e = EngineError::FailedPrecondition("no critic is loaded".into());
                self.finish(id, Err(e));
            }
            return None;
        };
        // Run: the critic's per-context features, built at most once per context, then
        // one pass over every round.
        let mut ready = Vec::new();
        for id in due {
            let job = self.jobs.get_mut(&id).expect("due jobs are admitted");
            job.started.get_or_insert(start);
            job.critic_start.get_or_insert(start);
            let built = match &job.ctx {
                Some(c) => guarded(self.stats, || {
                    c.critic_context(critic, self.policy, self.stats)
                        .map(|_| ())
                }),
                None => Err(internal("no context")),
            };
            match built {
                Ok(()) => ready.push(id),
                Err(e) => self.finish(id, Err(e)),
            }
        }
        let rounds: Vec<(u64, &Round)> = ready
            .iter()
            .filter_map(|id| match &self.jobs[id].stage {
                Stage::Critic(round) => Some((*id, round)),
                _ => None,
            })
            .collect();
        let groups: Vec<_> = rounds
            .iter()
            .filter_map(|(id, round)| {
                let cctx = self.jobs[id].ctx.as_ref()?.built_critic_context()?;
                Some((cctx, *round))
            })
            .collect();
        let result = if groups.len() == ready.len() {
            guarded(self.stats, || Ok(batch::compare(critic, &groups)?))
        } else {
            Err(internal("a critic context is missing"))
        };
        let took = start.elapsed();
        // Apply.
        let pairs: Vec<(u64, usize)> = rounds.iter().map(|(id, r)| (*id, r.pairs)).collect();
        let jobs = &self.jobs;
        let charged = pairs.iter().map(|&(id, n)| (&*jobs[&id].tenant, n));
        self.shares.charge(took.as_secs_f64(), charged);
        match result {
            Err(e) => {
                for id in ready {
                    self.finish(id, Err(e.clone()));
                }
            }
            Ok(probs) => {
                for (&(id, n), p) in pairs.iter().zip(probs) {
                    self.scored(id, n, p);
                }
            }
        }
        Some((pairs.iter().map(|p| p.1).sum(), took))
    }

    /// A job's critic round (`n` pairs) was scored: a Compare is answered, an Act's
    /// tournament goes on.
    fn scored(&mut self, id: u64, n: usize, p: Vec<f32>) {
        let Some(job) = self.jobs.get_mut(&id) else {
            return;
        };
        match &mut job.work {
            Work::Act { machine, .. } => {
                let next = machine.scored(&p);
                self.act_next(id, next);
            }
            Work::Compare => {
                let stats = &self.stats.critic_comparisons;
                stats.fetch_add(n as u64, Ordering::Relaxed);
                let timing = job.timing();
                self.finish(id, Ok(Answer::Compared(Compared { p, timing })));
            }
            Work::Prefill | Work::Sample => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ready item that arrived at `t0` with a deadline `deadline` ms later (or none),
    /// due as the scheduler makes it with `due_within` = 1 s.
    fn ready(size: usize, base: bool, waited: usize, deadline: Option<u64>, seq: u64) -> Ready {
        let t0 = *T0.get_or_init(Instant::now);
        let latest = t0 + Duration::from_secs(1);
        Ready {
            size,
            base,
            waited,
            due: deadline.map_or(latest, |ms| latest.min(t0 + Duration::from_millis(ms))),
            seq,
            rank: 0,
            served: 0,
        }
    }

    static T0: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();

    #[test]
    fn base_rows_go_ahead_of_deliberation_rows_within_the_budget() {
        // Two NEVER rows, one AUTO base pair, a 14-row deliberation: budget 8.
        let r = [
            ready(14, false, 0, None, 0),
            ready(1, true, 0, None, 1),
            ready(2, true, 0, None, 2),
            ready(1, true, 0, None, 3),
        ];
        assert_eq!(choose_rows(&r, 8, 4), vec![1, 2, 3]);
        // Room for both: all of it.
        assert_eq!(choose_rows(&r, 18, 4), vec![1, 2, 3, 0]);
        // No base rows: every deliberation, whatever the budget.
        let d = [ready(14, false, 0, None, 0), ready(14, false, 0, None, 1)];
        assert_eq!(choose_rows(&d, 8, 4), vec![0, 1]);
        // A group larger than the budget still runs alone.
        assert_eq!(choose_rows(&[ready(20, true, 0, None, 0)], 8, 4), vec![0]);
    }

    #[test]
    fn starving_work_goes_first_so_nothing_waits_past_the_bound() {
        let r = [
            ready(14, false, 4, None, 0),
            ready(8, true, 0, None, 1),
            ready(8, true, 0, None, 2),
        ];
        // The deliberation has been left out 4 times: it goes first, and the base rows
        // that fit after it.
        assert_eq!(choose_rows(&r, 16, 4), vec![0, 1, 2]);
        assert_eq!(choose_rows(&r, 16, 5), vec![1, 2]);
        // Simulated iterations: a flood of base rows, one deliberation; it is left out at
        // most `bound` times in a row.
        let bound = 3;
        let mut waited = 0;
        let mut longest = 0;
        for it in 0..40u64 {
            let r = [
                ready(14, false, waited, None, 0),
                ready(4, true, 0, None, it + 1),
                ready(4, true, 0, None, it + 2),
            ];
            if choose_rows(&r, 8, bound).contains(&0) {
                waited = 0;
            } else {
                waited += 1;
                longest = longest.max(waited);
            }
        }
        assert_eq!(longest, bound);
    }

    #[test]
    fn prefill_is_earliest_deadline_first_within_the_token_budget() {
        let r = [
            ready(600, true, 0, None, 0),
            ready(600, true, 0, Some(500), 1),
            ready(600, true, 0, Some(100), 2),
            ready(600, true, 0, None, 3),
        ];
        // Deadlines first (earliest first), then FIFO among those without one.
        assert_eq!(choose_prefill(&r, 2400, 4), vec![2, 1, 0, 3]);
        assert_eq!(choose_prefill(&r, 1300, 4), vec![2, 1]);
        // At least one, even over the budget.
        assert_eq!(choose_prefill(&r, 10, 4), vec![2]);
        // A starving observation goes first, whatever the deadlines.
        let r = [
            ready(600, true, 0, Some(100), 0),
            ready(600, true, 4, None, 1),
        ];
        assert_eq!(choose_prefill(&r, 600, 4), vec![1]);
        assert_eq!(choose_prefill(&r, 1200, 4), vec![1, 0]);
        // A deadline later than `due_within` is due then, as if it had none: first come,
        // first served among lax deadlines and none (every front end the same share).
        let lax = [
            ready(600, true, 0, None, 0),
            ready(600, true, 0, Some(60_000), 1),
            ready(600, true, 0, None, 2),
        ];
        assert_eq!(choose_prefill(&lax, 600, 4), vec![0]);
        assert_eq!(choose_prefill(&lax, 1800, 4), vec![0, 1, 2]);
    }

    #[test]
    fn each_callers_first_item_goes_before_anyones_second() {
        // A flood of four from one caller, then a robot's one and another caller's one.
        let r: Vec<Ready> = (0..6).map(|k| ready(600, true, 0, None, k)).collect();
        let tenants = ["flood", "flood", "flood", "flood", "robot", "other"];
        let r = with_caller_ranks(r, &tenants);
        assert_eq!(
            r.iter().map(|x| x.rank).collect::<Vec<_>>(),
            vec![0, 1, 2, 3, 0, 0]
        );
        assert_eq!(choose_prefill(&r, 1200, 4), vec![0, 4]);
        assert_eq!(choose_prefill(&r, 3600, 4), vec![0, 4, 5, 1, 2, 3]);
        // Within one caller the order stays earliest due first.
        let one = with_caller_ranks(
            vec![ready(1, true, 0, None, 0), ready(1, true, 0, Some(100), 1)],
            &["a", "a"],
        );
        assert_eq!(choose_rows(&one, 1, 4), vec![1]);
    }
}
