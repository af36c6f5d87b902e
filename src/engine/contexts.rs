//! The context store: prefilled contexts by unguessable id, with a TTL refreshed on every
//! use and an LRU byte budget.
//!
//! Invariants:
//! - `order` holds exactly one entry per live context, keyed by the tick of its last use.
//!   Because every context has the same TTL and each use refreshes it, the front of `order`
//!   is at once the least recently used context and the first to expire; expiry and LRU
//!   eviction therefore only ever pop from the front.
//! - `bytes` is the sum of the byte sizes of the live contexts and never exceeds `budget`.
//! - A context past its TTL is never handed out: every operation first expires the front.
//! - Ids are 128 random bits from the thread-local CSPRNG, as 32 lowercase hex digits.
//! - A context stored with an owner (the caller's identity when auth is on) is found only
//!   by that owner; to anyone else it does not exist (the same NOT_FOUND as an unknown id).
//!
//! Locking: the engine keeps the store behind one `std::sync::Mutex` rather than inside
//! the model worker thread. That way Release, an unknown id (NOT_FOUND) and the TTL are
//! answered at once instead of waiting behind model jobs in the queue, and a full queue
//! never refuses a Release. Every critical section is a few map operations; the model never
//! runs under the lock, and values are `Arc`s, so a sample in flight keeps its context
//! alive even if the store drops it meanwhile.
//!
//! The store is generic over the value so it is tested without a model.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Why a context left the store (a metric label later).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Evictions {
    /// Not used for longer than the TTL.
    pub expired: u64,
    /// Dropped to make room under the byte budget.
    pub lru: u64,
    /// Freed by an explicit Release.
    pub released: u64,
}

/// A context alone is larger than the whole byte budget.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("a context of {bytes} bytes exceeds the context memory budget of {budget} bytes")]
pub struct TooLarge {
    pub bytes: usize,
    pub budget: usize,
}

struct Entry<T> {
    value: Arc<T>,
    owner: Option<Arc<str>>,
    bytes: usize,
    tick: u64,
    last_used: Instant,
}

/// Live contexts by id. See the module docs for the invariants.
pub struct ContextStore<T> {
    ttl: Duration,
    budget: usize,
    entries: HashMap<String, Entry<T>>,
    order: BTreeMap<u64, String>,
    next_tick: u64,
    bytes: usize,
    evictions: Evictions,
}

impl<T> ContextStore<T> {
    /// An empty store whose contexts live `ttl` after their last use and take at most
    /// `budget` bytes together.
    pub fn new(ttl: Duration, budget: usize) -> Self {
        ContextStore {
            ttl,
            budget,
            entries: HashMap::new(),
            order: BTreeMap::new(),
            next_tick: 0,
            bytes: 0,
            evictions: Evictions::default(),
        }
    }

    /// The time a context lives after its last use.
    pub fn ttl(&self) -> Duration {
        self.ttl
    }

    /// Stores a context of `bytes` bytes and returns its new id. Evicts least recently used
    /// contexts until it fits; refuses one larger than the whole budget.
    pub fn insert(
        &mut self,
        value: Arc<T>,
        bytes: usize,
        owner: Option<&Arc<str>>,
        now: Instant,
    ) -> Result<String, TooLarge> {
        self.expire(now);
        if bytes > self.budget {
            return Err(TooLarge {
                bytes,
                budget: self.budget,
            });
        }
        while self.bytes + bytes > self.budget {
            if self.pop_front().is_none() {
                break;
            }
            self.evictions.lru += 1;
        }
        let id = loop {
            let id = format!("{:032x}", rand::random::<u128>());
            if !self.entries.contains_key(&id) {
                break id;
            }
        };
        let tick = self.tick();
        self.order.insert(tick, id.clone());
        self.entries.insert(
            id.clone(),
            Entry {
                value,
                owner: owner.cloned(),
                bytes,
                tick,
                last_used: now,
            },
        );
        self.bytes += bytes;
        Ok(id)
    }

    /// The context with this id, refreshing its TTL and LRU position; `None` when unknown,
    /// expired, released or stored by another owner.
    pub fn get(&mut self, id: &str, owner: Option<&Arc<str>>, now: Instant) -> Option<Arc<T>> {
        self.expire(now);
        let tick = self.tick();
        let entry = self
            .entries
            .get_mut(id)
            .filter(|e| e.owner.as_ref() == owner)?;
        self.order.remove(&entry.tick);
        self.order.insert(tick, id.to_owned());
        entry.tick = tick;
        entry.last_used = now;
        Some(Arc::clone(&entry.value))
    }

    /// Frees the context now; `false` when it was unknown, already gone or another
    /// owner's.
    pub fn remove(&mut self, id: &str, owner: Option<&Arc<str>>, now: Instant) -> bool {
        self.expire(now);
        if self
            .entries
            .get(id)
            .is_none_or(|e| e.owner.as_ref() != owner)
        {
            return false;
        }
        let Some(entry) = self.entries.remove(id) else {
            return false;
        };
        self.order.remove(&entry.tick);
        self.bytes -= entry.bytes;
        self.evictions.released += 1;
        true
    }

    /// Drops every context unused for at least the TTL; returns how many.
    pub fn expire(&mut self, now: Instant) -> usize {
        let mut n = 0;
        while let Some((_, id)) = self.order.first_key_value() {
            let expired = self
                .entries
                .get(id)
                .is_none_or(|e| now.saturating_duration_since(e.last_used) >= self.ttl);
            if !expired {
                break;
            }
            self.pop_front();
            n += 1;
        }
        self.evictions.expired += n as u64;
        n
    }

