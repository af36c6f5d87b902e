//! Scoring a critic: pairwise accuracy (overall, by pair type, on the cross-noise pairs)
//! and tournaments over independently drawn good and bad candidates, which is what the
//! clutch asks of it. `eval-critic` scores the frames the critic never trained on when its
//! directory records the split (`split.json`) of these pairs.

use std::collections::{BTreeMap, HashSet};
use std::path::PathBuf;

use anyhow::Context as _;
use rand::seq::SliceRandom as _;
use rand::SeedableRng as _;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::data::{by_frame, Frames, PairSet, Split};
use super::loss::focal_loss;
use crate::jobs::curate::{is_cross_noise, pair_type_name, CROSS_GOOD_BAD};
use crate::method::tournament::run_tournament;
use crate::model::critic::Critic;

/// Pairwise accuracy overall and by pair type.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct Accuracy {
    pub pairs: usize,
    pub accuracy: f64,
    pub by_type: BTreeMap<String, f64>,
    /// Accuracy on the cross-noise pairs (`cross_good_bad` and `cross_expert_bad`
    /// together); `None` when there are none.
    #[serde(default)]
    pub cross_noise: Option<f64>,
    /// Accuracy on the cross-noise good-bad pairs by mixture element (`"10:3"`): the
    /// first is the setting of the tournaments.
    #[serde(default)]
    pub cross_good_bad_by_mixture: BTreeMap<String, f64>,
    /// Mean focal loss over the pairs.
    pub loss: f64,
}

/// Pairwise accuracy (p >= 0.5 when label is 1) and focal loss of `critic` on `idx`.
pub fn evaluate(
    critic: &Critic,
    frames: &mut Frames,
    pairs: &PairSet,
    idx: &[usize],
    gamma: f64,
    alpha: f64,
) -> anyhow::Result<Accuracy> {
    let pd = critic.config().max_action_dim;
    let mut right = 0usize;
    let mut loss = 0f64;
    let mut by: BTreeMap<&'static str, (usize, usize)> = BTreeMap::new();
    let mut cross = (0usize, 0usize);
    let mut by_mix: BTreeMap<usize, (usize, usize)> = BTreeMap::new();
    for (frame, group) in by_frame(pairs, idx) {
        let (policy, ctx) = frames.context(frame)?;
        let cctx = critic.context(policy, ctx)?;
        for chunk in group.chunks(256) {
            let (a, b, y) = pairs.batch(chunk, pd)?;
            let z = critic.logits_padded(&cctx, &a, &b)?;
            loss += focal_loss(&z, &y, gamma, alpha)?
                .sum_all()?
                .to_scalar::<f32>()? as f64;
            let z = z.to_vec1::<f32>()?;
            for (k, &i) in chunk.iter().enumerate() {
                let ok = (z[k] >= 0.0) == (pairs.label[i] >= 0.5);
                right += ok as usize;
                let e = by.entry(pair_type_name(pairs.kind[i])).or_default();
                e.0 += ok as usize;
                e.1 += 1;
                if is_cross_noise(pairs.kind[i]) {
                    cross.0 += ok as usize;
                    cross.1 += 1;
                }
                if pairs.kind[i] == CROSS_GOOD_BAD {
                    let e = by_mix.entry(pairs.mixture[i]).or_default();
                    e.0 += ok as usize;
                    e.1 += 1;
                }
            }
        }
    }
    let n = idx.len().max(1) as f64;
    Ok(Accuracy {
        pairs: idx.len(),
        accuracy: right as f64 / n,
        by_type: by
            .into_iter()
            .map(|(k, (r, t))| (k.to_string(), r as f64 / t.max(1) as f64))
            .collect(),
        cross_noise: (cross.1 > 0).then(|| cross.0 as f64 / cross.1 as f64),
        cross_good_bad_by_mixture: by_mix
            .into_iter()
            .map(|(m, (r, t))| {
                let name = match pairs.manifest.mixture.get(m) {
                    Some((hi, lo)) => format!("{hi}:{lo}"),
                    None => format!("#{m}"),
                };
                (name, r as f64 / t.max(1) as f64)
            })
            .collect(),
        loss: loss / n,
    })
}

/// Which pairs and frames `eval-critic` scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EvalSplit {
    /// The held-out frames when the critic's `split.json` covers these pairs, else all.
    Auto,
    /// Only the held-out frames (an error without a matching `split.json`).
    Heldout,
    /// Every pair and frame.
    All,
}

