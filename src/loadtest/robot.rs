//! One simulated robot: a `Control` stream sending observations at a fixed rate (open
//! loop) or one after each answer (closed loop), reconnecting with jittered exponential
//! backoff when its stream or connection breaks.
//!
//! Invariants:
//! - Every observation put on a stream ends in exactly one of `answered`, `superseded`
//!   (the server's running count on that stream, plus, when a stream breaks or its drain
//!   times out, the unanswered ones older than the two the server could still hold) or
//!   `errors` (an in-band step error, or one of those at most two per broken stream, with
//!   the code it broke with).
//! - Sending stops at the run's end or after `max_steps`; the stream is then half-closed
//!   and drained (the server answers the newest unserved observation and ends the
//!   stream) for at most `drain_timeout`.
//! - A robot never waits past `duration + drain_timeout` plus one connect/open timeout.
//! - With a control loop (`--control-hz`) the robot's [`ActionQueue`] outlives its streams
//!   (a reconnecting robot keeps executing, or starving) and is advanced to the wall clock
//!   before every send and answer and at the robot's end.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use hdrhistogram::Histogram;
use rand::Rng as _;
use tokio::sync::mpsc;
use tokio::time::{Instant, Interval, MissedTickBehavior};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

use super::connect::Target;
use super::queue::{ticks_by, ActionQueue, ControlPlan};
use super::report::{new_histogram, RobotStats};
use super::source::Source;
use crate::proto as pb;
use crate::proto::policy_service_client::PolicyServiceClient;
use crate::telemetry::CODES;

/// What every robot of a run does.
#[derive(Debug, Clone)]
pub struct RobotPlan {
    /// Robots in the run (they start at spread-out observations).
    pub robots: usize,
    /// Time between observations; `None`: closed loop.
    pub period: Option<Duration>,
    pub duration: Duration,
    pub max_steps: Option<u64>,
    pub clutch: pb::Clutch,
    pub seed: u64,
    pub drain_timeout: Duration,
    /// First and largest reconnect delay.
    pub backoff: (Duration, Duration),
    /// Limit for opening a stream on a new connection.
    pub open_timeout: Duration,
    /// The robot's control loop; `None`: the robot only sends and counts.
    pub control: Option<ControlPlan>,
}

/// Counters all robots of a run add to, read by the live table.
pub struct Live {
    pub sent: AtomicU64,
    pub answered: AtomicU64,
    pub superseded: AtomicU64,
    pub errors: AtomicU64,
    pub reconnects: AtomicU64,
    pub deliberated: AtomicU64,
    /// Latencies since the live table last took them.
    pub latency_us: Mutex<Histogram<u64>>,
}

impl Default for Live {
    fn default() -> Self {
        Live {
            sent: AtomicU64::new(0),
            answered: AtomicU64::new(0),
            superseded: AtomicU64::new(0),
            errors: AtomicU64::new(0),
            reconnects: AtomicU64::new(0),
            deliberated: AtomicU64::new(0),
            latency_us: Mutex::new(new_histogram()),
        }
    }
}

impl Live {
    /// Takes the latencies recorded since the last call.
    pub fn take_latency(&self) -> Histogram<u64> {
        let mut h = self
            .latency_us
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        let out = h.clone();
        h.reset();
        out
    }
}

fn code_name(code: i32) -> &'static str {
    usize::try_from(code)
        .ok()
        .and_then(|c| CODES.get(c).copied())
        .unwrap_or("UNKNOWN")
}

/// The seed of robot `robot`'s step `seq` (distinct per robot and step, reproducible).
fn step_seed(seed: u64, robot: usize, seq: u64) -> u64 {
    seed ^ ((robot as u64) << 40) ^ seq
}

/// How a stream ended.
enum End {
    /// Sending is over and the stream was drained.
    Finished,
    /// The stream broke while the robot still had time: reconnect.
    Broken,
}

/// An observation on the wire: its sequence, when it was sent, and the control tick then.
type Pending = VecDeque<(u64, Instant, u64)>;

