//! Single-elimination tournament over candidate indices (paper Sec. 4.2, Algorithm 1
//! lines 7-17), with the comparator batched per round so the critic scores a whole round
//! in one forward pass.
//!
//! Owns: the bracket (who meets whom, byes, advancement) and its bookkeeping.
//!
//! Invariant: each round pairs the surviving candidates `(0,1), (2,3), ...` in their
//! current order (initially candidate order); a match `(a, b)` is won by `a` iff the
//! judge's `p(a beats b) >= 0.5`; an odd one out (the last survivor) gets a bye and
//! advances without a comparison, placed after the round's match winners. Rounds repeat
//! until one candidate remains. So for `n >= 1` candidates there are exactly
//! `ceil(log2 n)` rounds and `n - 1` comparisons, and the judge is called exactly once per
//! round, always with at least one pair.

/// Outcome of [`run_tournament`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TournamentResult {
    /// Index (in the original candidate order) of the last candidate standing.
    pub winner: usize,
    /// Number of rounds played (= number of judge calls); `ceil(log2 n)`.
    pub rounds: u32,
    /// Number of matches decided (byes excluded); always `n - 1`.
    pub comparisons: u32,
}

/// Number of rounds a tournament of `n` candidates plays: `ceil(log2 n)` (0 for `n <= 1`).
pub fn rounds_for(n: usize) -> u32 {
    if n <= 1 {
        0
    } else {
        usize::BITS - (n - 1).leading_zeros()
    }
}

/// Number of comparisons a tournament of `n` candidates decides: `n - 1` (0 for `n == 0`).
pub fn comparisons_for(n: usize) -> u32 {
    n.saturating_sub(1) as u32
}

/// A tournament played one round at a time: the scheduler asks for a round's pairs, has
/// the critic score them together with other requests' pairs, and hands the
/// probabilities back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Bracket {
    alive: Vec<usize>,
    pairs: Vec<(usize, usize)>,
    rounds: u32,
    comparisons: u32,
}

impl Bracket {
    /// A tournament over candidates `0..n`.
    ///
    /// # Panics
    /// If `n == 0` (nothing to select: callers validate the candidate count).
    pub fn new(n: usize) -> Self {
        assert!(n > 0, "tournament: no candidates");
        let mut b = Bracket {
            alive: (0..n).collect(),
            pairs: Vec::with_capacity(n / 2),
            rounds: 0,
            comparisons: 0,
        };
        b.pair();
        b
    }

    fn pair(&mut self) {
        self.pairs.clear();
        self.pairs
            .extend(self.alive.chunks_exact(2).map(|p| (p[0], p[1])));
    }

    /// The pairs of the round to play (empty once decided).
    pub fn pairs(&self) -> &[(usize, usize)] {
        &self.pairs
    }

    /// The round's pairs as its two stacked sides `(a, b)`: the chunk of each pair's first
    /// candidate, and of its second, from `candidates` (one slice per candidate). `None`
    /// when a pair names a candidate not given.
    pub fn sides(&self, candidates: &[&[f32]]) -> Option<(Vec<f32>, Vec<f32>)> {
        let len = candidates.first().map_or(0, |c| c.len());
        let mut a = Vec::with_capacity(self.pairs.len() * len);
        let mut b = Vec::with_capacity(self.pairs.len() * len);
        for &(i, j) in &self.pairs {
            a.extend_from_slice(candidates.get(i)?);
            b.extend_from_slice(candidates.get(j)?);
        }
        Some((a, b))
    }

    /// Plays the round: `probs[k]` is `p(a beats b)` of pair `k`; `a` advances when it is
    /// `>= 0.5` (a NaN therefore advances `b`).
    ///
    /// # Panics
    /// If `probs` does not hold one value per pair (a bug in the judge).
    pub fn play(&mut self, probs: &[f32]) {
        assert_eq!(
            probs.len(),
            self.pairs.len(),
            "tournament: {} probabilities for {} pairs",
            probs.len(),
            self.pairs.len()
        );
        if self.pairs.is_empty() {
            return;
        }
        let mut next: Vec<usize> = self
            .pairs
            .iter()
            .zip(probs)
            .map(|(&(a, b), &p)| if p >= 0.5 { a } else { b })
            .collect();
        if self.alive.len() % 2 == 1 {
            next.push(self.alive[self.alive.len() - 1]); // bye
        }
        self.rounds += 1;
        self.comparisons += self.pairs.len() as u32;
        self.alive = next;
        self.pair();
    }

    /// The outcome, once one candidate is left.
    pub fn result(&self) -> Option<TournamentResult> {
        (self.alive.len() == 1).then(|| TournamentResult {
            winner: self.alive[0],
            rounds: self.rounds,
            comparisons: self.comparisons,
        })
    }
}