/// What `eval-critic` runs.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub model: PathBuf,
    pub tokenizer: Option<PathBuf>,
    pub critic: PathBuf,
    pub pairs: PathBuf,
    /// Candidates per tournament (half good, half bad).
    pub candidates: usize,
    /// Tournaments, over the evaluated frames in turn (each with its own noise).
    pub tournaments: usize,
    pub seed: u64,
    /// Judge each tournament pair in both orders (the `symmetric` of `Act`).
    pub symmetric: bool,
    /// `(good, bad)` Euler steps of the candidates; `None`: the first mixture element.
    pub steps: Option<(usize, usize)>,
    pub split: EvalSplit,
}

impl EvalOptions {
    /// 8 candidates, 128 tournaments (standard error about 0.035 at a rate of 0.8), seed 0,
    /// one-sided judging, the first mixture element's steps, the held-out split when known.
    pub fn new(model: PathBuf, critic: PathBuf, pairs: PathBuf) -> EvalOptions {
        EvalOptions {
            model,
            tokenizer: None,
            critic,
            pairs,
            candidates: 8,
            tournaments: 128,
            seed: 0,
            symmetric: false,
            steps: None,
            split: EvalSplit::Auto,
        }
    }
}

/// What `eval-critic` reports.
#[derive(Debug, Clone, Serialize)]
pub struct EvalSummary {
    /// `heldout` (frames the critic never trained on) or `all`.
    pub split: &'static str,
    /// Frames scored.
    pub frames: usize,
    pub pairs: Accuracy,
    /// The tournaments: how many, over how many frames, candidates each (the first
    /// `candidates / 2` good: `good_steps` Euler steps, the rest bad: `bad_steps`; every
    /// candidate from its own noise, in a seeded random order), and how often a good one won.
    pub tournaments: usize,
    pub tournament_frames: usize,
    pub tournament_candidates: usize,
    pub good_steps: usize,
    pub bad_steps: usize,
    pub tournament_good_wins: usize,
    pub tournament_good_rate: f64,
    pub seed: u64,
    /// Whether the tournaments judged every pair in both orders.
    pub symmetric: bool,
    /// The more-steps-is-better premise at the tournaments' steps.
    pub premise: Premise,
}

impl EvalSummary {
    /// What `eval-critic` prints: the accuracies, the tournament and its setting, the
    /// premise (with a warning when it is weak).
    pub fn lines(&self) -> String {
        let mut out = format!(
            "pairs scored: {} ({} frames, {})\n",
            self.pairs.pairs, self.frames, self.split
        );
        out.push_str(&format!("accuracy: {:.3}\n", self.pairs.accuracy));
        for (kind, acc) in &self.pairs.by_type {
            out.push_str(&format!("{kind} accuracy: {acc:.3}\n"));
        }
        if let Some(acc) = self.pairs.cross_noise {
            out.push_str(&format!("cross-noise accuracy: {acc:.3}\n"));
        }
        for (mix, acc) in &self.pairs.cross_good_bad_by_mixture {
            out.push_str(&format!("cross_good_bad {mix} accuracy: {acc:.3}\n"));
        }
        out.push_str(&format!(
            "tournament good-winner rate: {:.3}\n",
            self.tournament_good_rate
        ));
        out.push_str(&format!(
            "tournament setting: {} tournaments over {} {} frames, {} candidates each ({} good: {} \
             Euler steps, {} bad: {} steps, every one from its own noise, seeded order, seed {}, \
             {} judge), {} good winners\n",
            self.tournaments,
            self.tournament_frames,
            self.split,
            self.tournament_candidates,
            self.tournament_candidates / 2,
            self.good_steps,
            self.tournament_candidates - self.tournament_candidates / 2,
            self.bad_steps,
            self.seed,
            if self.symmetric {
                "symmetric"
            } else {
                "one-sided"
            },
            self.tournament_good_wins
        ));
        let p = &self.premise;
        out.push_str(&format!(
            "premise: the {}-step chunk is at RMS {:.4} and the {}-step one at {:.4} from a \
             {}-step solution of the same noise (ratio {:.2}; the good one closer on {} of {} \
             frames)\n",
            self.good_steps,
            p.good_distance,
            self.bad_steps,
            p.bad_distance,
            p.reference_steps,
            p.ratio,
            p.good_closer,
            p.frames
        ));
        if p.is_weak() {
            out.push_str(&format!(
                "warning: {} Euler steps are hardly better than {} on this checkpoint (ratio >= \
                 {}): the pairs mark step counts more than quality, so a low good-winner rate \
                 says little about the critic\n",
                self.good_steps, self.bad_steps, PREMISE_WEAK_RATIO
            ));
        }
        out
    }
}

