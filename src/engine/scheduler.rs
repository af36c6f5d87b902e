//! The iteration-level scheduler on the model thread (the Orca / vLLM / TGI idea, applied to
//! flow matching). Every admitted request is a small state machine; each iteration runs
//!
//! 1. one batched prefill over observations waiting for it, up to a token budget;
//! 2. one Euler step over sampling rows of many requests, each request's rows on its own
//!    prefix context at its own time `t`, up to a row budget;
//! 3. one critic pass over the pending tournament rounds and Compare pairs.
//!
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
//!   `max_batch_prefill_tokens` prefix tokens (at least one observation).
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
//! `skipped`, never `executed`); every other request is answered exactly once; a panic in
//! the model fails the requests of that batch with `Internal` and the thread lives on.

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
use super::dtw::dtw_distance;
use super::error::EngineError;
use super::protocol::{
    deadline_exceeded, panic_message, Acted, Command, Compared, Envelope, Kept, Prefilled, Reply,
    Sampled, StoredContext,
};
use super::request::Noise;
use super::share::Shares;
use super::tournament::rounds_for;
use super::types::{Shed, Timing, WorkerStats};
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

/// What a request is and where it is.
enum Work {
    Prefill {
        /// Until it is prefilled.
        input: Option<PreparedObservation>,
        reply: Reply<Prefilled>,
    },
    Sample {
        ctx: Arc<StoredContext>,
        n: usize,
        noise: Option<Noise>,
        reply: Reply<Sampled>,
    },
    Act {
        input: Option<PreparedObservation>,
        ctx: Option<StoredContext>,
        bytes: usize,
        keep: bool,
        machine: Box<ActMachine>,
        reply: Reply<Acted>,
    },
    Compare {
        ctx: Arc<StoredContext>,
        /// Normalized `[n, H, action_dim]`.
        a: Vec<f32>,
        b: Vec<f32>,
        n: usize,
        symmetric: bool,
        reply: Reply<Compared>,
    },
}

/// One admitted request.
struct Job {
    seq: u64,
    span: Span,
    enqueued: Instant,
    deadline: Option<Instant>,
    /// When it is due, for the order of scheduling ([`SchedulerConfig::due_within`]).
    due: Instant,
    /// Whose share of the model it uses ([`with_caller_ranks`]).
    tenant: Arc<str>,
    steps: usize,
    /// Iterations its prefill was ready but left out, in a row.
    waited: usize,
    groups: Vec<Group>,
    timing: Timing,
    sample_start: Option<Instant>,
    critic_start: Option<Instant>,
    done: bool,
    /// Real-time chunking guidance for every row of the job.
    guidance: Option<Guidance>,
    work: Work,
}

impl Job {
    fn caller_gone(&self) -> bool {
        match &self.work {
            Work::Prefill { reply, .. } => reply.is_closed(),
            Work::Sample { reply, .. } => reply.is_closed(),
            Work::Act { reply, .. } => reply.is_closed(),
            Work::Compare { reply, .. } => reply.is_closed(),
        }
    }

    /// Answers an error (the job ran: `executed`, `failed`).
    fn fail(&mut self, stats: &WorkerStats, e: EngineError) {
        tracing::debug!(parent: &self.span, kind = e.kind(), "job failed: {e}");
        stats.failed.fetch_add(1, Ordering::Relaxed);
        stats.executed.fetch_add(1, Ordering::Relaxed);
        self.done = true;
        match std::mem::replace(
            &mut self.work,
            Work::Prefill {
                input: None,
                reply: closed(),
            },
        ) {
            Work::Prefill { reply, .. } => drop(reply.send(Err(e))),
            Work::Sample { reply, .. } => drop(reply.send(Err(e))),
            Work::Act { reply, .. } => drop(reply.send(Err(e))),
            Work::Compare { reply, .. } => drop(reply.send(Err(e))),
        }
    }