    /// Number of live contexts.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether no context is live.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Bytes held by the live contexts.
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    /// The byte budget.
    pub fn budget(&self) -> usize {
        self.budget
    }

    /// Contexts dropped so far, by reason.
    pub fn evictions(&self) -> Evictions {
        self.evictions
    }

    fn tick(&mut self) -> u64 {
        self.next_tick += 1;
        self.next_tick
    }

    /// Removes the least recently used context.
    fn pop_front(&mut self) -> Option<Entry<T>> {
        let (_, id) = self.order.pop_first()?;
        let entry = self.entries.remove(&id)?;
        self.bytes -= entry.bytes;
        Some(entry)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TTL: Duration = Duration::from_secs(30);

    fn store(budget: usize) -> ContextStore<u32> {
        ContextStore::new(TTL, budget)
    }

    #[test]
    fn ids_are_128_bit_hex_and_distinct() {
        let mut s = store(1000);
        let now = Instant::now();
        let a = s.insert(Arc::new(1), 1, None, now).unwrap();
        let b = s.insert(Arc::new(2), 1, None, now).unwrap();
        assert_eq!(a.len(), 32);
        assert!(a
            .chars()
            .all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase()));
        assert_ne!(a, b);
        assert_eq!(*s.get(&a, None, now).unwrap(), 1);
        assert_eq!(*s.get(&b, None, now).unwrap(), 2);
    }

    #[test]
    fn unknown_and_released_ids_are_not_found() {
        let mut s = store(1000);
        let now = Instant::now();
        assert!(s
            .get("00000000000000000000000000000000", None, now)
            .is_none());
        let id = s.insert(Arc::new(1), 10, None, now).unwrap();
        assert!(s.remove(&id, None, now));
        assert!(!s.remove(&id, None, now));
        assert!(s.get(&id, None, now).is_none());
        assert_eq!(s.bytes(), 0);
        assert_eq!(s.evictions().released, 1);
    }

    #[test]
    fn ttl_expires_and_use_refreshes() {
        let mut s = store(1000);
        let t0 = Instant::now();
        let a = s.insert(Arc::new(1), 10, None, t0).unwrap();
        let b = s.insert(Arc::new(2), 10, None, t0).unwrap();
        // Using `a` at 20 s keeps it alive until 50 s; `b` expires at 30 s.
        assert!(s.get(&a, None, t0 + Duration::from_secs(20)).is_some());
        assert!(s.get(&b, None, t0 + Duration::from_secs(30)).is_none());
        assert_eq!(s.len(), 1);
        assert_eq!(s.bytes(), 10);
        assert!(s.get(&a, None, t0 + Duration::from_secs(49)).is_some());
        assert!(s.get(&a, None, t0 + Duration::from_secs(78)).is_some());
        assert!(s.get(&a, None, t0 + Duration::from_secs(108)).is_none());
        assert!(s.is_empty());
        assert_eq!(s.bytes(), 0);
        assert_eq!(s.evictions().expired, 2);
    }

    #[test]
    fn budget_evicts_least_recently_used() {
        let mut s = store(30);
        let now = Instant::now();
        let a = s.insert(Arc::new(1), 10, None, now).unwrap();
        let b = s.insert(Arc::new(2), 10, None, now).unwrap();
        let c = s.insert(Arc::new(3), 10, None, now).unwrap();
        // Touch `a`, so `b` is now the least recently used.
        assert!(s.get(&a, None, now).is_some());
        let d = s.insert(Arc::new(4), 15, None, now).unwrap();
        assert!(s.get(&b, None, now).is_none());
        assert!(s.get(&c, None, now).is_none());
        assert!(s.get(&a, None, now).is_some());
        assert!(s.get(&d, None, now).is_some());
        assert_eq!(s.bytes(), 25);
        assert_eq!(s.evictions().lru, 2);
        assert!(s.bytes() <= s.budget());
    }

    #[test]
    fn a_context_larger_than_the_budget_is_refused() {
        let mut s = store(30);
        let now = Instant::now();
        let a = s.insert(Arc::new(1), 10, None, now).unwrap();
        let err = s.insert(Arc::new(2), 31, None, now).unwrap_err();
        assert_eq!(
            err,
            TooLarge {
                bytes: 31,
                budget: 30
            }
        );
        // Nothing was evicted for a context that could never fit.
        assert!(s.get(&a, None, now).is_some());
    }

    #[test]
    fn values_in_use_outlive_their_entry() {
        let mut s = store(10);
        let now = Instant::now();
        let id = s.insert(Arc::new(7), 10, None, now).unwrap();
        let held = s.get(&id, None, now).unwrap();
        assert!(s.remove(&id, None, now));
        assert_eq!(*held, 7);
    }

    #[test]
    fn another_owner_sees_nothing() {
        let mut s = store(100);
        let now = Instant::now();
        let alice: Arc<str> = Arc::from("alice");
        let bob: Arc<str> = Arc::from("bob");
        let id = s.insert(Arc::new(1), 10, Some(&alice), now).unwrap();
        assert!(s.get(&id, Some(&bob), now).is_none());
        assert!(s.get(&id, None, now).is_none());
        assert!(!s.remove(&id, Some(&bob), now));
        assert_eq!(*s.get(&id, Some(&alice), now).unwrap(), 1);
        assert!(s.remove(&id, Some(&alice), now));
        assert_eq!(s.bytes(), 0);
    }
}
