//! A simulated robot's action queue (`--control-hz`): what the robot executes of the chunks
//! it is answered, one action per control tick, and what that costs at each switch.
//!
//! The queue is pure (tick numbers in, counts out); the robot advances it by its wall
//! clock ([`ticks_by`]) whenever it sends or is answered, so a robot costs no timer
//! wake-ups per control tick and no tick is lost to a busy runtime.
//!
//! Each answer replaces the queue by the new chunk minus the actions that were due while its
//! request was in flight (control ticks between sending and the answer), with or without
//! RTC; only the guidance differs. With RTC that is LeRobot's
//! `ActionQueue._replace_actions_queue(.., real_delay)`: the delay measured for this request,
//! not the `inference_delay` the server guided with (an estimate from earlier latencies,
//! which leaves out the network). LeRobot without RTC appends the new chunk to the queue
//! instead, which only makes sense for a robot that asks for a chunk when its queue runs
//! low, not for one that sends on a schedule.
//!
//! Invariants:
//! - Ticks before the first answer are neither executed nor starved (the robot has not
//!   started moving); every later tick executes one action or is starved.
//! - A boundary jump is measured only where both queues have an action for the tick after
//!   the switch (the old one not run dry, the new one not dropped entirely).

use std::time::Duration;

use crate::proto as pb;

/// The control loop of every robot of a run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlPlan {
    /// Actions each robot executes per second.
    pub hz: f64,
    /// Guide each chunk by the robot's left-over (`ActRequest.rtc`).
    pub rtc: bool,
}

impl ControlPlan {
    /// The rule on `hz` (the one owner: the CLI and `loadtest::run` both ask).
    pub fn check(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.hz.is_finite() && self.hz > 0.0 && self.hz <= 10_000.0,
            "--control-hz must be in (0, 10000] (0 = off), got {}",
            self.hz
        );
        Ok(())
    }

    pub fn period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.hz)
    }
}

/// Control ticks due `elapsed` after the start: tick `k` (1, 2, ...) is at `k * period`.
pub fn ticks_by(elapsed: Duration, period: Duration) -> u64 {
    let p = period.as_nanos().max(1);
    u64::try_from(elapsed.as_nanos() / p).unwrap_or(u64::MAX)
}

/// What a robot's control loop counted over a run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ControlCounts {
    /// Ticks, after the first answer, with no action left.
    pub starved_steps: u64,
    /// One per measured switch: max over action dims of |new first action − old action for
    /// that tick|, robot units.
    pub boundary_jumps: Vec<f32>,
}

/// One robot's action queue.
#[derive(Debug, Clone, Default)]
pub struct ActionQueue {
    /// The chunk last answered, robot units, `[horizon, action_dim]` row-major; empty
    /// before the first answer.
    chunk: Vec<f32>,
    horizon: usize,
    action_dim: usize,
    /// Index in `chunk` of the next action: its actions consumed or dropped so far.
    next: usize,
    /// Control ticks run so far.
    ticks: u64,
    counts: ControlCounts,
}

impl ActionQueue {
    /// Control ticks run so far.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// The last answered chunk's horizon (0 before the first answer).
    pub fn horizon(&self) -> u32 {
        u32::try_from(self.horizon).unwrap_or(u32::MAX)
    }

    /// Actions left to execute.
    pub fn len(&self) -> usize {
        self.horizon - self.next
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Runs the ticks up to tick number `to` (an earlier `to` does nothing): each executes
    /// the next action, or, once a chunk has arrived, is starved when none is left.
    pub fn advance_to(&mut self, to: u64) {
        let Some(n) = to.checked_sub(self.ticks).filter(|&n| n > 0) else {
            return;
        };
        self.ticks = to;
        if self.chunk.is_empty() {
            return;
        }
        let run = n.min(self.len() as u64);
        self.next += run as usize;
        self.counts.starved_steps += n - run;
    }

    /// `rtc.executed_steps` of the next request: the actions of the last answered chunk
    /// consumed or dropped (`d` plus those executed since the answer). The server needs
    /// one left (`< horizon`), so a queue run dry reports `horizon - 1`: its last action,
    /// which a starved robot holds. 0 before the first answer.
    pub fn executed_steps(&self) -> u32 {
        let steps = self.next.min(self.horizon.saturating_sub(1));
        u32::try_from(steps).unwrap_or(u32::MAX)
    }

    /// How many of an answer's first actions to drop: the ticks since its request was sent
    /// (none known: 0).
    pub fn skip(&self, sent_at_tick: Option<u64>) -> usize {
        sent_at_tick.map_or(0, |s| {
            usize::try_from(self.ticks.saturating_sub(s)).unwrap_or(usize::MAX)
        })
    }

    /// Replaces the queue by an answer (see [`ActionQueue::skip`]); returns the boundary
    /// jump when it is measured. A chunk whose values do not match its shape is ignored.
    pub fn answer(&mut self, chunk: &pb::Chunk, sent_at_tick: Option<u64>) -> Option<f32> {
        let skip = self.skip(sent_at_tick);
        self.replace(chunk, skip)
    }

    /// The queue becomes `chunk[skip..]`.
    pub fn replace(&mut self, chunk: &pb::Chunk, skip: usize) -> Option<f32> {
        let (horizon, dim) = (chunk.horizon as usize, chunk.action_dim as usize);
        if horizon == 0 || dim == 0 || chunk.values.len() != horizon * dim {
            return None;
        }
        let start = skip.min(horizon);
        let jump = (!self.is_empty() && start < horizon && dim == self.action_dim).then(|| {
            let old = &self.chunk[self.next * dim..(self.next + 1) * dim];
            let new = &chunk.values[start * dim..(start + 1) * dim];
            old.iter()
                .zip(new)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max)
        });
        self.chunk.clone_from(&chunk.values);
        self.horizon = horizon;
        self.action_dim = dim;
        self.next = start;
        if let Some(j) = jump {
            self.counts.boundary_jumps.push(j);
        }
        jump
    }

