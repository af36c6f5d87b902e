//! The clutch of one Act step as a state machine (`docs/CLUTCH.md#modes`). The scheduler
//! drives it: it draws the rows the machine asks for, runs the critic rounds it asks for,
//! and checks the caller and the deadline between the states.
//!
//! ```text
//!  Prefill ──▶ Base ──(NEVER, or AUTO with U <= tau)──────────────────────────▶ Done
//!               │ AUTO with U > tau: the scheduler decides (caller gone? shed?)
//!               ▼
//!           Deliberate ──(all N rows drawn; MEDOID picks at once)──────────────▶ Done
//!               │ CRITIC
//!               ▼
//!           Tournament ──(one round per critic pass, until one is left)────────▶ Done
//! ```
//!
//! ALWAYS draws its base rows and its deliberation rows at once (nothing waits on the
//! first two), and never sheds. Noise rows are handed out in order: the base rows are rows
//! `0..k` of the request's noise (k = 1 in NEVER, 2 otherwise), the deliberation rows
//! `k..N`, so NEVER's chunk is AUTO's first chunk and a plain Sample of N with the same seed
//! draws the same candidates.

use super::error::EngineError;
use super::request::{Clutch, Noise};
use super::types::{ClutchMode, Deliberation, Pick, Selector, Shed};
use crate::method::dtw::{dtw_distance, medoid};
use crate::method::noise::NoiseStream;
use crate::method::tournament::{Bracket, TournamentResult};

/// What an Act job draws after its prefill: the request's clutch mode as the machine plays
/// it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum ActPlan {
    /// One chunk (noise row 0).
    Never,
    /// Two chunks (rows 0..2); if their DTW exceeds `threshold`, the rest of the
    /// deliberation's candidates (rows `2..candidates` of the same noise on the same context).
    Auto {
        threshold: f32,
        deliberation: Deliberate,
    },
    /// Every candidate at once; nothing waits on the first two.
    Always(Deliberate),
}

/// A deliberation: `candidates` chunks of one prefix, `pick` chooses among them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Deliberate {
    pub candidates: usize,
    pub pick: Pick,
}

impl ActPlan {
    /// The plan of a validated clutch.
    pub(crate) fn of(clutch: &Clutch) -> ActPlan {
        let deliberation = Deliberate {
            candidates: clutch.candidates,
            pick: clutch.pick,
        };
        match (clutch.mode, clutch.threshold) {
            (ClutchMode::Never, _) => ActPlan::Never,
            (ClutchMode::Auto, Some(threshold)) => ActPlan::Auto {
                threshold,
                deliberation,
            },
            // A validated AUTO clutch always has its threshold (`Clutch::new`).
            (ClutchMode::Always | ClutchMode::Auto, _) => ActPlan::Always(deliberation),
        }
    }

    fn deliberation(&self) -> Option<Deliberate> {
        match *self {
            ActPlan::Never => None,
            ActPlan::Auto { deliberation, .. } | ActPlan::Always(deliberation) => {
                Some(deliberation)
            }
        }
    }
}

/// The base rows of AUTO and ALWAYS: the first two chunks, whose DTW is the uncertainty.
const BASE_ROWS: usize = 2;

/// AUTO's rule: deliberate when the uncertainty of the first two chunks exceeds the
/// threshold (`docs/CLUTCH.md#modes`).
pub fn auto_deliberates(uncertainty: f32, threshold: f32) -> bool {
    uncertainty > threshold
}

/// The noise `[candidates - 2, H, D]` a seeded AUTO step's deliberation draws with:
/// the rows after the two base rows in the seed's stream (the order of the module docs).
pub fn deliberation_noise(seed: u64, candidates: usize, horizon: usize, dim: usize) -> Vec<f32> {
    let mut stream = NoiseStream::new(seed);
    stream.next_chunks(BASE_ROWS, horizon, dim);
    stream.next_chunks(candidates.saturating_sub(BASE_ROWS), horizon, dim)
}

