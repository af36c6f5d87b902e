//! Fair shares of the model between callers: the scheduler's rule across tenants (a
//! tenant is a caller's token identity, else its address: `Caller::tenant`).
//!
//! Each tenant with requests in the scheduler has a count of the model seconds its work
//! used (the virtual runtime of Linux's CFS): every stage's time is charged to the tenants
//! of the work it ran, split by size (prefix tokens, rows, pairs). A tenant that joins
//! (no request in the scheduler before) starts at the least count of those present (the
//! highest such count seen when nobody is), so time spent away is not credit; one away for
//! less than [`KEEP_AWAY`] keeps its count. In an iteration, the work of a tenant more than
//! a slack ahead of the least-served tenant present waits, and the others add only what
//! keeps them within the slack of the least-served other tenant ([`Shares::headroom`]).
//!
//! Why: on CPU a batch costs what its parts cost, so a client with 32 requests in flight
//! whose prefills and rows ride along in every iteration makes a robot's step (one
//! prefill, then one Euler step per iteration) take 10-20x its time alone (`tests/abuse.rs`,
//! the stream flood). With shares, the flood gets the model in turns with the robot, and
//! tenants within the slack of each other (a fleet of robots in the same mode) batch as
//! before. A waiting tenant's work is not "left out" for the starvation bound
//! (`SchedulerConfig::max_wait_iterations`): that bound orders the work within the shares.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long a tenant with no request in the scheduler keeps its count: a robot between
/// two steps (a round trip, its own control loop) is the same robot when it comes back,
/// behind a flood that used the model meanwhile; one away longer starts afresh.
pub(crate) const KEEP_AWAY: Duration = Duration::from_secs(1);

#[derive(Debug, Default)]
pub(crate) struct Shares {
    tenants: HashMap<Arc<str>, Tenant>,
    /// The highest least count of the tenants present seen so far (CFS's
    /// `min_vruntime`): where a new tenant starts when nobody is present, so one arriving
    /// while a robot is between two steps does not start hours behind it.
    floor: f64,
}

#[derive(Debug)]
struct Tenant {
    /// Model seconds charged.
    used: f64,
    /// Since when it has had no request in the scheduler (`None`: present).
    away_since: Option<Instant>,
}

impl Shares {
    /// A request of `tenant` was admitted. A tenant new to the scheduler (or away longer
    /// than [`KEEP_AWAY`]) starts at the least count of those present (0 when alone); one
    /// back within it keeps its count.
    pub fn join(&mut self, tenant: &Arc<str>) {
        if let Some(t) = self.tenants.get_mut(tenant) {
            t.away_since = None;
            return;
        }
        let used = self.least().unwrap_or(self.floor);
        self.tenants.insert(
            Arc::clone(tenant),
            Tenant {
                used,
                away_since: None,
            },
        );
    }

    /// Marks who still has requests in the scheduler (`present`); the others are away, and
    /// dropped once away longer than [`KEEP_AWAY`].
    pub fn update(&mut self, present: impl Fn(&str) -> bool, now: Instant) {
        self.tenants.retain(|name, t| {
            if present(name) {
                t.away_since = None;
                return true;
            }
            let since = *t.away_since.get_or_insert(now);
            now.saturating_duration_since(since) <= KEEP_AWAY
        });
        if let Some(least) = self.least() {
            self.floor = self.floor.max(least);
        }
    }