/// The premise the curated labels rest on, measured: chunks of `good_steps` and of
/// `bad_steps` Euler steps and one of [`PREMISE_STEPS`], all from the same noise, on up to
/// [`PREMISE_FRAMES`] of the evaluated frames. `good_distance` / `bad_distance`: mean RMS
/// distance (normalized real action dims) of the good and the bad chunk to the many-step
/// one. When the good chunk is hardly closer (`ratio` = good / bad near 1) the labels mark
/// step counts rather than quality, and no critic can be expected to win tournaments.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Premise {
    pub frames: usize,
    pub reference_steps: usize,
    pub good_distance: f64,
    pub bad_distance: f64,
    pub ratio: f64,
    /// Frames where the good chunk is the closer one.
    pub good_closer: usize,
}

/// Euler steps of the premise's reference chunk (the most a request may ask for).
pub const PREMISE_STEPS: usize = 100;
/// Frames the premise is measured on.
pub const PREMISE_FRAMES: usize = 8;
/// From this ratio on the premise is weak: the good steps are hardly better than the bad
/// ones (the shared tiny PI0 reads 0.88-0.89 at 10:3; the tiny PI0.5 and the bench preset
/// about 0.5).
pub const PREMISE_WEAK_RATIO: f64 = 0.8;

impl Premise {
    /// The good steps' chunks are hardly closer than the bad steps' (or nothing could be
    /// compared): the pairs mark step counts more than quality.
    pub fn is_weak(&self) -> bool {
        self.ratio.is_nan() || self.ratio >= PREMISE_WEAK_RATIO
    }
}

/// `len` standard normal values.
fn standard_normal(rng: &mut ChaCha8Rng, len: usize) -> Vec<f32> {
    (0..len)
        .map(|_| rand_distr::Distribution::sample(&rand_distr::StandardNormal, rng))
        .collect()
}

fn premise(
    frames: &mut Frames,
    pool: &[usize],
    (hi, lo): (usize, usize),
    seed: u64,
) -> anyhow::Result<Premise> {
    let len = frames.policy.info().horizon * frames.policy.info().max_action_dim;
    let m = pool.len().min(PREMISE_FRAMES);
    let (mut good, mut bad, mut closer) = (0f64, 0f64, 0usize);
    for k in 0..m {
        let frame = pool[k * pool.len() / m];
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5052_454D_4953_4500 ^ frame as u64);
        let noise = standard_normal(&mut rng, len);
        let (policy, ctx) = frames.context(frame)?;
        let chunk = |steps: usize| -> anyhow::Result<Vec<f32>> {
            Ok(policy.slice_actions(&policy.sample(ctx, &noise, 1, steps)?, 1))
        };
        let reference = chunk(PREMISE_STEPS)?;
        let rms = |x: &[f32]| {
            let ss: f64 = x
                .iter()
                .zip(&reference)
                .map(|(a, b)| ((a - b) as f64).powi(2))
                .sum();
            (ss / x.len() as f64).sqrt()
        };
        let (g, b) = (rms(&chunk(hi)?), rms(&chunk(lo)?));
        good += g;
        bad += b;
        closer += (g < b) as usize;
    }
    let n = m.max(1) as f64;
    let (good, bad) = (good / n, bad / n);
    Ok(Premise {
        frames: m,
        reference_steps: PREMISE_STEPS,
        good_distance: good,
        bad_distance: bad,
        ratio: good / bad,
        good_closer: closer,
    })
}