/// Rows to draw: `rows` chunks of `kind` from `noise` `[rows, H, D]`.
#[derive(Debug)]
pub(crate) struct Draw {
    pub kind: RowKind,
    pub rows: usize,
    pub noise: Vec<f32>,
}

/// A critic round: `pairs` pairs of normalized chunks `a`, `b` (`[pairs, H, action_dim]`
/// each), judged both ways when `symmetric`.
#[derive(Debug, Clone)]
pub(crate) struct Round {
    pub a: Vec<f32>,
    pub b: Vec<f32>,
    pub pairs: usize,
    pub symmetric: bool,
}

/// Which rows a draw is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum RowKind {
    /// The first one or two rows: every Act needs them.
    Base,
    /// The rows of a deliberation (`k..N`).
    Deliberation,
}

/// What the machine needs next after a draw finished.
#[derive(Debug, PartialEq)]
pub(crate) enum Next {
    /// Keep sampling (other rows are still being drawn).
    Wait,
    /// AUTO's uncertainty exceeds the threshold: the scheduler decides between
    /// [`ActMachine::deliberate`] and [`ActMachine::shed`].
    Decide,
    /// A critic round is due ([`ActMachine::round`]).
    Critic,
    /// The answer is ready ([`ActMachine::answer`]).
    Done,
}

/// The chosen chunk (normalized `[H, action_dim]`) and the clutch's report on it.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Chosen {
    pub normalized: Vec<f32>,
    pub deliberation: Deliberation,
}

/// Noise handed out a few rows at a time: a seeded stream continues where it left off,
/// explicit noise (validated to hold every row) is read row by row.
pub(crate) enum NoiseSource {
    Stream(Box<NoiseStream>, usize, usize),
    Explicit(Vec<f32>, usize, usize),
}

impl NoiseSource {
    pub(crate) fn new(noise: Noise, h: usize, d: usize) -> Self {
        match noise {
            Noise::Seed(seed) => NoiseSource::Stream(Box::new(NoiseStream::new(seed)), h, d),
            Noise::Explicit(values) => NoiseSource::Explicit(values, 0, h * d),
        }
    }

    /// The next `n` rows `[n, h, d]`.
    pub(crate) fn next(&mut self, n: usize) -> Result<Vec<f32>, EngineError> {
        match self {
            NoiseSource::Stream(stream, h, d) => Ok(stream.next_chunks(n, *h, *d)),
            NoiseSource::Explicit(values, used, row) => {
                let end = *used + n * *row;
                let out = values
                    .get(*used..end)
                    .ok_or_else(|| EngineError::Internal("explicit noise has too few rows".into()))?
                    .to_vec();
                *used = end;
                Ok(out)
            }
        }
    }
}

/// The clutch of one Act (see the module docs).
pub(crate) struct ActMachine {
    plan: ActPlan,
    noise: NoiseSource,
    /// `H * action_dim`: one normalized chunk.
    len: usize,
    action_dim: usize,
    base: Option<Vec<f32>>,
    deliberation: Option<Vec<f32>>,
    uncertainty: f32,
    triggered: bool,
    shed: Option<Shed>,
    /// The critic's tournament, while it is played.
    bracket: Option<Bracket>,
    result: Option<TournamentResult>,
}

impl ActMachine {
    pub(crate) fn new(
        plan: ActPlan,
        noise: NoiseSource,
        horizon: usize,
        action_dim: usize,
    ) -> Self {
        ActMachine {
            plan,
            noise,
            len: horizon * action_dim,
            action_dim,
            base: None,
            deliberation: None,
            uncertainty: 0.0,
            triggered: false,
            shed: None,
            bracket: None,
            result: None,
        }
    }

    fn base_rows(&self) -> usize {
        match self.plan {
            ActPlan::Never => 1,
            ActPlan::Auto { .. } | ActPlan::Always(_) => BASE_ROWS,
        }
    }

    fn candidates(&self) -> usize {
        self.plan.deliberation().map_or(1, |d| d.candidates.max(2))
    }