    /// What the queue counted.
    pub fn into_counts(self) -> ControlCounts {
        self.counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `[horizon, 2]`: action `i` is `(base + i, -(base + i))`.
    fn chunk(horizon: u32, base: f32) -> pb::Chunk {
        pb::Chunk {
            horizon,
            action_dim: 2,
            values: (0..horizon)
                .flat_map(|i| [base + i as f32, -(base + i as f32)])
                .collect(),
        }
    }

    #[test]
    fn ticks_are_whole_periods_since_the_start() {
        let p = Duration::from_millis(20);
        assert_eq!(ticks_by(Duration::from_millis(19), p), 0);
        assert_eq!(ticks_by(Duration::from_millis(20), p), 1);
        assert_eq!(ticks_by(Duration::from_millis(101), p), 5);
        let plan = ControlPlan {
            hz: 50.0,
            rtc: false,
        };
        assert_eq!(plan.period(), p);
    }

    #[test]
    fn ticks_before_the_first_answer_are_not_starved() {
        let mut q = ActionQueue::default();
        q.advance_to(7);
        assert_eq!((q.ticks(), q.executed_steps()), (7, 0));
        assert_eq!(q.into_counts(), ControlCounts::default());
    }

    #[test]
    fn the_actions_due_in_flight_are_dropped() {
        let mut q = ActionQueue::default();
        // Sent at tick 2, answered at tick 5: 3 actions were due meanwhile.
        q.advance_to(5);
        assert_eq!(q.skip(Some(2)), 3);
        assert_eq!(q.answer(&chunk(10, 0.0), Some(2)), None);
        assert_eq!(q.len(), 7);
        assert_eq!(q.executed_steps(), 3);
        q.advance_to(6);
        assert_eq!(q.executed_steps(), 4);
        // Unknown send tick: nothing dropped.
        assert_eq!(q.skip(None), 0);
        // Four executed since the answer (ticks 6..=9): executed_steps = 3 dropped + 4.
        q.advance_to(9);
        assert_eq!((q.len(), q.executed_steps()), (3, 7));
    }

    #[test]
    fn the_boundary_jump_compares_the_same_tick() {
        let mut q = ActionQueue::default();
        q.answer(&chunk(10, 0.0), None);
        q.advance_to(4); // executed old[0..4]; old[4] = (4, -4) is due next
                         // New chunk: action i = (100 + i, -(100 + i)); sent at tick 1: new[3] = (103, -103).
                         // |4 - 103| = 99 = |-4 + 103|.
        assert_eq!(q.answer(&chunk(10, 100.0), Some(1)), Some(99.0));
        assert_eq!(q.executed_steps(), 3);
        // The max over dims: old (103.5, -103) vs new (100, -100) after d = 0.
        let mut q = ActionQueue::default();
        q.replace(
            &pb::Chunk {
                horizon: 1,
                action_dim: 2,
                values: vec![103.5, -103.0],
            },
            0,
        );
        assert_eq!(q.replace(&chunk(4, 100.0), 0), Some(3.5));
        assert_eq!(q.into_counts().boundary_jumps, vec![3.5]);
    }

    #[test]
    fn an_empty_old_queue_or_a_fully_dropped_new_one_is_not_a_jump() {
        let mut q = ActionQueue::default();
        assert_eq!(q.replace(&chunk(3, 0.0), 0), None, "the first answer");
        q.advance_to(3); // ran dry exactly
        assert_eq!(
            q.replace(&chunk(3, 10.0), 1),
            None,
            "the old queue is empty"
        );
        // The new chunk dropped entirely (5 due in flight, 3 actions): nothing is queued.
        assert_eq!(q.replace(&chunk(3, 20.0), 5), None);
        assert!(q.is_empty());
        q.advance_to(5);
        let c = q.into_counts();
        assert_eq!(c.boundary_jumps, Vec::<f32>::new());
        assert_eq!(c.starved_steps, 2);
    }

    #[test]
    fn starved_ticks_count_after_the_queue_runs_dry() {
        let mut q = ActionQueue::default();
        q.advance_to(2);
        q.answer(&chunk(4, 0.0), Some(1)); // sent at tick 1: 3 actions left, at tick 2
        q.advance_to(9); // ticks 3..=5 execute, 6..=9 starve
        assert_eq!(q.executed_steps(), 3, "the last action, horizon - 1");
        q.answer(&chunk(4, 0.0), None);
        q.advance_to(11);
        assert_eq!(q.into_counts().starved_steps, 4);
    }

    #[test]
    fn a_malformed_chunk_leaves_the_queue_alone() {
        let mut q = ActionQueue::default();
        q.replace(&chunk(5, 0.0), 1);
        let bad = pb::Chunk {
            horizon: 5,
            action_dim: 2,
            values: vec![0.0; 9],
        };
        assert_eq!(q.replace(&bad, 0), None);
        assert_eq!((q.len(), q.executed_steps()), (4, 1));
    }
}