/// Pairwise accuracy on the pairs of `o.pairs` (the held-out frames when known),
/// tournaments over good and bad candidates on those frames, and the premise.
pub fn evaluate_critic(o: &EvalOptions) -> anyhow::Result<EvalSummary> {
    anyhow::ensure!(o.candidates >= 2, "--candidates must be at least 2");
    let pairs = PairSet::load(&o.pairs)?;
    let mut frames = Frames::open(&o.model, o.tokenizer.clone(), &pairs.manifest)?;
    let critic = Critic::load(&o.critic, &frames.policy)
        .with_context(|| format!("cannot load the critic {}", o.critic.display()))?;
    let split = Split::load(&o.critic)?.filter(|s| s.covers(&pairs.manifest));
    let held: Option<HashSet<usize>> = match (o.split, &split) {
        (EvalSplit::All, _) | (EvalSplit::Auto, None) => None,
        (_, Some(s)) => Some(s.heldout_frames.iter().copied().collect()),
        (EvalSplit::Heldout, None) => anyhow::bail!(
            "--split heldout: {} records no training split of the pairs {} (split.json)",
            o.critic.display(),
            o.pairs.display()
        ),
    };
    if o.split == EvalSplit::Auto && held.is_none() {
        tracing::warn!(
            "{} records no split of these pairs: scoring every pair, trained-on frames included",
            o.critic.display()
        );
    }
    let pool: Vec<usize> = pairs
        .manifest
        .frames
        .iter()
        .copied()
        .filter(|f| held.as_ref().is_none_or(|h| h.contains(f)))
        .collect();
    anyhow::ensure!(!pool.is_empty(), "no frames to evaluate");
    let in_pool: HashSet<usize> = pool.iter().copied().collect();
    let idx: Vec<usize> = (0..pairs.len())
        .filter(|&i| in_pool.contains(&pairs.frame[i]))
        .collect();
    let acc = evaluate(&critic, &mut frames, &pairs, &idx, 2.0, 0.5)?;
    let (hi, lo) = match o.steps {
        Some(steps) => steps,
        None => *pairs
            .manifest
            .mixture
            .first()
            .context("the manifest has no mixture")?,
    };
    let info = frames.policy.info().clone();
    let (h, pd, ad) = (info.horizon, info.max_action_dim, info.action_dim);
    let mut good_wins = 0usize;
    let bar = crate::jobs::progress(o.tournaments as u64, "tournaments");
    for t in 0..o.tournaments {
        let frame = pool[t % pool.len()];
        let mut rng =
            ChaCha8Rng::seed_from_u64(o.seed ^ (t as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let n = o.candidates;
        let noise = standard_normal(&mut rng, n * h * pd);
        let (policy, ctx) = frames.context(frame)?;
        let half = n / 2;
        let good = policy.slice_actions(
            &policy.sample(ctx, &noise[..half * h * pd], half, hi)?,
            half,
        );
        let bad = policy.slice_actions(
            &policy.sample(ctx, &noise[half * h * pd..], n - half, lo)?,
            n - half,
        );
        // Candidates in a seeded random order; `order[c].0` says whether c is a good one.
        let mut order: Vec<(bool, usize)> = (0..half)
            .map(|i| (true, i))
            .chain((0..n - half).map(|i| (false, i)))
            .collect();
        order.shuffle(&mut rng);
        let chunk = |&(g, i): &(bool, usize)| -> Vec<f32> {
            let src = if g { &good } else { &bad };
            src[i * h * ad..(i + 1) * h * ad].to_vec()
        };
        let chunks: Vec<Vec<f32>> = order.iter().map(chunk).collect();
        let cctx = critic.context(policy, ctx)?;
        let result = run_tournament(n, |round| {
            let a: Vec<f32> = round.iter().flat_map(|&(x, _)| chunks[x].clone()).collect();
            let b: Vec<f32> = round.iter().flat_map(|&(_, y)| chunks[y].clone()).collect();
            critic.compare(&cctx, &a, &b, round.len(), o.symmetric)
        })?;
        good_wins += order[result.winner].0 as usize;
        bar.inc(1);
        bar.set_message(format!("good wins {good_wins}/{}", t + 1));
    }
    bar.finish();
    let premise = premise(&mut frames, &pool, (hi, lo), o.seed)?;
    Ok(EvalSummary {
        split: if held.is_some() { "heldout" } else { "all" },
        frames: pool.len(),
        pairs: acc,
        tournaments: o.tournaments,
        tournament_frames: pool.len().min(o.tournaments),
        tournament_candidates: o.candidates,
        good_steps: hi,
        bad_steps: lo,
        tournament_good_wins: good_wins,
        tournament_good_rate: good_wins as f64 / o.tournaments.max(1) as f64,
        seed: o.seed,
        symmetric: o.symmetric,
        premise,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_report_warns_when_the_good_steps_are_hardly_better() {
        let summary = |good: f64, bad: f64| EvalSummary {
            split: "heldout",
            frames: 14,
            pairs: Default::default(),
            tournaments: 128,
            tournament_frames: 14,
            tournament_candidates: 8,
            good_steps: 10,
            bad_steps: 3,
            tournament_good_wins: 80,
            tournament_good_rate: 0.625,
            seed: 0,
            symmetric: false,
            premise: Premise {
                frames: 8,
                reference_steps: 100,
                good_distance: good,
                bad_distance: bad,
                ratio: good / bad,
                good_closer: 8,
            },
        };
        let lines = summary(0.0906, 0.1018).lines();
        assert!(
            lines.contains("tournament good-winner rate: 0.625\n"),
            "{lines}"
        );
        assert!(
            lines.contains("the 10-step chunk is at RMS 0.0906 and the 3-step one at 0.1018"),
            "{lines}"
        );
        assert!(lines.contains("(ratio 0.89;"), "{lines}");
        assert!(
            lines.contains("warning: 10 Euler steps are hardly better than 3"),
            "{lines}"
        );
        let lines = summary(0.15, 0.30).lines();
        assert!(!lines.contains("warning"), "{lines}");
        // No distance to compare (a degenerate checkpoint): warned, not silent.
        assert!(summary(0.0, 0.0).lines().contains("warning"));
    }
}
