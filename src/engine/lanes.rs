//! The decode lanes: where an admitted observation is decoded, resized, normalized and
//! tokenized, off the model thread and off the async workers, in bounded numbers
//! (`docs/API.md#memory-per-request`, step 3).
//!
//! Invariants:
//! - Small observations (at most [`SMALL_PIXELS`] decoded pixels, what robots' cameras
//!   send) have their own [`SMALL_PERMITS`] permits on tokio's blocking pool, so they never
//!   queue behind the decodes of large images; large ones decode one at a time per core
//!   left to the model thread (at least one, at most 4), each on a thread of its own at the
//!   lowest CPU priority ([`spawn`]), so a flood of large images takes what the model
//!   leaves of the cores instead of slowing every robot's step.
//! - One caller (its tenant: token identity, else peer address) decodes at most
//!   [`per_caller`] observations at once, whichever lane: a client with many requests in
//!   flight does not start a decode on every core beside the model's threads at once.
//! - A [`Turn`] holds both permits, the caller's and the lane's; the decoding task owns it,
//!   so a deadline that answers the caller mid-decode frees nothing until the decode ends:
//!   no more decodes run than permits, and each permit may hold a whole decoded image of its
//!   lane (the decode term of the memory bound).

use std::collections::HashMap;
use std::sync::{Arc, Mutex, PoisonError, Weak};

use tokio::sync::{AcquireError, OwnedSemaphorePermit, Semaphore};

/// Decoded pixels of an observation on the small lane: two 640x400 cameras, or one 724x724.
pub(crate) const SMALL_PIXELS: u64 = 1 << 19;

/// Permits of the small lane (each holds at most [`SMALL_PIXELS`] decoded).
const SMALL_PERMITS: usize = 8;

/// Decodes one caller may run at once: one per 4 cores (at least 1, at most 4). Why one
/// on 2 cores: a decode at the model's priority is one more runnable thread beside the
/// model's two, and a client that opens 32 calls at once started 8 (every small permit),
/// so for a few tens of ms the model ran on a fifth of the cores (a per-iteration trace:
/// the flood's prefills took 50-80 ms instead of 12-16 then). Measured with
/// `tests/abuse.rs`'s stream flood (2000 calls on one connection, 10 s, 2 cores,
/// interleaved), the robot's p99 against its baseline: with the small lane cut to one
/// permit as a stand-in, 4.36 / 3.85 / 3.62 / 3.90x -> 2.93 / 3.07 / 2.87 / 2.84x; this
/// rule, six pairs in two sittings, 3.65 / 2.98 / 3.81 / 4.23 / 3.78 / 3.68x (median 3.7)
/// -> 2.50 / 3.36 / 3.23 / 3.17 / 3.40 / 4.50x (median 3.3). The loadtest's fleet (one
/// caller to the server: every robot on 127.0.0.1) was unchanged within the noise.
fn per_caller() -> usize {
    (cores() / 4).clamp(1, 4)
}

fn cores() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get())
}

/// Where observations are decoded; one per engine.
pub(crate) struct Lanes {
    small: Arc<Semaphore>,
    large: Arc<Semaphore>,
    per_caller: usize,
    /// Each caller's decode permits, by tenant, while somebody holds or waits for them
    /// (the entries nobody holds are dropped when a new caller comes).
    callers: Mutex<HashMap<String, Weak<Semaphore>>>,
}

/// One decode's permits, its caller's and its lane's; freed on drop.
pub(crate) struct Turn {
    _caller: OwnedSemaphorePermit,
    _lane: OwnedSemaphorePermit,
}

impl Lanes {
    pub(crate) fn new() -> Self {
        Self::with(SMALL_PERMITS, (cores() - 1).clamp(1, 4), per_caller())
    }

    fn with(small: usize, large: usize, per_caller: usize) -> Self {
        Lanes {
            small: Arc::new(Semaphore::new(small)),
            large: Arc::new(Semaphore::new(large)),
            per_caller,
            callers: Mutex::new(HashMap::new()),
        }
    }

    /// Waits for a decode turn of `tenant` in the small or the `large` lane
    /// ([`is_large`]): first the caller's permit, then the lane's (both first come, first
    /// served), so a caller waiting on itself holds no lane permit.
    pub(crate) async fn turn(&self, tenant: &str, large: bool) -> Result<Turn, AcquireError> {
        let mine = self.caller(tenant).acquire_owned().await?;
        let lane = if large { &self.large } else { &self.small };
        Ok(Turn {
            _caller: mine,
            _lane: Arc::clone(lane).acquire_owned().await?,
        })
    }