    /// Charges `seconds` of one stage to its work, `(tenant, size)` each, split by size.
    pub fn charge<'t>(&mut self, seconds: f64, parts: impl IntoIterator<Item = (&'t str, usize)>) {
        let parts: Vec<(&str, usize)> = parts.into_iter().collect();
        let total: usize = parts.iter().map(|p| p.1).sum();
        if total == 0 {
            return;
        }
        for (tenant, size) in parts {
            if let Some(t) = self.tenants.get_mut(tenant) {
                t.used += seconds * size as f64 / total as f64;
            }
        }
    }

    /// Whether `tenant`'s work waits this iteration: it used more than `slack` seconds
    /// beyond the least-served tenant present.
    pub fn ahead(&self, tenant: &str, slack: f64) -> bool {
        match (self.tenants.get(tenant), self.least()) {
            (Some(t), Some(least)) => t.used > least + slack,
            _ => false,
        }
    }

    /// Seconds `tenant` may use in this iteration before it is more than `slack` ahead of
    /// the least-served other tenant, present or away within [`KEEP_AWAY`] (0 when it is
    /// already; unbounded when it has the scheduler to itself). Counting the tenants away:
    /// a robot between two steps is away for a round trip, and a flood alone meanwhile
    /// would otherwise start a large iteration that the robot's next observation waits
    /// behind (the stream flood of `tests/abuse.rs`, same sitting, three pairs: robot p99
    /// 209-374 ms vs 313-462 ms, and twice the robot's steps). The cost: for up to
    /// [`KEEP_AWAY`] after another tenant leaves, one alone runs in smaller iterations.
    pub fn headroom(&self, tenant: &str, slack: f64) -> f64 {
        let others = self
            .tenants
            .iter()
            .filter(|(name, _)| &***name != tenant)
            .map(|(_, t)| t.used)
            .reduce(f64::min);
        match (self.tenants.get(tenant), others) {
            (Some(t), Some(least)) => (least + slack - t.used).max(0.0),
            _ => f64::INFINITY,
        }
    }

    /// How many tenants present used less than `tenant`: its place in the order of
    /// service, least-served first (ties share a place).
    pub fn order(&self, tenant: &str) -> usize {
        let Some(own) = self.tenants.get(tenant).map(|t| t.used) else {
            return 0;
        };
        self.tenants
            .values()
            .filter(|t| t.away_since.is_none() && t.used < own)
            .count()
    }

    /// The least count among the tenants present.
    fn least(&self) -> Option<f64> {
        self.tenants
            .values()
            .filter(|t| t.away_since.is_none())
            .map(|t| t.used)
            .reduce(f64::min)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(s: &str) -> Arc<str> {
        Arc::from(s)
    }

    #[test]
    fn a_tenant_ahead_of_the_least_served_by_more_than_the_slack_waits() {
        let mut s = Shares::default();
        s.join(&t("flood"));
        s.join(&t("robot"));
        // One prefill of the flood's four observations and the robot's one, by tokens.
        s.charge(0.5, [("flood", 400), ("robot", 100)]);
        assert!(s.ahead("flood", 0.2), "0.4 s used against 0.1 s");
        assert!(!s.ahead("flood", 0.3));
        assert!(!s.ahead("robot", 0.0), "the least-served never waits");
        assert_eq!(s.headroom("flood", 0.2), 0.0);
        assert_eq!((s.order("robot"), s.order("flood")), (0, 1));
        assert!(
            (s.headroom("robot", 0.2) - 0.5).abs() < 1e-9,
            "up to 0.2 s past the flood"
        );
        // The robot catches up, and the flood runs again.
        s.charge(0.25, [("robot", 1)]);
        assert!(!s.ahead("flood", 0.2));
    }

    #[test]
    fn a_short_absence_keeps_the_count_and_a_long_one_starts_afresh() {
        let now = Instant::now();
        let mut s = Shares::default();
        s.join(&t("flood"));
        s.join(&t("robot"));
        s.charge(1.0, [("flood", 1)]);
        // Between two steps the robot has no request in the scheduler; the flood goes on.
        s.update(|x| x == "flood", now);
        assert!(!s.ahead("flood", 0.5), "alone, the flood is not held back");
        assert_eq!(
            s.headroom("flood", 0.5),
            0.0,
            "but runs small while the robot is away"
        );
        s.charge(1.0, [("flood", 1)]);
        s.join(&t("robot"));
        assert!(s.ahead("flood", 0.5), "the robot is back, 2 s behind");
        // Away longer than KEEP_AWAY: it comes back even with the others, not behind.
        s.update(|x| x == "flood", now);
        s.update(|x| x == "flood", now + KEEP_AWAY + Duration::from_millis(1));
        assert_eq!(s.headroom("flood", 0.5), f64::INFINITY, "alone now");
        s.join(&t("robot"));
        assert!(!s.ahead("flood", 0.0) && !s.ahead("robot", 0.0));
        // A tenant new to the scheduler starts at the least count present.
        s.charge(3.0, [("flood", 1), ("robot", 2)]);
        s.join(&t("late"));
        assert!(s.ahead("robot", 0.5) && !s.ahead("late", 0.0));
    }

    #[test]
    fn a_tenant_arriving_while_nobody_is_present_starts_even_not_behind() {
        let now = Instant::now();
        let mut s = Shares::default();
        s.join(&t("robot"));
        s.charge(10.0, [("robot", 1)]);
        s.update(|_| true, now);
        // The robot is between two steps when the flood's first request arrives.
        s.update(|_| false, now);
        s.join(&t("flood"));
        s.join(&t("robot"));
        assert!(
            !s.ahead("robot", 0.5),
            "the robot is not 10 s ahead of a newcomer"
        );
    }
}
