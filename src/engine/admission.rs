//! Admission: what the requests in flight may hold, counted when a request arrives, before
//! any of it is decoded or queued (`docs/API.md#memory-per-request`).
//!
//! Invariants:
//! - At most `max_requests` requests are in flight and together they hold at most
//!   `max_bytes` (their observations as received plus the model input they become); one
//!   caller (its tenant: token identity, else peer address) at most `per_caller` of the
//!   requests and the same fraction of the bytes, so one flooding client cannot take every
//!   place from the robots beside it.
//! - Past a limit the request is refused at once (`ResourceExhausted`, naming the limit
//!   and its flag); nothing waits for a place.
//! - A place is held by an [`Admitted`] guard for the whole call and freed when it drops,
//!   whatever way the call ends.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, PoisonError};

use super::error::EngineError;

/// The admission limits (`serve --max-in-flight --max-in-flight-bytes
/// --max-in-flight-per-caller`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AdmissionLimits {
    /// Requests in flight at once, every front end together.
    pub max_requests: usize,
    /// Bytes they may hold together.
    pub max_bytes: usize,
    /// Requests one caller may have in flight; its byte share is the same fraction of
    /// `max_bytes`.
    pub per_caller: usize,
}

impl Default for AdmissionLimits {
    fn default() -> Self {
        AdmissionLimits {
            max_requests: 64,
            max_bytes: 96 << 20,
            per_caller: 32,
        }
    }
}

impl AdmissionLimits {
    fn per_caller_bytes(&self) -> usize {
        let share = self.per_caller.min(self.max_requests) as f64 / self.max_requests as f64;
        (self.max_bytes as f64 * share) as usize
    }
}

#[derive(Debug, Default, Clone, Copy)]
struct Held {
    requests: usize,
    bytes: usize,
}

#[derive(Debug, Default)]
struct State {
    total: Held,
    callers: HashMap<String, Held>,
}

/// The engine's admission counter; shared by every call through `Arc`.
#[derive(Debug)]
pub(crate) struct Admission {
    limits: AdmissionLimits,
    state: Mutex<State>,
}

/// One admitted request's place; freed on drop.
#[derive(Debug)]
pub(crate) struct Admitted {
    admission: Arc<Admission>,
    tenant: String,
    bytes: usize,
}

impl Admission {
    pub(crate) fn new(limits: AdmissionLimits) -> Arc<Self> {
        Arc::new(Admission {
            limits: AdmissionLimits {
                max_requests: limits.max_requests.max(1),
                max_bytes: limits.max_bytes.max(1),
                per_caller: limits.per_caller.max(1),
            },
            state: Mutex::new(State::default()),
        })
    }

    fn state(&self) -> std::sync::MutexGuard<'_, State> {
        // Each critical section is a few integer updates: never half done.
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// A place for a request of `tenant` that will hold `bytes`, or the limit it is past.
    pub(crate) fn admit(
        self: &Arc<Self>,
        tenant: &str,
        bytes: usize,
    ) -> Result<Admitted, EngineError> {
        let l = self.limits;
        let mut s = self.state();
        let mine = s.callers.get(tenant).copied().unwrap_or_default();
        let refuse = |what: String| {
            Err(EngineError::ResourceExhausted(format!(
                "{what}; retry later or add replicas"
            )))
        };
        if s.total.requests >= l.max_requests {
            return refuse(format!(
                "the server has {} requests in flight, its limit (--max-in-flight)",
                s.total.requests
            ));
        }
        if mine.requests >= l.per_caller {
            return refuse(format!(
                "this caller has {} requests in flight, its share \
                 (--max-in-flight-per-caller)",
                mine.requests
            ));
        }
        if mine.bytes + bytes > l.per_caller_bytes() {
            return refuse(format!(
                "this request needs {bytes} bytes in flight and this caller holds {}, over its \
                 share of {} bytes (--max-in-flight-bytes x --max-in-flight-per-caller / \
                 --max-in-flight)",
                mine.bytes,
                l.per_caller_bytes()
            ));
        }
        if s.total.bytes + bytes > l.max_bytes {
            return refuse(format!(
                "this request needs {bytes} bytes in flight and the requests in flight hold \
                 {}, over the limit of {} bytes (--max-in-flight-bytes)",
                s.total.bytes, l.max_bytes
            ));
        }
        s.total.requests += 1;
        s.total.bytes += bytes;
        let entry = s.callers.entry(tenant.to_owned()).or_default();
        entry.requests += 1;
        entry.bytes += bytes;
        Ok(Admitted {
            admission: Arc::clone(self),
            tenant: tenant.to_owned(),
            bytes,
        })
    }

    /// Requests in flight now.
    pub(crate) fn requests(&self) -> usize {
        self.state().total.requests
    }

    /// Bytes they hold now.
    #[cfg(test)]
    fn bytes(&self) -> usize {
        self.state().total.bytes
    }
}

impl Drop for Admitted {
    fn drop(&mut self) {
        let mut s = self.admission.state();
        s.total.requests -= 1;
        s.total.bytes -= self.bytes;
        if let Some(c) = s.callers.get_mut(&self.tenant) {
            c.requests -= 1;
            c.bytes -= self.bytes;
            if c.requests == 0 {
                s.callers.remove(&self.tenant);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> AdmissionLimits {
        AdmissionLimits {
            max_requests: 4,
            max_bytes: 400,
            per_caller: 2,
        }
    }

    fn refused(r: Result<Admitted, EngineError>, flag: &str) {
        match r {
            Err(EngineError::ResourceExhausted(m)) => assert!(m.contains(flag), "{m}"),
            other => panic!("expected ResourceExhausted naming {flag}, got {other:?}"),
        }
    }

    #[test]
    fn one_caller_gets_its_share_and_the_others_still_get_in() {
        let a = Admission::new(limits());
        let flood: Vec<_> = (0..2)
            .map(|_| a.admit("ip:10.0.0.9", 10).unwrap())
            .collect();
        refused(a.admit("ip:10.0.0.9", 10), "--max-in-flight-per-caller");
        let robot = a.admit("ip:10.0.0.1", 10).expect("another caller gets in");
        let other = a.admit("ip:10.0.0.2", 10).expect("and another");
        refused(a.admit("ip:10.0.0.3", 10), "--max-in-flight)");
        assert_eq!((a.requests(), a.bytes()), (4, 40));
        drop((robot, other));
        drop(flood);
        assert_eq!((a.requests(), a.bytes()), (0, 0));
        a.admit("ip:10.0.0.9", 10)
            .expect("places are freed on drop");
    }

    #[test]
    fn bytes_are_bounded_per_caller_and_in_total() {
        let a = Admission::new(limits());
        // A caller's share is 2/4 of 400 bytes.
        let big = a.admit("x", 150).unwrap();
        refused(a.admit("x", 51), "--max-in-flight-bytes x");
        let _y = a.admit("y", 200).unwrap();
        refused(
            a.admit("z", 51),
            "over the limit of 400 bytes (--max-in-flight-bytes)",
        );
        drop(big);
        a.admit("z", 51).expect("freed bytes admit again");
    }
}