/// Per-stream accounting.
#[derive(Default)]
struct Segment {
    sent: u64,
    /// Responses (chunks and in-band errors).
    served: u64,
    /// The server's running superseded count on this stream.
    superseded: u64,
}

struct Robot {
    id: usize,
    plan: Arc<RobotPlan>,
    target: Arc<Target>,
    source: Arc<Source>,
    live: Arc<Live>,
    t0: Instant,
    stop_sending: Instant,
    next_seq: u64,
    stats: RobotStats,
    queue: Option<ActionQueue>,
}

/// Runs robot `id` from `t0` until its plan is done; returns its counts.
pub async fn run(
    id: usize,
    plan: Arc<RobotPlan>,
    target: Arc<Target>,
    source: Arc<Source>,
    live: Arc<Live>,
    t0: Instant,
) -> RobotStats {
    let stop_sending = t0 + plan.duration;
    let queue = plan.control.map(|_| ActionQueue::default());
    let mut robot = Robot {
        id,
        plan,
        target,
        source,
        live,
        t0,
        stop_sending,
        next_seq: 0,
        stats: RobotStats::new(id),
        queue,
    };
    robot.run().await;
    robot.stats.elapsed = robot.t0.elapsed();
    robot.advance_queue();
    robot.stats.control = robot.queue.take().map(ActionQueue::into_counts);
    robot.stats
}

impl Robot {
    fn sending_over(&self) -> bool {
        Instant::now() >= self.stop_sending
            || self.plan.max_steps.is_some_and(|m| self.next_seq >= m)
    }

    fn since_start(&self) -> Duration {
        self.t0.elapsed()
    }

    /// Runs the control ticks due by now.
    fn advance_queue(&mut self) {
        if let (Some(q), Some(c)) = (self.queue.as_mut(), self.plan.control) {
            q.advance_to(ticks_by(self.t0.elapsed(), c.period()));
        }
    }

    /// The `rtc` of the next request (`--rtc`): the server's last answer on this stream is
    /// the previous chunk, the server estimates the delay, and `executed_steps` says how
    /// far into that chunk the robot is. (With requests overlapping in open loop the
    /// server's last answer can be newer than the robot's, which the robot cannot know.)
    fn rtc_request(&self) -> Option<pb::Rtc> {
        let control = self.plan.control.filter(|c| c.rtc)?;
        let queue = self.queue.as_ref();
        Some(pb::Rtc {
            prev_chunk: None,
            inference_delay: None,
            executed_steps: queue.map_or(0, ActionQueue::executed_steps),
            // The whole left-over guides (the server clamps to it), not LeRobot's default
            // 10 steps: a simulated robot's delay, seconds on a CPU, is often longer than
            // that, and the switch happens at the delay, where a 10-step horizon no longer
            // pulls (docs/RTC.md).
            execution_horizon: queue.map_or(0, ActionQueue::horizon),
            control_period_s: control.period().as_secs_f32(),
            ..pb::Rtc::default()
        })
    }

    fn stream_error(&mut self, code: &str, message: &str) {
        *self
            .stats
            .stream_errors
            .entry(code.to_string())
            .or_default() += 1;
        self.stats
            .last_error_message
            .insert(code.to_string(), message.to_string());
    }

    async fn run(&mut self) {
        let (first, max) = self.plan.backoff;
        let mut delay = first;
        let mut failed = false;
        while !self.sending_over() {
            if failed {
                // "Equal jitter" (half fixed, half random: [delay/2, delay]), never past the
                // end of sending.
                let jittered = delay.mul_f64(rand::rng().random_range(0.5..=1.0));
                let wake = (Instant::now() + jittered).min(self.stop_sending);
                tokio::time::sleep_until(wake).await;
                delay = (delay * 2).min(max);
                if self.sending_over() {
                    break;
                }
            }
            let client =
                match tokio::time::timeout(self.plan.open_timeout, self.target.connect()).await {
                    Ok(Ok(c)) => c,
                    Ok(Err(status)) => {
                        self.stream_error(code_name(status.code() as i32), status.message());
                        failed = true;
                        continue;
                    }
                    Err(_) => {
                        self.stream_error("DEADLINE_EXCEEDED", "connecting timed out");
                        failed = true;
                        continue;
                    }
                };
            let answered_before = self.stats.answered;
            match self.stream(client, failed).await {
                End::Finished => break,
                End::Broken => {
                    if self.stats.answered > answered_before {
                        delay = first;
                    }
                    failed = true;
                }
            }
        }
    }

