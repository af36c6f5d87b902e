//! The context store: prefilled contexts by unguessable id, with a TTL refreshed on every
//! use and an LRU byte budget.
//!
//! Invariants:
//! - `order` holds exactly one entry per live context, keyed by the tick of its last use.
//!   Because every context has the same TTL and each use refreshes it, the front of `order`
//!   is at once the least recently used context and the first to expire; expiry and LRU
//!   eviction therefore only ever pop from the front.
//! - `bytes` is the sum of the byte sizes of the live contexts and never exceeds `budget`;
//!   `tenants` holds each tenant's sum, which never exceeds `quota`.
//! - Fair sharing: a tenant (the caller's token identity, or its peer address without
//!   auth) past its quota evicts its own least recently used contexts; when the whole
//!   budget is full, the least recently used context of the tenant holding the most bytes
//!   goes. So one caller flooding Prefills only ever evicts its own contexts while the
//!   others stay within their share.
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

/// A context alone is larger than what one tenant may hold.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "a context of {bytes} bytes exceeds the context memory one caller may hold, {budget} bytes \
     (--context-quota-bytes, at most --context-budget-bytes)"
)]
pub struct TooLarge {
    pub bytes: usize,
    pub budget: usize,
}

struct Entry<T> {
    value: Arc<T>,
    owner: Option<Arc<str>>,
    tenant: Arc<str>,
    bytes: usize,
    tick: u64,
    last_used: Instant,
}

/// Live contexts by id. See the module docs for the invariants.
pub struct ContextStore<T> {
    ttl: Duration,
    budget: usize,
    quota: usize,
    entries: HashMap<String, Entry<T>>,
    /// Bytes per tenant with live contexts.
    tenants: HashMap<Arc<str>, usize>,
    order: BTreeMap<u64, String>,
    next_tick: u64,
    bytes: usize,
    evictions: Evictions,
}

