//! The `Control` stream: one robot session.
//!
//! Data flow: a reader task takes `ActRequest`s off the stream into a one-slot mailbox; the
//! session loop takes the newest one, validates it, runs [`Engine::act`] and sends the
//! response. Only one step of a session is ever in the model queue.
//!
//! Invariants:
//! - Responses leave in request order, each with its request's `sequence`.
//! - An observation that arrives while an older one still waits in the mailbox replaces
//!   it; the dropped one is counted, and `ActResponse.superseded` carries the session's
//!   running total, so latency never builds up behind a fast sender.
//! - A failed step (bad input, full queue, ...) is answered in-band (`ActResponse.error`
//!   with the status code and message) and the session goes on; only shutdown ends the
//!   stream with a status (UNAVAILABLE, so the robot reconnects elsewhere).
//! - When the client goes away, the step in flight is abandoned at once (its worker job is
//!   skipped or stopped after the prefill) and every context the session kept is released.
//! - On shutdown the step in flight is finished and sent, then the stream ends.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Instant;

use tokio::sync::{mpsc, watch, Notify};
use tonic::{Status, Streaming};
use tracing::Instrument;

use super::{convert, pb, validate};
use crate::engine::{Caller, ChunkInput, ContextId, Engine, RtcStream};
use crate::telemetry::Metrics;

/// Kept contexts a session holds at most; older ones are released as new ones come.
pub const KEPT_PER_SESSION: usize = 2;

/// What the reader hands the session loop.
#[derive(Default)]
struct Mailbox {
    newest: Option<pb::ActRequest>,
    superseded: u64,
    /// The client closed its side (`Ok`) or the stream broke (`Err`).
    ended: Option<Result<(), Status>>,
}

struct Shared {
    mailbox: Mutex<Mailbox>,
    arrived: Notify,
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, Mailbox> {
        self.mailbox.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The newest unserved request with the superseded total, or `None` once the client's
    /// side has ended and nothing is left.
    async fn next(&self) -> Option<(pb::ActRequest, u64)> {
        loop {
            {
                let mut m = self.lock();
                if let Some(req) = m.newest.take() {
                    return Some((req, m.superseded));
                }
                if m.ended.is_some() {
                    return None;
                }
            }
            // `notify_one` leaves a permit when nobody waits, so no wake-up is lost.
            self.arrived.notified().await;
        }
    }
}

/// Aborts the task when dropped.
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Runs one session until the client ends it, goes away, or the server shuts down.
/// `out` is the response stream's sender.
pub async fn run(
    engine: Engine,
    caller: Caller,
    inbound: Streaming<pb::ActRequest>,
    out: mpsc::Sender<Result<pb::ActResponse, Status>>,
    mut shutting_down: watch::Receiver<bool>,
    hooks: Hooks,
) {
    let shared = Arc::new(Shared {
        mailbox: Mutex::new(Mailbox::default()),
        arrived: Notify::new(),
    });
    let _session = hooks.metrics.session_opened();
    let _reader = AbortOnDrop(tokio::spawn(read(
        inbound,
        Arc::clone(&shared),
        hooks.clone(),
    )));
    let mut kept: VecDeque<ContextId> = VecDeque::new();
    // The last answer and recent step latencies, for `rtc` left to the stream.
    let mut rtc = RtcStream::default();
    loop {
        let next = tokio::select! {
            biased;
            () = crate::shutdown::begun(&mut shutting_down) => {
                let _ = out
                    .send(Err(Status::unavailable(
                        "the server is shutting down; reconnect to another replica",
                    )))
                    .await;
                break;
            }
            () = out.closed() => break,
            next = shared.next() => next,
        };
        let Some((req, superseded)) = next else {
            break;
        };
        let sequence = req.sequence;
        let step_span = tracing::debug_span!(
            "step",
            sequence,
            mode = tracing::field::Empty,
            deliberated = tracing::field::Empty
        );
        let started = Instant::now();
        let step = async {
            let v = validate::act(req, &engine, Some(&rtc))?;
            step_span.record("mode", v.request.clutch().mode.as_str());
            let mut out = engine.act(v.request, &caller).await?;
            step_span.record("deliberated", out.deliberation.triggered);
            if v.unguided.is_some() {
                out.rtc = v.unguided;
            }
            Ok::<_, Status>(out)
        }
        .instrument(step_span.clone());
        let result = tokio::select! {
            r = step => r,
            // The client left: dropping the step abandons its worker job.
            _ = out.closed() => break,
        };
        let response = match result {
            Ok(acted) => {
                let c = &acted.chunk;
                let chunk = ChunkInput {
                    horizon: c.horizon,
                    action_dim: c.action_dim,
                    values: c.chunk(0).to_vec(),
                };
                rtc.answered(chunk, started.elapsed());
                if let Some(id) = acted.context_id.clone() {
                    kept.push_back(id);
                    while kept.len() > KEPT_PER_SESSION {
                        if let Some(old) = kept.pop_front() {
                            let _ = engine.release(&old, &caller).await;
                        }
                    }
                }
                convert::act_response(acted, sequence, superseded)
            }
            Err(status) if status.code() == tonic::Code::Unavailable => {
                let _ = out.send(Err(status)).await;
                break;
            }
            Err(status) => convert::act_error(&status, sequence, superseded),
        };
        if out.send(Ok(response)).await.is_err() {
            break;
        }
        hooks.responded();
    }
    for id in kept {
        // Already expired or evicted ones are simply gone.
        let _ = engine.release(&id, &caller).await;
    }
}

/// Reads the client's requests into the mailbox until its side ends.
async fn read(mut inbound: Streaming<pb::ActRequest>, shared: Arc<Shared>, hooks: Hooks) {
    let ended = loop {
        match inbound.message().await {
            Ok(Some(req)) => {
                let replaced = {
                    let mut m = shared.lock();
                    let replaced = m.newest.replace(req).is_some();
                    m.superseded += u64::from(replaced);
                    replaced
                };
                if replaced {
                    hooks.superseded();
                }
                shared.arrived.notify_one();
            }
            Ok(None) => break Ok(()),
            Err(status) => break Err(status),
        }
    };
    shared.lock().ended = Some(ended);
    shared.arrived.notify_one();
}

/// What a session reports as it goes: its metrics, and the open-sessions gauge held for
/// the session's lifetime.
#[derive(Clone)]
pub struct Hooks {
    metrics: Arc<Metrics>,
    last_response: Arc<Mutex<Option<Instant>>>,
}

impl Hooks {
    pub fn new(metrics: Arc<Metrics>) -> Self {
        Hooks {
            metrics,
            last_response: Arc::new(Mutex::new(None)),
        }
    }

    /// Records the time since the previous response of this session.
    fn responded(&self) {
        let now = Instant::now();
        let mut last = self
            .last_response
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        if let Some(prev) = last.replace(now) {
            self.metrics.control_interval(now - prev);
        }
    }

    fn superseded(&self) {
        self.metrics.superseded(1);
    }
}