    /// Drops the job unfinished (`skipped`): its caller left, or (`deadline`) its deadline
    /// passed, which is answered.
    fn skip(&mut self, stats: &WorkerStats, deadline: bool) {
        tracing::debug!(parent: &self.span, deadline, "caller gone or deadline passed; job skipped");
        stats.skipped.fetch_add(1, Ordering::Relaxed);
        self.done = true;
        let work = std::mem::replace(
            &mut self.work,
            Work::Prefill {
                input: None,
                reply: closed(),
            },
        );
        if deadline {
            let e = deadline_exceeded();
            match work {
                Work::Prefill { reply, .. } => drop(reply.send(Err(e))),
                Work::Sample { reply, .. } => drop(reply.send(Err(e))),
                Work::Act { reply, .. } => drop(reply.send(Err(e))),
                Work::Compare { reply, .. } => drop(reply.send(Err(e))),
            }
        }
    }

    fn gone_or_late(&self) -> Option<bool> {
        if self.caller_gone() {
            Some(false)
        } else if self.deadline.is_some_and(|d| Instant::now() >= d) {
            Some(true)
        } else {
            None
        }
    }

    fn input(&mut self) -> Option<&mut Option<PreparedObservation>> {
        match &mut self.work {
            Work::Prefill { input, .. } | Work::Act { input, .. } => {
                input.is_some().then_some(input)
            }
            _ => None,
        }
    }

    /// Whether its context must keep the VLM's hidden states (the critic's raw features):
    /// a context stored for later calls (a Prefill, or an Act that keeps it) may be
    /// compared on, and an Act whose clutch may play a critic tournament needs them. A
    /// NEVER step or a medoid pick does not, and its prefill skips the last VLM layer's
    /// attention and MLP and the copies.
    fn needs_hidden(&self) -> bool {
        match &self.work {
            Work::Prefill { .. } => true,
            Work::Act { keep, machine, .. } => *keep || machine.round_count() > 0,
            Work::Sample { .. } | Work::Compare { .. } => false,
        }
    }

    fn context(&self) -> Option<&StoredContext> {
        match &self.work {
            Work::Prefill { .. } => None,
            Work::Sample { ctx, .. } | Work::Compare { ctx, .. } => Some(ctx),
            Work::Act { ctx, .. } => ctx.as_ref(),
        }
    }

    /// The critic round this job waits for.
    fn critic_round(&self) -> Option<Round> {
        match &self.work {
            Work::Act { machine, .. } => machine.round(),
            Work::Compare {
                a, b, n, symmetric, ..
            } => Some(Round {
                a: a.clone(),
                b: b.clone(),
                pairs: *n,
                symmetric: *symmetric,
            }),
            _ => None,
        }
    }
}

/// A reply nobody waits for (the placeholder left behind by `mem::replace`).
fn closed<T>() -> Reply<T> {
    tokio::sync::oneshot::channel().0
}