/// Runs a single-elimination tournament over candidates `0..n` ([`Bracket`] played to the
/// end).
///
/// `judge` is called once per round with all of that round's pairs `(a, b)` and must
/// return one value per pair, in the same order: the probability that `a` beats `b`.
/// The first judge error aborts the tournament and is returned as is.
///
/// `n == 1` returns winner 0 with 0 rounds and 0 comparisons, without calling `judge`.
///
/// # Panics
/// If `n == 0`, or if `judge` returns a number of values different from the number of
/// pairs it was given (a bug in the judge).
pub fn run_tournament<E>(
    n: usize,
    mut judge: impl FnMut(&[(usize, usize)]) -> Result<Vec<f32>, E>,
) -> Result<TournamentResult, E> {
    let mut bracket = Bracket::new(n);
    loop {
        if let Some(r) = bracket.result() {
            return Ok(r);
        }
        let probs = judge(bracket.pairs())?;
        bracket.play(&probs);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use std::convert::Infallible;

    /// Judge that compares hidden scores: p = 1 if a's score is higher, else 0.
    fn by_score(
        scores: &[f32],
    ) -> impl FnMut(&[(usize, usize)]) -> Result<Vec<f32>, Infallible> + '_ {
        move |pairs| {
            Ok(pairs
                .iter()
                .map(|&(a, b)| if scores[a] > scores[b] { 1.0 } else { 0.0 })
                .collect())
        }
    }

    #[test]
    fn single_candidate_needs_no_round() {
        let mut calls = 0;
        let r = run_tournament::<Infallible>(1, |_| {
            calls += 1;
            Ok(vec![])
        })
        .unwrap();
        assert_eq!(
            r,
            TournamentResult {
                winner: 0,
                rounds: 0,
                comparisons: 0
            }
        );
        assert_eq!(calls, 0);
    }

    #[test]
    fn sixteen_candidates_four_rounds_fifteen_comparisons() {
        let scores: Vec<f32> = (0..16).map(|i| ((i * 7) % 16) as f32).collect();
        let r = run_tournament(16, by_score(&scores)).unwrap();
        assert_eq!(r.rounds, 4);
        assert_eq!(r.comparisons, 15);
        assert_eq!(scores[r.winner], 15.0);
    }

    #[test]
    fn judge_called_once_per_round_with_that_rounds_pairs() {
        let mut seen: Vec<Vec<(usize, usize)>> = Vec::new();
        let r = run_tournament::<Infallible>(16, |pairs| {
            seen.push(pairs.to_vec());
            Ok(vec![1.0; pairs.len()]) // first of each pair always wins
        })
        .unwrap();
        assert_eq!(r.winner, 0);
        assert_eq!(seen.len() as u32, r.rounds);
        assert_eq!(
            seen[0],
            vec![
                (0, 1),
                (2, 3),
                (4, 5),
                (6, 7),
                (8, 9),
                (10, 11),
                (12, 13),
                (14, 15)
            ]
        );
        assert_eq!(seen[1], vec![(0, 2), (4, 6), (8, 10), (12, 14)]);
        assert_eq!(seen[2], vec![(0, 4), (8, 12)]);
        assert_eq!(seen[3], vec![(0, 8)]);
    }

    #[test]
    fn odd_counts_give_byes() {
        // N = 5, second of each pair always wins:
        // r1 (0,1)->1 (2,3)->3, bye 4 -> [1,3,4]; r2 (1,3)->3, bye 4 -> [3,4]; r3 (3,4)->4.
        let mut seen: Vec<Vec<(usize, usize)>> = Vec::new();
        let r = run_tournament::<Infallible>(5, |pairs| {
            seen.push(pairs.to_vec());
            Ok(vec![0.0; pairs.len()])
        })
        .unwrap();
        assert_eq!(
            r,
            TournamentResult {
                winner: 4,
                rounds: 3,
                comparisons: 4
            }
        );
        assert_eq!(seen, vec![vec![(0, 1), (2, 3)], vec![(1, 3)], vec![(3, 4)]]);

        // N = 7: 7 -> 4 (3 matches + bye) -> 2 -> 1: 3 rounds, 6 comparisons.
        let mut calls = 0;
        let r = run_tournament::<Infallible>(7, |pairs| {
            calls += 1;
            Ok(vec![1.0; pairs.len()])
        })
        .unwrap();
        assert_eq!((r.winner, r.rounds, r.comparisons, calls), (0, 3, 6, 3));

        // N = 3: (0,1) + bye 2, then (w, 2).
        let r = run_tournament(3, by_score(&[0.0, 1.0, 0.5])).unwrap();
        assert_eq!((r.winner, r.rounds, r.comparisons), (1, 2, 2));
    }

    #[test]
    fn rounds_and_comparisons_match_closed_forms() {
        for n in 1..=70usize {
            let mut calls = 0u32;
            let r = run_tournament::<Infallible>(n, |pairs| {
                calls += 1;
                assert!(!pairs.is_empty());
                Ok(vec![0.5; pairs.len()])
            })
            .unwrap();
            assert_eq!(r.rounds, rounds_for(n), "n={n}");
            assert_eq!(r.rounds, (n as f64).log2().ceil() as u32, "n={n}");
            assert_eq!(r.comparisons, comparisons_for(n), "n={n}");
            assert_eq!(calls, r.rounds);
            assert_eq!(r.winner, 0, "p = 0.5 advances the first of the pair");
        }
    }

    #[test]
    fn winner_is_maximum_under_a_total_order() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for n in 1..=40usize {
            for _ in 0..5 {
                let mut scores: Vec<f32> = (0..n).map(|i| i as f32).collect();
                scores.shuffle(&mut rng);
                let r = run_tournament(n, by_score(&scores)).unwrap();
                assert_eq!(scores[r.winner], (n - 1) as f32, "n={n} scores={scores:?}");
            }
        }
    }

    #[test]
    fn judge_error_aborts_and_propagates() {
        let mut calls = 0;
        let r = run_tournament(8, |pairs| {
            calls += 1;
            if calls == 2 {
                Err("critic failed")
            } else {
                Ok(vec![1.0; pairs.len()])
            }
        });
        assert_eq!(r, Err("critic failed"));
        assert_eq!(calls, 2);
    }

    #[test]
    fn nan_probability_advances_second() {
        let r = run_tournament::<Infallible>(2, |_| Ok(vec![f32::NAN])).unwrap();
        assert_eq!(r.winner, 1);
    }

    #[test]
    #[should_panic(expected = "probabilities for")]
    fn wrong_probability_count_panics() {
        let _ = run_tournament::<Infallible>(4, |_| Ok(vec![1.0]));
    }
}