    fn draw(&mut self, kind: RowKind, rows: usize) -> Result<Draw, EngineError> {
        Ok(Draw {
            kind,
            rows,
            noise: self.noise.next(rows)?,
        })
    }

    /// After the prefill: the draws to start.
    pub(crate) fn start(&mut self) -> Result<Vec<Draw>, EngineError> {
        let base = self.base_rows();
        let mut draws = vec![self.draw(RowKind::Base, base)?];
        if let ActPlan::Always(_) = self.plan {
            let more = self.candidates() - base;
            if more > 0 {
                draws.push(self.draw(RowKind::Deliberation, more)?);
            }
            self.triggered = true;
        }
        Ok(draws)
    }

    /// A draw finished with its normalized rows `[rows, H, action_dim]`.
    pub(crate) fn drawn(&mut self, kind: RowKind, normalized: Vec<f32>) -> Next {
        match kind {
            RowKind::Base => {
                if self.base_rows() >= 2 && self.action_dim > 0 {
                    let len = self.len;
                    self.uncertainty = dtw_distance(
                        &normalized[..len],
                        &normalized[len..2 * len],
                        self.action_dim,
                    );
                }
                self.base = Some(normalized);
            }
            RowKind::Deliberation => self.deliberation = Some(normalized),
        }
        match self.plan {
            ActPlan::Never => self.done(0, 0, 0),
            ActPlan::Auto { threshold, .. } if self.deliberation.is_none() => {
                if auto_deliberates(self.uncertainty, threshold) {
                    self.triggered = true;
                    Next::Decide
                } else {
                    self.done(0, 0, 0)
                }
            }
            ActPlan::Auto {
                deliberation: Deliberate { pick, .. },
                ..
            }
            | ActPlan::Always(Deliberate { pick, .. }) => {
                if self.base.is_none() || (self.deliberation.is_none() && self.candidates() > 2) {
                    return Next::Wait;
                }
                self.pick(pick)
            }
        }
    }

    /// AUTO deliberates: the rows `2..N` to draw.
    pub(crate) fn deliberate(&mut self) -> Result<Draw, EngineError> {
        let more = self.candidates() - self.base_rows();
        self.draw(RowKind::Deliberation, more)
    }

    /// AUTO answers its first chunk instead of deliberating.
    pub(crate) fn shed(&mut self, why: Shed) {
        self.shed = Some(why);
        self.triggered = false;
        self.done(0, 0, 0);
    }

    /// Rows a deliberation draws (the candidates beyond the base rows).
    pub(crate) fn deliberation_rows(&self) -> usize {
        self.candidates() - self.base_rows()
    }

    /// Candidates a critic tournament would be played over (0 when MEDOID picks).
    pub(crate) fn round_count(&self) -> usize {
        match self.plan.deliberation() {
            Some(Deliberate {
                pick: Pick::Critic { .. },
                ..
            }) => self.candidates(),
            _ => 0,
        }
    }

    /// Marks the deliberation draw as empty (2 candidates: nothing more to draw) and picks.
    pub(crate) fn nothing_more_to_draw(&mut self) -> Next {
        self.deliberation = Some(Vec::new());
        match self.plan.deliberation() {
            Some(d) => self.pick(d.pick),
            None => self.done(0, 0, 0),
        }
    }

    fn all(&self) -> impl Iterator<Item = &[f32]> {
        let len = self.len.max(1);
        self.base
            .iter()
            .chain(self.deliberation.iter())
            .flat_map(move |v| v.chunks_exact(len))
    }

    fn pick(&mut self, pick: Pick) -> Next {
        match pick {
            Pick::Medoid => {
                let chunks: Vec<&[f32]> = self.all().collect();
                let winner = if self.action_dim > 0 {
                    medoid(&chunks, self.action_dim)
                } else {
                    0
                };
                self.done(winner, 0, 0)
            }
            Pick::Critic { .. } => {
                self.bracket = Some(Bracket::new(self.candidates()));
                self.after_round()
            }
        }
    }