fn micros(d: Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX)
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
    jobs: Vec<Job>,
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
            jobs: Vec::new(),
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
        let jobs = self.jobs.iter().filter(|j| !j.done).count();
        tracing::error!(
            jobs,
            "a scheduler iteration panicked: {msg}; its requests fail"
        );
        for job in self.jobs.iter_mut().filter(|j| !j.done) {
            job.fail(
                self.stats,
                EngineError::Internal(format!(
                    "the model thread panicked in this request's iteration ({msg}); the \
                     request was dropped and the server goes on: retry it"
                )),
            );
        }
        self.jobs.clear();
    }

    fn admit(&mut self, e: Envelope) {
        self.stats.queued.fetch_sub(1, Ordering::Relaxed);
        let Envelope {
            cmd,
            span,
            enqueued,
            deadline,
            tenant,
        } = e;
        let info = self.policy.info();
        let (h, ad) = (info.horizon, info.action_dim);
        let (steps, preprocess_us, rtc, work) = match cmd {
            Command::Prefill {
                obs,
                preprocess_us,
                reply,
            } => (
                0,
                preprocess_us,
                None,
                Work::Prefill {
                    input: Some(obs),
                    reply,
                },
            ),
            Command::Sample {
                ctx,
                n,
                steps,
                noise,
                rtc,
                reply,
            } => (
                steps,
                0,
                rtc,
                Work::Sample {
                    ctx,
                    n,
                    noise: Some(noise),
                    reply,
                },
            ),
            Command::Act {
                obs,
                preprocess_us,
                steps,
                noise,
                plan,
                keep,
                rtc,
                reply,
            } => (
                steps,
                preprocess_us,
                rtc,
                Work::Act {
                    input: Some(obs),
                    ctx: None,
                    bytes: 0,
                    keep,
                    machine: Box::new(ActMachine::new(
                        plan,
                        NoiseSource::new(noise, h, info.max_action_dim),
                        h,
                        ad,
                    )),
                    reply,
                },
            ),
            Command::Compare {
                ctx,
                a,
                b,
                n,
                symmetric,
                reply,
            } => (
                0,
                0,
                None,
                Work::Compare {
                    ctx,
                    a: self.policy.normalize_actions(&a),
                    b: self.policy.normalize_actions(&b),
                    n,
                    symmetric,
                    reply,
                },
            ),
        };
        // The left-over in the model's normalized space, on its device, once per job.
        let guidance = rtc.map(|r| {
            guarded(self.stats, || {
                let prev = self.policy.normalize_actions(&r.left_over);
                Ok(self.policy.guidance(&prev, r.len, &r.config)?)
            })
        });
        let (guidance, failed) = match guidance {
            None => (None, None),
            Some(Ok(g)) => (Some(g), None),
            Some(Err(e)) => (None, Some(e)),
        };
        let latest = enqueued + self.config.due_within;
        self.shares.join(&tenant);
        self.jobs.push(Job {
            seq: self.next_seq,
            span,
            enqueued,
            deadline,
            due: deadline.map_or(latest, |d| d.min(latest)),
            tenant,
            steps,
            waited: 0,
            groups: Vec::new(),
            timing: Timing {
                preprocess_us,
                ..Timing::default()
            },
            sample_start: None,
            critic_start: None,
            done: false,
            guidance,
            work,
        });
        self.next_seq += 1;
        if let Some(e) = failed {
            if let Some(job) = self.jobs.last_mut() {
                job.fail(self.stats, e);
            }
        }
    }

    /// One iteration: prefill, one Euler step, one critic pass; then answers and removes
    /// what finished.
    fn iterate(&mut self) {
        let start = Instant::now();
        if let Some(hook) = &self.hook {
            (hook.0)(self.iterations);
        }
        self.iterations += 1;
        // A job that already failed (in `admit`) was answered: it is not skipped too.
        for job in self.jobs.iter_mut().filter(|j| !j.done) {
            if let Some(deadline) = job.gone_or_late() {
                job.skip(self.stats, deadline);
            }
        }
        self.start_samples();
        self.waiting = self.tenants_ahead();
        let prefill = self.prefill_stage();
        let sample = self.sample_stage();
        let critic = self.critic_stage();
        self.jobs.retain(|j| !j.done);
        let jobs = &self.jobs;
        self.shares
            .update(|t| jobs.iter().any(|j| &*j.tenant == t), Instant::now());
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
        for job in self.jobs.iter().filter(|j| !j.done) {
            if !ahead.contains(&job.tenant) && self.shares.ahead(&job.tenant, slack) {
                ahead.push(Arc::clone(&job.tenant));
            }
        }
        ahead
    }

    /// Whether job `i`'s tenant waits this iteration.
    fn waits(&self, i: usize) -> bool {
        self.waiting.contains(&self.jobs[i].tenant)
    }

    /// Of each tenant's ready items (`(job, estimated seconds)`), most urgent first
    /// (earliest due, then admission), those within its headroom: what it may use beyond
    /// its count before it is more than the slack ahead of the least-served
    /// ([`Shares::headroom`]); each tenant's first always. Returns the kept positions in
    /// `items`, in their order.
    fn within_shares(&self, items: &[(usize, f64)]) -> Vec<usize> {
        let slack = self.share_slack();
        let mut order: Vec<usize> = (0..items.len()).collect();
        order.sort_by(|&a, &b| {
            let (ja, jb) = (&self.jobs[items[a].0], &self.jobs[items[b].0]);
            (&ja.tenant, ja.due, ja.seq).cmp(&(&jb.tenant, jb.due, jb.seq))
        });
        let mut keep = vec![false; items.len()];
        // The tenant being walked, its headroom and what its items so far would use.
        let mut current: Option<(&str, f64, f64)> = None;
        for k in order {
            let tenant = &*self.jobs[items[k].0].tenant;
            let cost = items[k].1;
            match &mut current {
                Some((t, headroom, spent)) if *t == tenant => {
                    *spent += cost;
                    keep[k] = *spent <= *headroom;
                }
                _ => {
                    current = Some((tenant, self.shares.headroom(tenant, slack), cost));
                    keep[k] = true;
                }
            }
        }
        (0..items.len()).filter(|&k| keep[k]).collect()
    }

    /// Sample jobs draw their rows from their noise.
    fn start_samples(&mut self) {
        let info = self.policy.info();
        let (h, d) = (info.horizon, info.max_action_dim);
        let device = self.policy.device();
        for job in self.jobs.iter_mut().filter(|j| !j.done) {
            let Work::Sample { n, noise, .. } = &mut job.work else {
                continue;
            };
            let Some(noise) = noise.take() else { continue };
            let n = *n;
            let x = NoiseSource::new(noise, h, d).next(n).and_then(|v| {
                Tensor::from_vec(v, (n, h, d), device)
                    .map_err(|e| EngineError::Internal(e.to_string()))
            });
            match x {
                Ok(x) => {
                    job.timing.queue_us = micros(job.enqueued.elapsed());
                    job.groups.push(Group {
                        kind: RowKind::Base,
                        x,
                        rows: n,
                        k: 0,
                        waited: 0,
                    });
                }
                Err(e) => job.fail(self.stats, e),
            }
        }
    }

    /// One batched prefill over the most urgent observations within the token budget.
    /// Returns `(observations, time)`.
    fn prefill_stage(&mut self) -> Option<(usize, Duration)> {
        let bound = self.config.max_wait_iterations;
        let mut waiting: Vec<usize> = Vec::new();
        for i in 0..self.jobs.len() {
            if !self.jobs[i].done && self.jobs[i].input().is_some() && !self.waits(i) {
                waiting.push(i);
            }
        }
        if waiting.is_empty() {
            return None;
        }
        let info = self.policy.info();
        let size_of = |job: &Job| match &job.work {
            Work::Prefill { input: Some(p), .. } | Work::Act { input: Some(p), .. } => {
                prefix_tokens(info, p)
            }
            _ => 0,
        };
        // Each tenant's observations within its share of the model.
        let per_token = self.costs.per_token;
        let items: Vec<(usize, f64)> = waiting
            .iter()
            .map(|&i| (i, per_token * size_of(&self.jobs[i]) as f64))
            .collect();
        let waiting: Vec<usize> = self
            .within_shares(&items)
            .into_iter()
            .map(|k| waiting[k])
            .collect();
        let ready: Vec<Ready> = waiting
            .iter()
            .map(|&i| {
                let job = &self.jobs[i];
                let size = size_of(job);
                Ready {
                    size,
                    base: true,
                    waited: job.waited,
                    due: job.due,
                    seq: job.seq,
                    rank: 0,
                    served: self.shares.order(&job.tenant),
                }
            })
            .collect();
        let tenants: Vec<&str> = waiting.iter().map(|&i| &*self.jobs[i].tenant).collect();
        let ready = with_caller_ranks(ready, &tenants);
        let chosen_k = choose_prefill(&ready, self.config.max_batch_prefill_tokens, bound);
        let tokens: Vec<(usize, usize)> = chosen_k
            .iter()
            .map(|&k| (waiting[k], ready[k].size))
            .collect();
        let chosen: Vec<usize> = chosen_k.into_iter().map(|k| waiting[k]).collect();
        for &i in &waiting {
            let job = &mut self.jobs[i];
            if chosen.contains(&i) {
                job.waited = 0;
            } else {
                job.waited += 1;
            }
        }
        let start = Instant::now();
        let keep_hidden =
            self.critic.is_some() && chosen.iter().any(|&i| self.jobs[i].needs_hidden());
        let (chosen, prepared): (Vec<usize>, Vec<PreparedObservation>) = chosen
            .into_iter()
            .filter_map(|i| self.jobs[i].input().and_then(Option::take).map(|p| (i, p)))
            .unzip();
        let refs: Vec<&PreparedObservation> = prepared.iter().collect();
        let batched = guarded(self.stats, || {
            Ok(batch::prefill(self.policy, &refs, keep_hidden)?)
        });
        let results: Vec<Result<PrefixContext, EngineError>> = match batched {
            Ok(v) => v.into_iter().map(Ok).collect(),
            // One observation must not fail its neighbours: each again on its own.
            Err(_) if refs.len() > 1 => refs
                .iter()
                .map(|o| {
                    guarded(self.stats, || {
                        Ok(self.policy.prefill_with(o, keep_hidden)?)
                    })
                })
                .collect(),
            Err(e) => vec![Err(e)],
        };
        let took = start.elapsed();
        let jobs = &self.jobs;
        self.shares.charge(
            took.as_secs_f64(),
            tokens
                .iter()
                .map(|&(i, size)| (&*jobs[i].tenant, size.max(1))),
        );
        let total: usize = tokens.iter().map(|t| t.1).sum();
        if total > 0 {
            ewma(&mut self.costs.per_token, took.as_secs_f64() / total as f64);
        }
        for (&i, result) in chosen.iter().zip(results) {
            let queue_us = micros(start.saturating_duration_since(self.jobs[i].enqueued));
            let job = &mut self.jobs[i];
            job.timing.queue_us = queue_us;
            job.timing.prefill_us = job.timing.preprocess_us + micros(took);
            match result {
                Err(e) => job.fail(self.stats, e),
                Ok(ctx) => self.prefilled(i, ctx),
            }
        }
        Some((chosen.len(), took))
    }

    /// A job's prefill is done.
    fn prefilled(&mut self, i: usize, ctx: PrefixContext) {
        let info = self.policy.info();
        let (h, d) = (info.horizon, info.max_action_dim);
        let device = self.policy.device().clone();
        let stats = self.stats;
        let job = &mut self.jobs[i];
        let bytes = ctx.byte_size();
        let prefix_tokens = ctx.prefix_tokens();
        let stored = StoredContext::new(ctx);
        match &mut job.work {
            Work::Prefill { .. } => {
                let timing = job.timing;
                let reply = match std::mem::replace(
                    &mut job.work,
                    Work::Prefill {
                        input: None,
                        reply: closed(),
                    },
                ) {
                    Work::Prefill { reply, .. } => reply,
                    _ => unreachable!(),
                };
                stats.executed.fetch_add(1, Ordering::Relaxed);
                job.done = true;
                let _ = reply.send(Ok(Prefilled {
                    ctx: stored,
                    prefix_tokens,
                    bytes,
                    timing,
                }));
            }
            Work::Act {
                ctx,
                bytes: b,
                machine,
                ..
            } => {
                *ctx = Some(stored);
                *b = bytes;
                let draws = machine.start();
                let groups = draws.and_then(|draws| {
                    draws
                        .into_iter()
                        .map(|Draw { kind, rows, noise }| {
                            let x = Tensor::from_vec(noise, (rows, h, d), &device)
                                .map_err(|e| EngineError::Internal(e.to_string()))?;
                            Ok(Group {
                                kind,
                                x,
                                rows,
                                k: 0,
                                waited: 0,
                            })
                        })
                        .collect::<Result<Vec<_>, EngineError>>()
                });
                match groups {
                    Ok(g) => job.groups = g,
                    Err(e) => job.fail(stats, e),
                }
            }
            Work::Sample { .. } | Work::Compare { .. } => {}
        }
    }

    /// One Euler step over the chosen groups. Returns `(rows, time)`.
    fn sample_stage(&mut self) -> Option<(usize, Duration)> {
        let bound = self.config.max_wait_iterations;
        // (job, group) of every group ready to step, most urgent first.
        let mut ready: Vec<(usize, usize)> = Vec::new();
        for (i, job) in self.jobs.iter().enumerate() {
            if !job.done && !self.waits(i) {
                ready.extend((0..job.groups.len()).map(|g| (i, g)));
            }
        }
        if ready.is_empty() {
            return None;
        }
        // Each tenant's groups within its share of the model: only those are offered.
        let per_row = self.costs.per_row;
        let items: Vec<(usize, f64)> = ready
            .iter()
            .map(|&(i, g)| (i, per_row * self.jobs[i].groups[g].rows as f64))
            .collect();
        let ready: Vec<(usize, usize)> = self
            .within_shares(&items)
            .into_iter()
            .map(|k| ready[k])
            .collect();
        let candidates: Vec<Ready> = ready
            .iter()
            .map(|&(i, g)| {
                let job = &self.jobs[i];
                let group = &job.groups[g];
                Ready {
                    size: group.rows,
                    base: group.kind == RowKind::Base,
                    waited: group.waited,
                    due: job.due,
                    seq: job.seq,
                    rank: 0,
                    served: self.shares.order(&job.tenant),
                }
            })
            .collect();
        let tenants: Vec<&str> = ready.iter().map(|&(i, _)| &*self.jobs[i].tenant).collect();
        let candidates = with_caller_ranks(candidates, &tenants);
        let chosen: Vec<(usize, usize)> =
            choose_rows(&candidates, self.config.max_batch_rows, bound)
                .into_iter()
                .map(|k| ready[k])
                .collect();
        let rows: usize = chosen
            .iter()
            .map(|&(i, g)| self.jobs[i].groups[g].rows)
            .sum();
        let start = Instant::now();
        let result = {
            let policy = self.policy;
            let mut step: Vec<StepRows<'_>> = Vec::with_capacity(chosen.len());
            for (i, job) in self.jobs.iter_mut().enumerate() {
                let steps = job.steps;
                let Some(ctx) = (match &job.work {
                    Work::Prefill { .. } => None,
                    Work::Sample { ctx, .. } | Work::Compare { ctx, .. } => Some(&ctx.ctx),
                    Work::Act { ctx, .. } => ctx.as_ref().map(|c| &c.ctx),
                }) else {
                    continue;
                };
                let guidance = job.guidance.as_ref();
                for (g, group) in job.groups.iter_mut().enumerate() {
                    if chosen.contains(&(i, g)) {
                        step.push(StepRows {
                            ctx,
                            x: &mut group.x,
                            k: group.k,
                            steps,
                            guidance,
                        });
                    }
                }
            }
            guarded(self.stats, || Ok(batch::euler_step(policy, &mut step)?))
        };
        let took = start.elapsed();
        let jobs = &self.jobs;
        self.shares.charge(
            took.as_secs_f64(),
            chosen
                .iter()
                .map(|&(i, g)| (&*jobs[i].tenant, jobs[i].groups[g].rows)),
        );
        for &(i, _) in &chosen {
            self.jobs[i].sample_start.get_or_insert(start);
        }
        if let Err(e) = result {
            // `chosen` is in urgency order: a job with two groups may appear apart, and it
            // fails once.
            let mut failed: Vec<usize> = chosen.iter().map(|&(i, _)| i).collect();
            failed.sort_unstable();
            failed.dedup();
            for i in failed {
                self.jobs[i].fail(self.stats, e.clone());
            }
            return Some((rows, took));
        }
        // Advance the chosen groups; count the wait of the others offered (what waits for
        // its caller's share was not offered: that is not the starvation bound's).
        let mut finished: Vec<(usize, usize)> = Vec::new();
        for &(i, g) in &ready {
            let steps = self.jobs[i].steps;
            let group = &mut self.jobs[i].groups[g];
            if chosen.contains(&(i, g)) {
                if group.kind == RowKind::Deliberation {
                    ewma(
                        &mut self.costs.deliberation_every,
                        (group.waited + 1) as f64,
                    );
                }
                group.waited = 0;
                group.k += 1;
                if group.k >= steps {
                    finished.push((i, g));
                }
            } else {
                group.waited += 1;
            }
        }
        // Highest group index first, so removing one keeps the others' indices.
        finished.sort_by(|a, b| b.cmp(a));
        for (i, g) in finished {
            let group = self.jobs[i].groups.remove(g);
            self.drawn(i, group, start + took);
        }
        Some((rows, took))
    }

    /// A group finished its steps.
    fn drawn(&mut self, i: usize, group: Group, at: Instant) {
        let policy = self.policy;
        let normalized = match group
            .x
            .to_dtype(candle_core::DType::F32)
            .and_then(|x| x.flatten_all())
            .and_then(|x| x.to_vec1::<f32>())
        {
            Ok(padded) => policy.slice_actions(&padded, group.rows),
            Err(e) => return self.jobs[i].fail(self.stats, EngineError::Internal(e.to_string())),
        };
        let job = &mut self.jobs[i];
        if let Some(s) = job.sample_start {
            job.timing.sample_us = micros(at.saturating_duration_since(s));
        }
        let next = match &mut job.work {
            Work::Sample { .. } => {
                return self.sampled(i, normalized);
            }
            Work::Act { machine, .. } => machine.drawn(group.kind, normalized),
            Work::Prefill { .. } | Work::Compare { .. } => return,
        };
        self.act_next(i, next);
    }

    /// A Sample job has its rows: uncertainty and answer.
    fn sampled(&mut self, i: usize, normalized: Vec<f32>) {
        let info = self.policy.info();
        let (h, ad) = (info.horizon, info.action_dim);
        let actions = self.policy.unnormalize_actions(&normalized);
        let job = &mut self.jobs[i];
        let Work::Sample { n, .. } = job.work else {
            return;
        };
        let len = h * ad;
        let uncertainty = if n >= 2 && ad > 0 {
            dtw_distance(&normalized[..len], &normalized[len..2 * len], ad)
        } else {
            0.0
        };
        let timing = job.timing;
        let reply = match std::mem::replace(
            &mut job.work,
            Work::Prefill {
                input: None,
                reply: closed(),
            },
        ) {
            Work::Sample { reply, .. } => reply,
            _ => return,
        };
        self.stats.executed.fetch_add(1, Ordering::Relaxed);
        job.done = true;
        let _ = reply.send(Ok(Sampled {
            normalized,
            actions,
            uncertainty,
            timing,
        }));
    }

    /// Moves an Act on after its machine said `next`.
    fn act_next(&mut self, i: usize, next: Next) {
        match next {
            Next::Wait => {}
            Next::Decide => self.decide(i),
            Next::Critic => {
                self.jobs[i].critic_start.get_or_insert_with(Instant::now);
            }
            Next::Done => self.answer_act(i),
        }
    }

    /// AUTO's uncertainty exceeded the threshold: deliberate, unless nobody waits or the
    /// deliberation cannot finish before the deadline.
    fn decide(&mut self, i: usize) {
        let info = self.policy.info();
        let (h, d) = (info.horizon, info.max_action_dim);
        let device = self.policy.device().clone();
        let costs = self.costs;
        let stats = self.stats;
        let job = &mut self.jobs[i];
        if let Some(deadline) = job.gone_or_late() {
            return job.skip(stats, deadline);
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
            return self.answer_act(i);
        }
        let next = match machine.deliberate() {
            Err(e) => return job.fail(stats, e),
            Ok(Draw { rows: 0, .. }) => machine.nothing_more_to_draw(),
            Ok(Draw { rows, noise, .. }) => match Tensor::from_vec(noise, (rows, h, d), &device) {
                Ok(x) => {
                    job.groups.push(Group {
                        kind: RowKind::Deliberation,
                        x,
                        rows,
                        k: 0,
                        waited: 0,
                    });
                    Next::Wait
                }
                Err(e) => return job.fail(stats, EngineError::Internal(e.to_string())),
            },
        };
        self.act_next(i, next);
    }

    /// Answers a finished Act.
    fn answer_act(&mut self, i: usize) {
        let policy = self.policy;
        let stats = self.stats;
        let job = &mut self.jobs[i];
        if let Some(s) = job.critic_start {
            job.timing.critic_us = micros(s.elapsed()).max(1);
        }
        let timing = job.timing;
        let Work::Act { machine, .. } = &job.work else {
            return;
        };
        let chosen = match machine.answer() {
            Ok(c) => c,
            Err(e) => return job.fail(stats, e),
        };
        let work = std::mem::replace(
            &mut job.work,
            Work::Prefill {
                input: None,
                reply: closed(),
            },
        );
        let Work::Act {
            ctx,
            bytes,
            keep,
            reply,
            ..
        } = work
        else {
            return;
        };
        stats
            .critic_comparisons
            .fetch_add(chosen.deliberation.comparisons as u64, Ordering::Relaxed);
        stats.executed.fetch_add(1, Ordering::Relaxed);
        job.done = true;
        let _ = reply.send(Ok(Acted {
            actions: policy.unnormalize_actions(&chosen.normalized),
            deliberation: chosen.deliberation,
            timing,
            kept: if keep {
                ctx.map(|ctx| Kept { ctx, bytes })
            } else {
                None
            },
        }));
    }

    /// One critic pass over every pending round and Compare. Returns `(pairs, time)`.
    fn critic_stage(&mut self) -> Option<(usize, Duration)> {
        let rounds: Vec<(usize, Round)> = self
            .jobs
            .iter()
            .enumerate()
            .filter(|(_, j)| !j.done && !self.waiting.contains(&j.tenant))
            .filter_map(|(i, j)| j.critic_round().map(|r| (i, r)))
            .collect();
        if rounds.is_empty() {
            return None;
        }
        let start = Instant::now();
        let Some(critic) = self.critic else {
            for (i, _) in rounds {
                self.jobs[i].fail(
                    self.stats,
                    EngineError::FailedPrecondition("no critic is loaded".into()),
                );
            }
            return None;
        };
        // The critic's per-context features, built at most once per context.
        let mut ok = Vec::new();
        for (i, round) in rounds {
            self.jobs[i].critic_start.get_or_insert(start);
            let built = self.jobs[i].context().map(|c| {
                guarded(self.stats, || {
                    c.critic_context(critic, self.policy, self.stats)
                        .map(|_| ())
                })
            });
            match built {
                Some(Ok(())) => ok.push((i, round)),
                Some(Err(e)) => self.jobs[i].fail(self.stats, e),
                None => self.jobs[i].fail(self.stats, EngineError::Internal("no context".into())),
            }
        }
        let pairs: usize = ok.iter().map(|(_, r)| r.pairs).sum();
        let result = {
            let groups: Vec<_> = ok
                .iter()
                .filter_map(|(i, r)| {
                    let cctx = self.jobs[*i].context()?.built_critic_context()?;
                    Some((cctx, r.a.as_slice(), r.b.as_slice(), r.pairs, r.symmetric))
                })
                .collect();
            if groups.len() == ok.len() {
                guarded(self.stats, || Ok(batch::compare(critic, &groups)?))
            } else {
                Err(EngineError::Internal("a critic context is missing".into()))
            }
        };
        let took = start.elapsed();
        let jobs = &self.jobs;
        self.shares.charge(
            took.as_secs_f64(),
            ok.iter().map(|(i, r)| (&*jobs[*i].tenant, r.pairs)),
        );
        match result {
            Err(e) => {
                for (i, _) in ok {
                    self.jobs[i].fail(self.stats, e.clone());
                }
            }
            Ok(probs) => {
                for ((i, round), p) in ok.into_iter().zip(probs) {
                    self.scored(i, round.pairs, p);
                }
            }
        }
        Some((pairs, took))
    }

    /// A job's critic round (or Compare) was scored.
    fn scored(&mut self, i: usize, n: usize, p: Vec<f32>) {
        let job = &mut self.jobs[i];
        match &mut job.work {
            Work::Act { machine, .. } => {
                let next = machine.scored(&p);
                self.act_next(i, next);
            }
            Work::Compare { .. } => {
                self.stats
                    .critic_comparisons
                    .fetch_add(n as u64, Ordering::Relaxed);
                if let Some(s) = job.critic_start {
                    job.timing.critic_us = micros(s.elapsed()).max(1);
                }
                job.timing.queue_us = micros(
                    job.critic_start
                        .unwrap_or_else(Instant::now)
                        .saturating_duration_since(job.enqueued),
                );
                let timing = job.timing;
                let reply = match std::mem::replace(
                    &mut job.work,
                    Work::Prefill {
                        input: None,
                        reply: closed(),
                    },
                ) {
                    Work::Compare { reply, .. } => reply,
                    _ => return,
                };
                self.stats.executed.fetch_add(1, Ordering::Relaxed);
                job.done = true;
                let _ = reply.send(Ok(Compared { p, timing }));
            }
            Work::Prefill { .. } | Work::Sample { .. } => {}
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