    /// One Control stream, from opening it to its end.
    async fn stream(&mut self, mut client: PolicyServiceClient<Channel>, reconnect: bool) -> End {
        let (tx, rx) = mpsc::channel::<pb::ActRequest>(8);
        let call = client.control(self.target.request(ReceiverStream::new(rx)));
        let mut inbound = match tokio::time::timeout(self.plan.open_timeout, call).await {
            Ok(Ok(response)) => response.into_inner(),
            Ok(Err(status)) => {
                self.stream_error(code_name(status.code() as i32), status.message());
                return End::Broken;
            }
            Err(_) => {
                self.stream_error("DEADLINE_EXCEEDED", "opening the stream timed out");
                return End::Broken;
            }
        };
        if reconnect {
            self.stats.reconnects += 1;
            self.live.reconnects.fetch_add(1, Ordering::Relaxed);
        }
        let mut tx = Some(tx);
        let mut seg = Segment::default();
        let mut pending = Pending::new();
        let mut ticker = self.plan.period.map(|p| {
            let mut i = tokio::time::interval(p);
            i.set_missed_tick_behavior(MissedTickBehavior::Skip);
            i
        });
        let closed_loop = ticker.is_none();
        let mut may_send = true;
        let mut drain_until: Option<Instant> = None;
        if self.sending_over() {
            tx = None;
            drain_until = Some(Instant::now() + self.plan.drain_timeout);
        }
        loop {
            let sending = tx.is_some();
            tokio::select! {
                biased;
                msg = inbound.message() => match msg {
                    Ok(Some(resp)) => {
                        self.on_response(resp, &mut pending, &mut seg);
                        may_send = true;
                    }
                    Ok(None) if !sending => {
                        self.close(&seg, "LOST");
                        return End::Finished;
                    }
                    Ok(None) => {
                        // Only shutdown ends a stream, and it says UNAVAILABLE.
                        self.close(&seg, "UNAVAILABLE");
                        self.stream_error("UNAVAILABLE", "the server ended the stream");
                        return End::Broken;
                    }
                    Err(status) => {
                        let code = code_name(status.code() as i32);
                        self.close(&seg, code);
                        self.stream_error(code, status.message());
                        return if sending { End::Broken } else { End::Finished };
                    }
                },
                _ = tick(&mut ticker), if sending && !closed_loop => {
                    self.send(tx.as_ref(), &mut pending, &mut seg).await;
                }
                _ = std::future::ready(()), if sending && closed_loop && may_send => {
                    may_send = false;
                    self.send(tx.as_ref(), &mut pending, &mut seg).await;
                }
                _ = tokio::time::sleep_until(self.stop_sending), if sending => {}
                _ = sleep_until_opt(drain_until), if drain_until.is_some() => {
                    // The server did not answer in time: what is left is lost to the robot.
                    self.close(&seg, "DEADLINE_EXCEEDED");
                    return End::Finished;
                }
            }
            if tx.is_some() && self.sending_over() {
                // Half-close: the server answers the newest unserved one and ends the stream.
                tx = None;
                drain_until = Some(Instant::now() + self.plan.drain_timeout);
            }
        }
    }