    fn caller(&self, tenant: &str) -> Arc<Semaphore> {
        // Each critical section is a lookup or an insert: never half done.
        let mut callers = self.callers.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(s) = callers.get(tenant).and_then(Weak::upgrade) {
            return s;
        }
        callers.retain(|_, s| s.strong_count() > 0);
        let s = Arc::new(Semaphore::new(self.per_caller));
        callers.insert(tenant.to_owned(), Arc::downgrade(&s));
        s
    }
}

/// Whether an observation of `pixels` decoded pixels takes the large lane.
pub(crate) fn is_large(pixels: u64) -> bool {
    pixels > SMALL_PIXELS
}

/// Starts `work` in its lane: a small observation's on tokio's blocking pool, a large one's
/// on a new thread at nice 19. A thread of its own because an unprivileged thread cannot
/// take its priority back (tokio's pool reuses threads); the large lane's permits bound how
/// many run. Measured with `tests/abuse.rs` (10 s per attack, 2 cores): the robot's p99
/// under the 4096x2047 JPEG / PNG floods went from 4.2-5.0x / 10.4x its baseline (decodes
/// at the model's priority) to 2.0-3.3x / 2.6-3.7x (five runs, alone and in the full
/// sequence).
pub(crate) fn spawn(large: bool, work: impl FnOnce() + Send + 'static) -> std::io::Result<()> {
    if !large {
        drop(tokio::task::spawn_blocking(work));
        return Ok(());
    }
    std::thread::Builder::new()
        .name("vla-attc-decode".into())
        .spawn(move || {
            lowest_priority();
            work();
        })
        .map(drop)
}

/// Lowers the calling thread's CPU priority to nice 19 (Linux: per thread; elsewhere
/// nothing). Failure leaves the priority as it was.
fn lowest_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: gettid and setpriority take no pointers; PRIO_PROCESS with a thread id sets
    // that thread's nice value only (Linux).
    unsafe {
        let tid = libc::gettid();
        libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, 19);
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    /// Whether a turn comes within 50 ms (a turn free now comes at once).
    async fn comes(lanes: &Lanes, tenant: &str, large: bool) -> Option<Turn> {
        tokio::time::timeout(Duration::from_millis(50), lanes.turn(tenant, large))
            .await
            .ok()
            .map(|t| t.expect("lanes are never closed"))
    }

    #[tokio::test]
    async fn a_caller_decodes_one_at_a_time_beside_the_others() {
        let lanes = Lanes::with(8, 1, 1);
        let flood = comes(&lanes, "ip:10.0.0.1", false)
            .await
            .expect("first turn");
        assert!(
            comes(&lanes, "ip:10.0.0.1", false).await.is_none(),
            "the flood's second decode waits for its first"
        );
        assert!(
            comes(&lanes, "ip:10.0.0.2", false).await.is_some(),
            "another caller's does not"
        );
        drop(flood);
        assert!(comes(&lanes, "ip:10.0.0.1", false).await.is_some());
    }

    #[tokio::test]
    async fn a_caller_waiting_on_itself_holds_no_lane_permit() {
        let lanes = Lanes::with(1, 1, 2);
        let a = comes(&lanes, "a", true).await.expect("the large permit");
        assert!(comes(&lanes, "b", true).await.is_none(), "the lane is full");
        drop(a);
        let lanes = Lanes::with(1, 1, 1);
        let _a = comes(&lanes, "a", false).await.expect("a's turn");
        // a's second waits on a's own permit, not on the lane's: b's large decode goes.
        let waiting = lanes.turn("a", true);
        tokio::pin!(waiting);
        assert!(
            tokio::time::timeout(Duration::from_millis(20), &mut waiting)
                .await
                .is_err()
        );
        assert!(comes(&lanes, "b", true).await.is_some());
    }

    #[tokio::test]
    async fn callers_gone_leave_no_entry() {
        let lanes = Lanes::with(8, 1, 1);
        for k in 0..100 {
            drop(comes(&lanes, &format!("ip:10.0.0.{k}"), false).await);
        }
        let callers = lanes.callers.lock().unwrap();
        assert_eq!(
            callers.len(),
            1,
            "only the last caller's entry, and it is unused"
        );
        assert!(callers.values().all(|s| s.strong_count() == 0));
    }
}