    /// The critic round due, `None` unless one is.
    pub(crate) fn round(&self) -> Option<Round> {
        let (
            Some(bracket),
            Some(Deliberate {
                pick: Pick::Critic { symmetric },
                ..
            }),
        ) = (&self.bracket, self.plan.deliberation())
        else {
            return None;
        };
        let chunks: Vec<&[f32]> = self.all().collect();
        let (a, b) = bracket.sides(&chunks)?;
        Some(Round {
            a,
            b,
            pairs: bracket.pairs().len(),
            symmetric,
        })
    }

    /// The critic scored the round.
    pub(crate) fn scored(&mut self, probs: &[f32]) -> Next {
        if let Some(bracket) = &mut self.bracket {
            bracket.play(probs);
        }
        self.after_round()
    }

    fn after_round(&mut self) -> Next {
        let Some(bracket) = &self.bracket else {
            return Next::Done;
        };
        match bracket.result() {
            Some(r) => self.done(r.winner, r.rounds, r.comparisons),
            None => Next::Critic,
        }
    }

    fn done(&mut self, winner: usize, rounds: u32, comparisons: u32) -> Next {
        self.result = Some(TournamentResult {
            winner,
            rounds,
            comparisons,
        });
        self.bracket = None;
        Next::Done
    }

    /// The answer, once [`Next::Done`] was returned.
    pub(crate) fn answer(&self) -> Result<Chosen, EngineError> {
        let TournamentResult {
            winner,
            rounds,
            comparisons,
        } = self
            .result
            .ok_or_else(|| EngineError::Internal("the act has no answer yet".into()))?;
        let normalized = self
            .all()
            .nth(winner)
            .ok_or_else(|| EngineError::Internal(format!("candidate {winner} was not drawn")))?
            .to_vec();
        let threshold = match self.plan {
            ActPlan::Auto { threshold, .. } => threshold,
            ActPlan::Never | ActPlan::Always(_) => 0.0,
        };
        let selector = self
            .plan
            .deliberation()
            .map_or(Selector::Default, |d| d.pick.selector());
        Ok(Chosen {
            normalized,
            deliberation: Deliberation {
                triggered: self.triggered,
                uncertainty: self.uncertainty,
                threshold,
                candidates: if self.triggered { self.candidates() } else { 1 },
                rounds: rounds as usize,
                comparisons: comparisons as usize,
                winner,
                selector,
                shed: self.shed,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const H: usize = 3;
    const AD: usize = 2;

    fn machine(plan: ActPlan) -> ActMachine {
        ActMachine::new(plan, NoiseSource::new(Noise::Seed(1), H, 4), H, AD)
    }

    /// `rows` chunks whose values are `base + row index`.
    fn rows(n: usize, base: f32) -> Vec<f32> {
        (0..n).flat_map(|r| vec![base + r as f32; H * AD]).collect()
    }

    #[test]
    fn never_draws_one_row_and_answers_it() {
        let mut m = machine(ActPlan::Never);
        let draws = m.start().unwrap();
        assert_eq!(draws.len(), 1);
        assert_eq!(
            (draws[0].kind, draws[0].rows, draws[0].noise.len()),
            (RowKind::Base, 1, H * 4)
        );
        assert_eq!(m.drawn(RowKind::Base, rows(1, 0.0)), Next::Done);
        let c = m.answer().unwrap().deliberation;
        assert_eq!(
            (c.triggered, c.candidates, c.winner, c.uncertainty),
            (false, 1, 0, 0.0)
        );
        assert_eq!((c.threshold, c.selector), (0.0, Selector::Default));
    }

    #[test]
    fn auto_below_the_threshold_answers_the_first_chunk() {
        let plan = ActPlan::Auto {
            threshold: 1e9,
            deliberation: Deliberate {
                candidates: 4,
                pick: Pick::Medoid,
            },
        };
        let mut m = machine(plan);
        assert_eq!(m.start().unwrap().len(), 1);
        assert_eq!(m.drawn(RowKind::Base, rows(2, 0.0)), Next::Done);
        let c = m.answer().unwrap();
        let d = &c.deliberation;
        assert!(!d.triggered && d.uncertainty > 0.0);
        assert_eq!((d.threshold, d.selector), (1e9, Selector::Medoid));
        assert_eq!(c.normalized, vec![0.0; H * AD]);
    }

    #[test]
    fn auto_above_the_threshold_deliberates_or_sheds() {
        let plan = ActPlan::Auto {
            threshold: 0.0,
            deliberation: Deliberate {
                candidates: 4,
                pick: Pick::Medoid,
            },
        };
        let mut m = machine(plan);
        m.start().unwrap();
        assert_eq!(m.drawn(RowKind::Base, rows(2, 0.0)), Next::Decide);
        let draw = m.deliberate().unwrap();
        assert_eq!(
            (draw.kind, draw.rows, draw.noise.len()),
            (RowKind::Deliberation, 2, 2 * H * 4)
        );
        // Rows 0, 1, 2, 3 = values 0, 1, 10, 11: the medoid of {0, 1, 10, 11} is 1 or 10.
        assert_eq!(m.drawn(RowKind::Deliberation, rows(2, 10.0)), Next::Done);
        let c = m.answer().unwrap().deliberation;
        assert!(c.triggered && c.shed.is_none());
        assert_eq!(c.candidates, 4);
        assert!(c.winner == 1 || c.winner == 2, "{c:?}");

        let mut m = machine(plan);
        m.start().unwrap();
        assert_eq!(m.drawn(RowKind::Base, rows(2, 0.0)), Next::Decide);
        m.shed(Shed::Deadline);
        let c = m.answer().unwrap().deliberation;
        assert_eq!(
            (c.triggered, c.shed, c.candidates, c.winner),
            (false, Some(Shed::Deadline), 1, 0)
        );
    }

    #[test]
    fn always_draws_everything_at_once_and_runs_the_tournament() {
        let plan = ActPlan::Always(Deliberate {
            candidates: 5,
            pick: Pick::Critic { symmetric: false },
        });
        let mut m = machine(plan);
        let draws = m.start().unwrap();
        assert_eq!(
            draws.iter().map(|d| (d.kind, d.rows)).collect::<Vec<_>>(),
            vec![(RowKind::Base, 2), (RowKind::Deliberation, 3)]
        );
        assert_eq!(m.drawn(RowKind::Deliberation, rows(3, 10.0)), Next::Wait);
        assert_eq!(m.drawn(RowKind::Base, rows(2, 0.0)), Next::Critic);
        let mut rounds = 0;
        loop {
            let Round {
                a,
                b,
                pairs: n,
                symmetric,
            } = m.round().expect("a round");
            assert!(!symmetric);
            assert_eq!((a.len(), b.len()), (n * H * AD, n * H * AD));
            // The later candidate (the larger values) always wins.
            let probs: Vec<f32> = (0..n)
                .map(|k| {
                    if a[k * H * AD] > b[k * H * AD] {
                        1.0
                    } else {
                        0.0
                    }
                })
                .collect();
            rounds += 1;
            if m.scored(&probs) == Next::Done {
                break;
            }
        }
        let c = m.answer().unwrap();
        let d = &c.deliberation;
        assert_eq!(
            (d.winner, d.rounds, d.comparisons, d.candidates),
            (4, 3, 4, 5)
        );
        assert_eq!((d.threshold, d.selector), (0.0, Selector::Critic));
        assert_eq!(rounds, 3);
        assert_eq!(c.normalized, vec![12.0; H * AD]);
    }

    #[test]
    fn noise_rows_are_handed_out_in_order() {
        let mut a = NoiseSource::new(Noise::Seed(5), H, 4);
        let mut b = NoiseSource::new(Noise::Seed(5), H, 4);
        let mut two = a.next(2).unwrap();
        two.extend(a.next(3).unwrap());
        assert_eq!(two, b.next(5).unwrap());
        let mut e = NoiseSource::new(Noise::Explicit(vec![1.0; 2 * H * 4]), H, 4);
        assert!(e.next(2).is_ok());
        assert!(e.next(1).is_err());
    }
}