    async fn send(
        &mut self,
        tx: Option<&mpsc::Sender<pb::ActRequest>>,
        pending: &mut Pending,
        seg: &mut Segment,
    ) {
        let Some(tx) = tx else { return };
        let seq = self.next_seq;
        self.next_seq += 1;
        self.advance_queue();
        let tick = self.queue.as_ref().map_or(0, ActionQueue::ticks);
        let req = pb::ActRequest {
            observation: Some(self.source.observation(self.id, self.plan.robots, seq)),
            clutch: Some(self.plan.clutch),
            seed: Some(step_seed(self.plan.seed, self.id, seq)),
            noise: None,
            sequence: seq,
            keep_context: false,
            rtc: self.rtc_request(),
        };
        let at = Instant::now();
        // The stream reads eagerly; a send that cannot go out within a second means it is
        // broken, which the receiving side reports.
        if let Ok(Ok(())) = tokio::time::timeout(Duration::from_secs(1), tx.send(req)).await {
            pending.push_back((seq, at, tick));
            seg.sent += 1;
            self.stats.sent += 1;
            self.live.sent.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn on_response(&mut self, resp: pb::ActResponse, pending: &mut Pending, seg: &mut Segment) {
        let mut sent_at = None;
        while let Some(&(s, t, tick)) = pending.front() {
            if s > resp.sequence {
                break;
            }
            pending.pop_front();
            if s == resp.sequence {
                sent_at = Some((t, tick));
                break;
            }
        }
        seg.served += 1;
        let newly = resp.superseded.saturating_sub(seg.superseded);
        seg.superseded = seg.superseded.max(resp.superseded);
        self.stats.superseded += newly;
        self.live.superseded.fetch_add(newly, Ordering::Relaxed);
        if let Some(err) = resp.error {
            let at = self.since_start();
            self.stats.add_errors(code_name(err.code), 1, at);
            self.stats
                .last_error_message
                .insert(code_name(err.code).to_string(), err.message);
            self.live.errors.fetch_add(1, Ordering::Relaxed);
            return;
        }
        self.stats.answered += 1;
        self.live.answered.fetch_add(1, Ordering::Relaxed);
        if let Some(t) = &resp.timing {
            for (sum, us) in self.stats.server_us.iter_mut().zip([
                t.prefill_us,
                t.sample_us,
                t.critic_us,
                t.total_us,
            ]) {
                *sum += us;
            }
        }
        self.execute(&resp, sent_at.map(|(_, tick)| tick));
        if resp.deliberation.is_some_and(|d| d.triggered) {
            self.stats.deliberated += 1;
            self.live.deliberated.fetch_add(1, Ordering::Relaxed);
        }
        if let Some((t, _)) = sent_at {
            let us = t.elapsed().as_micros().clamp(1, u64::MAX as u128) as u64;
            let _ = self.stats.latency_us.record(us);
            let _ = self
                .live
                .latency_us
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .record(us);
        }
    }

    /// Hands an answered chunk to the action queue (sent at control tick `sent_at_tick`).
    fn execute(&mut self, resp: &pb::ActResponse, sent_at_tick: Option<u64>) {
        let Some(chunk) = &resp.chunk else { return };
        self.advance_queue();
        if let Some(q) = self.queue.as_mut() {
            q.answer(chunk, sent_at_tick);
        }
    }

    /// Settles what this stream sent but the server neither answered nor reported
    /// superseded, when the stream ends with `code`. The server holds at most two of them
    /// (the step in flight and the newest one waiting); every older one it had already
    /// dropped for a newer one, so those count as superseded and at most two as errors. A
    /// stream that ended cleanly with observations unaccounted for (`LOST`: a server that
    /// breaks the protocol) counts them all as errors.
    fn close(&mut self, seg: &Segment, code: &str) {
        let unaccounted = seg.sent.saturating_sub(seg.served + seg.superseded);
        let lost = if code == "LOST" {
            unaccounted
        } else {
            unaccounted.min(2)
        };
        let dropped = unaccounted - lost;
        self.stats.superseded += dropped;
        self.live.superseded.fetch_add(dropped, Ordering::Relaxed);
        let at = self.since_start();
        self.stats.add_errors(code, lost, at);
        self.live.errors.fetch_add(lost, Ordering::Relaxed);
    }
}

async fn tick(ticker: &mut Option<Interval>) {
    match ticker {
        Some(t) => {
            t.tick().await;
        }
        None => std::future::pending().await,
    }
}

async fn sleep_until_opt(at: Option<Instant>) {
    match at {
        Some(at) => tokio::time::sleep_until(at).await,
        None => std::future::pending().await,
    }
}