impl<T> ContextStore<T> {
    /// An empty store whose contexts live `ttl` after their last use and take at most
    /// `budget` bytes together and `quota` bytes per tenant.
    pub fn new(ttl: Duration, budget: usize, quota: usize) -> Self {
        ContextStore {
            ttl,
            budget,
            quota: quota.min(budget),
            entries: HashMap::new(),
            tenants: HashMap::new(),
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

    /// Stores a context of `bytes` bytes for `tenant` and returns its new id. Evicts the
    /// tenant's own least recently used contexts while it is over its quota, then, while
    /// the budget is full, those of the tenant holding the most; refuses a context larger
    /// than the quota.
    pub fn insert(
        &mut self,
        value: Arc<T>,
        bytes: usize,
        owner: Option<&Arc<str>>,
        tenant: &str,
        now: Instant,
    ) -> Result<String, TooLarge> {
        self.expire(now);
        if bytes > self.quota {
            return Err(TooLarge {
                bytes,
                budget: self.quota,
            });
        }
        while self.tenant_bytes(tenant) + bytes > self.quota {
            if self.evict_lru_of(tenant).is_none() {
                break;
            }
        }
        while self.bytes + bytes > self.budget {
            let Some(largest) = self
                .tenants
                .iter()
                .max_by_key(|(_, b)| **b)
                .map(|(t, _)| Arc::clone(t))
            else {
                break;
            };
            if self.evict_lru_of(&largest).is_none() {
                break;
            }
        }
        let id = loop {
            let id = format!("{:032x}", rand::random::<u128>());
            if !self.entries.contains_key(&id) {
                break id;
            }
        };
        let tick = self.tick();
        self.order.insert(tick, id.clone());
        let tenant_key = self.tenant_key(tenant);
        self.entries.insert(
            id.clone(),
            Entry {
                value,
                owner: owner.cloned(),
                tenant: tenant_key,
                bytes,
                tick,
                last_used: now,
            },
        );
        self.bytes += bytes;
        if let Some(b) = self.tenants.get_mut(tenant) {
            *b += bytes;
        }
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
        self.forget(&entry);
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
        self.forget(&entry);
        Some(entry)
    }

    /// Bytes `tenant` holds.
    pub fn tenant_bytes(&self, tenant: &str) -> usize {
        self.tenants.get(tenant).copied().unwrap_or(0)
    }

    /// The shared key of `tenant` (one allocation per tenant, not per context).
    fn tenant_key(&mut self, tenant: &str) -> Arc<str> {
        match self.tenants.get_key_value(tenant) {
            Some((k, _)) => Arc::clone(k),
            None => {
                let k: Arc<str> = Arc::from(tenant);
                self.tenants.insert(Arc::clone(&k), 0);
                k
            }
        }
    }

    /// Evicts `tenant`'s least recently used context (an `lru` eviction). A scan from the
    /// front of `order`: contexts number in the hundreds at most, and this runs only when
    /// a quota or the budget is full.
    fn evict_lru_of(&mut self, tenant: &str) -> Option<()> {
        let (&tick, _) = self
            .order
            .iter()
            .find(|(_, id)| self.entries.get(*id).is_some_and(|e| &*e.tenant == tenant))?;
        let id = self.order.remove(&tick)?;
        let entry = self.entries.remove(&id)?;
        self.forget(&entry);
        self.evictions.lru += 1;
        Some(())
    }

    /// Takes a removed entry's bytes off the totals.
    fn forget(&mut self, entry: &Entry<T>) {
        self.bytes -= entry.bytes;
        if let Some(b) = self.tenants.get_mut(&entry.tenant) {
            *b -= entry.bytes;
            if *b == 0 {
                self.tenants.remove(&entry.tenant);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TTL: Duration = Duration::from_secs(30);

    fn store(budget: usize) -> ContextStore<u32> {
        ContextStore::new(TTL, budget, budget)
    }

    #[test]
    fn ids_are_128_bit_hex_and_distinct() {
        let mut s = store(1000);
        let now = Instant::now();
        let a = s.insert(Arc::new(1), 1, None, "", now).unwrap();
        let b = s.insert(Arc::new(2), 1, None, "", now).unwrap();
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
        let id = s.insert(Arc::new(1), 10, None, "", now).unwrap();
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
        let a = s.insert(Arc::new(1), 10, None, "", t0).unwrap();
        let b = s.insert(Arc::new(2), 10, None, "", t0).unwrap();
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
        let a = s.insert(Arc::new(1), 10, None, "", now).unwrap();
        let b = s.insert(Arc::new(2), 10, None, "", now).unwrap();
        let c = s.insert(Arc::new(3), 10, None, "", now).unwrap();
        // Touch `a`, so `b` is now the least recently used.
        assert!(s.get(&a, None, now).is_some());
        let d = s.insert(Arc::new(4), 15, None, "", now).unwrap();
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
        let a = s.insert(Arc::new(1), 10, None, "", now).unwrap();
        let err = s.insert(Arc::new(2), 31, None, "", now).unwrap_err();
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
        let id = s.insert(Arc::new(7), 10, None, "", now).unwrap();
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
        let id = s.insert(Arc::new(1), 10, Some(&alice), "", now).unwrap();
        assert!(s.get(&id, Some(&bob), now).is_none());
        assert!(s.get(&id, None, now).is_none());
        assert!(!s.remove(&id, Some(&bob), now));
        assert_eq!(*s.get(&id, Some(&alice), now).unwrap(), 1);
        assert!(s.remove(&id, Some(&alice), now));
        assert_eq!(s.bytes(), 0);
    }

    #[test]
    fn a_tenant_over_its_quota_evicts_only_its_own_contexts() {
        // Budget 100, 40 per tenant: `flood` stores ten contexts of 10 bytes.
        let mut s = ContextStore::new(TTL, 100, 40);
        let now = Instant::now();
        let mine = s.insert(Arc::new(0), 10, None, "robot", now).unwrap();
        let floods: Vec<String> = (0..10)
            .map(|i| s.insert(Arc::new(i), 10, None, "flood", now).unwrap())
            .collect();
        assert_eq!(s.tenant_bytes("flood"), 40);
        assert!(
            s.get(&mine, None, now).is_some(),
            "the other tenant kept its context"
        );
        assert!(floods[..6].iter().all(|id| s.get(id, None, now).is_none()));
        assert!(floods[6..].iter().all(|id| s.get(id, None, now).is_some()));
        assert_eq!(s.evictions().lru, 6);
        // A context larger than the quota is refused, naming the quota.
        let err = s.insert(Arc::new(9), 41, None, "robot", now).unwrap_err();
        assert_eq!(err.budget, 40);
        assert!(err.to_string().contains("--context-quota-bytes"), "{err}");
    }

    #[test]
    fn a_full_budget_evicts_from_the_largest_tenant() {
        // Budget 50, quota 30: a holds 30, b 20; b's next context evicts a's oldest, not
        // its own, although b's are older.
        let mut s = ContextStore::new(TTL, 50, 30);
        let now = Instant::now();
        let b0 = s.insert(Arc::new(0), 10, None, "b", now).unwrap();
        let b1 = s.insert(Arc::new(1), 10, None, "b", now).unwrap();
        let a: Vec<String> = (0..3)
            .map(|i| s.insert(Arc::new(i), 10, None, "a", now).unwrap())
            .collect();
        let b2 = s.insert(Arc::new(2), 10, None, "b", now).unwrap();
        assert!(s.get(&a[0], None, now).is_none());
        for id in [&b0, &b1, &b2, &a[1], &a[2]] {
            assert!(s.get(id, None, now).is_some());
        }
        assert_eq!(
            (s.tenant_bytes("a"), s.tenant_bytes("b"), s.bytes()),
            (20, 30, 50)
        );
    }
}
