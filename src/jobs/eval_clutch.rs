//! `vla-attc eval-clutch`: the paper's clutch tables, offline. Does deliberation help on a
//! dataset, at which percentile, with how many candidates, with which selector, at what
//! cost -- before a robot moves.
//!
//! Per evaluated frame (held-out frames of the critic when its `split.json` names this
//! dataset, a seeded choice of `frames` of them): the NEVER chunk, and for every setting
//! (selector x percentile x candidates) the chunk AUTO would answer, each against the
//! frame's expert chunk (normalized actions, real dims, the dataset's pad mask respected):
//! MSE and DTW, whether the clutch deliberated, and the cost in ms from the server's own
//! `Timing` (prefill, samples, critic).
//!
//! One prefill per frame serves every setting, through the same `Engine` calls a server
//! makes: NEVER is `Sample(1)` of the frame's seed (noise row 0), the clutch's first draw is
//! `Sample(2)` (rows 0..2; its DTW is the uncertainty `U`), and a setting with N
//! candidates deliberates by the clutch's own rule (`clutch::auto_deliberates`: `U > tau_p`,
//! the calibration's threshold at its percentile) over rows 0..2 and rows 2..N drawn in one
//! batch, the clutch's own noise rows (`clutch::deliberation_noise`; one extra draw per
//! candidate count, shared by all percentiles and selectors). The critic's tournament runs
//! round by round through `Compare` on that context; MEDOID is the server's function;
//! RANDOM (the baseline showing what a selector adds) picks a seeded random candidate.
//! So every chunk is what `Act` (AUTO, that percentile, N, selector, the frame's seed)
//! answers -- the tests check it against `Engine::act` -- and the ms of a setting is
//! prefill + first draw (+ its extra draw and selection when it deliberates).
//!
//! The critic's per-context features are built once per context; a setting's critic time
//! includes that build (measured once per frame), as each `Act` pays it.
//!
//! Invariant: the same model, critic, calibration, dataset, frames and seed give the same
//! numbers except the timings. A Ctrl-C stops after the frame in progress and reports the
//! frames done.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;
use rand::seq::SliceRandom as _;
use rand::{Rng as _, SeedableRng as _};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::train::{data::same_path, Split};
use super::Interrupt;
use crate::engine::clutch::{auto_deliberates, deliberation_noise};
use crate::engine::{
    Caller, ChunkInput, CompareOutput, CompareRequest, ContextId, CriticSource, Engine,
    EngineConfig, NoiseSpec, PlainNames, PrefillRequest, SampleOutput, SampleRequest,
};
use crate::method::calibration::{valid_percentile, Calibration, PERCENTILE_RULE};
use crate::method::dtw::{dtw_distance, medoid};
use crate::method::tournament::Bracket;
use crate::model::processor::Normalizers;

/// How a deliberating setting picks its chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum EvalSelector {
    /// The critic's tournament (needs `--critic`).
    Critic,
    /// The least summed DTW to the others.
    Medoid,
    /// A seeded random candidate: what any selector must beat.
    Random,
}

impl EvalSelector {
    pub fn as_str(&self) -> &'static str {
        match self {
            EvalSelector::Critic => "critic",
            EvalSelector::Medoid => "medoid",
            EvalSelector::Random => "random",
        }
    }

    pub fn parse(s: &str) -> Result<EvalSelector, String> {
        match s.trim() {
            "critic" => Ok(EvalSelector::Critic),
            "medoid" => Ok(EvalSelector::Medoid),
            "random" => Ok(EvalSelector::Random),
            other => Err(format!("`{other}`: expected critic, medoid or random")),
        }
    }
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalClutchOptions {
    pub model: PathBuf,
    pub tokenizer: Option<PathBuf>,
    pub placement: crate::model::Placement,
    /// The critic (needed for the `critic` selector); its `split.json` names the frames
    /// it never trained on.
    pub critic: Option<PathBuf>,
    pub calibration: PathBuf,
    pub dataset: PathBuf,
    pub renames: Vec<String>,
    /// Frames to evaluate (a seeded choice among the held-out ones); `None`: all of them.
    pub frames: Option<usize>,
    pub percentiles: Vec<f32>,
    pub candidates: Vec<usize>,
    pub selectors: Vec<EvalSelector>,
    /// The candidate count of the percentile sweep (`None`: 16 if listed, else the largest).
    pub at_candidates: Option<usize>,
    /// The percentile of the candidate sweep (`None`: 80 if listed, else the largest).
    pub at_percentile: Option<f32>,
    /// Euler steps (`None`: the calibration's, which AUTO's threshold was measured with).
    pub steps: Option<usize>,
    pub seed: u64,
}

impl EvalClutchOptions {
    /// The paper's sweeps: percentiles 0, 40, 60, 80, 95 at N = 16; N = 2, 4, 8, 16 at the
    /// 80th percentile; critic, medoid and random selectors.
    pub fn new(
        model: PathBuf,
        critic: Option<PathBuf>,
        calibration: PathBuf,
        dataset: PathBuf,
    ) -> EvalClutchOptions {
        EvalClutchOptions {
            model,
            tokenizer: None,
            placement: Default::default(),
            critic,
            calibration,
            dataset,
            renames: Vec::new(),
            frames: None,
            percentiles: vec![0.0, 40.0, 60.0, 80.0, 95.0],
            candidates: vec![2, 4, 8, 16],
            selectors: vec![
                EvalSelector::Critic,
                EvalSelector::Medoid,
                EvalSelector::Random,
            ],
            at_candidates: None,
            at_percentile: None,
            steps: None,
            seed: 0,
        }
    }
}

/// One setting: AUTO with this selector, percentile and candidate count.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Setting {
    pub selector: EvalSelector,
    pub percentile: f32,
    pub candidates: usize,
    /// The calibration's threshold at `percentile`.
    pub threshold: f32,
}

/// Mean and median of a per-frame value.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Stat {
    pub mean: f64,
    pub median: f64,
}

impl Stat {
    fn of(v: &[f64]) -> Stat {
        if v.is_empty() {
            return Stat::default();
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let n = s.len();
        let median = if n % 2 == 1 {
            s[n / 2]
        } else {
            0.5 * (s[n / 2 - 1] + s[n / 2])
        };
        Stat {
            mean: v.iter().sum::<f64>() / n as f64,
            median,
        }
    }
}

/// A setting's numbers over the evaluated frames.
#[derive(Debug, Clone, Serialize)]
pub struct SettingResult {
    #[serde(flatten)]
    pub setting: Setting,
    /// In which sweeps it appears: `percentile`, `candidates` or both.
    pub sweeps: Vec<&'static str>,
    pub frames: usize,
    /// Against the expert chunk: MSE and DTW of normalized actions over its valid steps.
    pub mse: Stat,
    pub dtw: Stat,
    /// Fraction of frames where the clutch deliberated (`U > threshold`).
    pub deliberation_rate: f64,
    /// ms per step from the server's `Timing` (prefill + samples + selection).
    pub ms_per_step: Stat,
    /// Fraction of all frames whose chunk has a lower MSE than NEVER's (only a
    /// deliberating step can differ), and the same among the deliberating frames.
    pub improved: f64,
    pub improved_when_deliberating: Option<f64>,
    /// Fraction of all frames with a higher MSE than NEVER's.
    pub worsened: f64,
    /// Lower DTW than NEVER's.
    pub improved_dtw: f64,
}

/// NEVER's numbers.
#[derive(Debug, Clone, Serialize)]
pub struct NeverResult {
    pub frames: usize,
    pub mse: Stat,
    pub dtw: Stat,
    pub ms_per_step: Stat,
}

/// One setting on one frame.
#[derive(Debug, Clone, Serialize)]
pub struct FrameSetting {
    pub triggered: bool,
    /// The chosen candidate (0 when not deliberating).
    pub winner: usize,
    pub mse: f64,
    pub dtw: f64,
    pub ms: f64,
}

/// One evaluated frame.
#[derive(Debug, Clone, Serialize)]
pub struct FrameResult {
    pub frame: usize,
    /// The noise seed of every setting on this frame (AUTO's `seed`).
    pub seed: u64,
    pub uncertainty: f32,
    /// Steps of the expert chunk that are not padding.
    pub valid_steps: usize,
    pub never_mse: f64,
    pub never_dtw: f64,
    pub never_ms: f64,
    /// In the order of [`EvalClutchReport::settings`].
    pub settings: Vec<FrameSetting>,
}

/// Everything `eval-clutch` measured (`--json`).
#[derive(Debug, Clone, Serialize)]
pub struct EvalClutchReport {
    pub model: String,
    pub critic: Option<PathBuf>,
    pub calibration: PathBuf,
    pub dataset: PathBuf,
    /// `heldout` (frames the critic never trained on) or `all`.
    pub frame_pool: &'static str,
    pub frames_planned: usize,
    pub frames: usize,
    pub interrupted: bool,
    pub steps: usize,
    pub seed: u64,
    /// The percentile sweep's candidate count and the candidate sweep's percentile.
    pub at_candidates: usize,
    pub at_percentile: f32,
    pub never: NeverResult,
    pub settings: Vec<SettingResult>,
    pub per_frame: Vec<FrameResult>,
    pub seconds: f64,
}

/// The noise seed AUTO gets for frame `frame` (global index) in an evaluation with `seed`.
pub fn frame_seed(seed: u64, frame: usize) -> u64 {
    super::curate::noise_seed(seed ^ 0xE7A1_C1C7_0000_0000, frame, 0)
}

/// MSE of `chunk` against `expert` (`[H, d]`) over the steps where `pad` is false.
pub fn masked_mse(chunk: &[f32], expert: &[f32], pad: &[bool], d: usize) -> f64 {
    let (mut sum, mut n) = (0f64, 0usize);
    for (t, &p) in pad.iter().enumerate() {
        if p {
            continue;
        }
        for k in t * d..(t + 1) * d {
            sum += f64::from(chunk[k] - expert[k]).powi(2);
        }
        n += d;
    }
    if n == 0 {
        0.0
    } else {
        sum / n as f64
    }
}

/// DTW (the clutch's distance) of `chunk` against `expert` over the valid steps only.
pub fn masked_dtw(chunk: &[f32], expert: &[f32], pad: &[bool], d: usize) -> f64 {
    let keep = |x: &[f32]| -> Vec<f32> {
        x.chunks_exact(d)
            .zip(pad)
            .filter(|(_, &p)| !p)
            .flat_map(|(row, _)| row.to_vec())
            .collect()
    };
    f64::from(dtw_distance(&keep(chunk), &keep(expert), d))
}

fn ms(us: u64) -> f64 {
    us as f64 / 1000.0
}

/// The settings of the two sweeps, each with the sweeps it belongs to.
fn settings(
    o: &EvalClutchOptions,
    cal: &Calibration,
    at_n: usize,
    at_p: f32,
) -> Vec<(Setting, Vec<&'static str>)> {
    let mut out: Vec<(Setting, Vec<&'static str>)> = Vec::new();
    for &selector in &o.selectors {
        let mut add = |p: f32, n: usize, sweep: &'static str| {
            if let Some((_, sweeps)) = out
                .iter_mut()
                .find(|(s, _)| s.selector == selector && s.percentile == p && s.candidates == n)
            {
                sweeps.push(sweep);
                return;
            }
            out.push((
                Setting {
                    selector,
                    percentile: p,
                    candidates: n,
                    threshold: cal.threshold_at(p),
                },
                vec![sweep],
            ));
        };
        for &p in &o.percentiles {
            add(p, at_n, "percentile");
        }
        for &n in &o.candidates {
            add(at_p, n, "candidates");
        }
    }
    out
}

/// Runs the evaluation; on Ctrl-C reports the frames done.
pub async fn run(o: &EvalClutchOptions, stop: &Interrupt) -> anyhow::Result<EvalClutchReport> {
    let start = Instant::now();
    anyhow::ensure!(!o.percentiles.is_empty(), "--percentiles is empty");
    anyhow::ensure!(!o.candidates.is_empty(), "--candidates is empty");
    anyhow::ensure!(!o.selectors.is_empty(), "--selectors is empty");
    for &p in &o.percentiles {
        anyhow::ensure!(valid_percentile(p), "--percentiles {p}: {PERCENTILE_RULE}");
    }
    let with_critic = o.selectors.contains(&EvalSelector::Critic);
    anyhow::ensure!(
        !with_critic || o.critic.is_some(),
        "--selectors critic needs --critic DIR (or leave critic out of --selectors)"
    );
    let cal = Calibration::load(&o.calibration)
        .with_context(|| format!("cannot read the calibration {}", o.calibration.display()))?;
    let model = super::calibrate::model_identity(&o.model)?;
    if !cal.model.contains(&super::model_hash(&o.model)?) {
        tracing::warn!(
            calibration = %cal.model,
            model = %model,
            "the calibration was measured on another model; its thresholds may not fit"
        );
    }
    let config = EngineConfig {
        calibration: Some(cal.clone()),
        critic: o
            .critic
            .clone()
            .filter(|_| with_critic)
            .map(CriticSource::Dir),
        ..EngineConfig::default()
    };
    let super::Opened {
        engine,
        info,
        dataset,
        cameras,
    } = super::open_with(
        &o.model,
        crate::model::LoadOptions {
            tokenizer: o.tokenizer.clone(),
            placement: o.placement.clone(),
        },
        &o.dataset,
        &o.renames,
        true,
        config,
    )
    .await?;
    let max = engine.info().limits.max_candidates;
    for &n in &o.candidates {
        anyhow::ensure!(
            (2..=max).contains(&n),
            "--candidates {n}: must be in 2..={max}"
        );
    }
    let at_n = o.at_candidates.unwrap_or_else(|| {
        if o.candidates.contains(&16) {
            16
        } else {
            *o.candidates.iter().max().expect("checked non-empty")
        }
    });
    anyhow::ensure!(
        (2..=max).contains(&at_n),
        "--at-candidates {at_n}: must be in 2..={max}"
    );
    let at_p = o.at_percentile.unwrap_or_else(|| {
        if o.percentiles.contains(&80.0) {
            80.0
        } else {
            o.percentiles.iter().copied().fold(0.0, f32::max)
        }
    });
    anyhow::ensure!(
        valid_percentile(at_p),
        "--at-percentile {at_p}: {PERCENTILE_RULE}"
    );
    let steps = o.steps.unwrap_or(cal.steps as usize);
    if steps != cal.steps as usize {
        tracing::warn!(
            steps,
            calibration_steps = cal.steps,
            "--steps differs from the calibration's: its thresholds were measured with other samples"
        );
    }
    let norms = Normalizers::load(&o.model, info.state_dim, info.action_dim)
        .with_context(|| format!("cannot load the normalizers of {}", o.model.display()))?;
    let (h, d, pd) = (info.horizon, info.action_dim, info.max_action_dim);
    let len = h * d;

    // The frames: the critic's held-out ones when it records a split of this dataset.
    let split = match &o.critic {
        Some(dir) => Split::load(dir)?.filter(|s| same_path(&s.dataset, &o.dataset)),
        None => None,
    };
    let (mut pool, frame_pool): (Vec<usize>, &'static str) = match &split {
        Some(s) => {
            let trained: BTreeSet<usize> = s.train_frames.iter().copied().collect();
            (
                (0..dataset.len())
                    .filter(|f| !trained.contains(f))
                    .collect(),
                "heldout",
            )
        }
        None => {
            if o.critic.is_some() {
                tracing::warn!(
                    "the critic records no training split of this dataset (split.json): \
                     evaluating on all frames, trained-on ones included"
                );
            }
            ((0..dataset.len()).collect(), "all")
        }
    };
    anyhow::ensure!(!pool.is_empty(), "no frames to evaluate");
    pool.shuffle(&mut ChaCha8Rng::seed_from_u64(o.seed ^ 0xF4A3_E5E1));
    pool.truncate(o.frames.unwrap_or(pool.len()));
    pool.sort_unstable();

    let plan = settings(o, &cal, at_n, at_p);
    let caller = Caller::default();
    let bar = super::progress(pool.len() as u64, "eval-clutch");
    let mut per_frame: Vec<FrameResult> = Vec::with_capacity(pool.len());
    for &i in &pool {
        if stop.is_set() {
            break;
        }
        let fail = || format!("frame {i}");
        let seed = frame_seed(o.seed, i);
        let (expert_raw, pad) = dataset.action_chunk(i, h).with_context(fail)?;
        let expert = norms.action.normalize(&expert_raw);
        let obs = dataset.observation(i, &cameras).with_context(fail)?;
        let req = PrefillRequest::new(obs, engine.info(), &PlainNames).with_context(fail)?;
        let pre = engine.prefill(req, &caller).await.with_context(fail)?;
        let id = pre.context_id.clone();
        let prefill_us = pre.timing.prefill_us;
        let sample = |n: usize, noise: NoiseSpec| {
            let (engine, id, caller) = (engine.clone(), id.clone(), caller.clone());
            async move {
                let req = SampleRequest::new(id, n, steps, noise, engine.info(), &PlainNames)?;
                engine.sample(req, &caller).await
            }
        };
        let never = sample(1, NoiseSpec::Seed(seed)).await.with_context(fail)?;
        let first = sample(2, NoiseSpec::Seed(seed)).await.with_context(fail)?;
        let u = first.uncertainty;

        // Which candidate counts some setting deliberates with on this frame.
        let needed: BTreeSet<usize> = plan
            .iter()
            .filter(|(s, _)| auto_deliberates(u, s.threshold))
            .map(|(s, _)| s.candidates)
            .collect();
        // Rows 2..N of the frame's noise stream, one batch per N as AUTO draws them.
        let mut cands: HashMap<usize, (Vec<f32>, Vec<f32>, u64)> = HashMap::new();
        for &n in &needed {
            let (mut normalized, mut real) =
                (first.normalized.values.clone(), first.chunks.values.clone());
            let mut us = 0;
            if n > 2 {
                let rows = deliberation_noise(seed, n, h, pd);
                let SampleOutput {
                    chunks,
                    normalized: extra,
                    timing,
                    ..
                } = sample(n - 2, NoiseSpec::explicit(n - 2, h, pd, rows))
                    .await
                    .with_context(fail)?;
                normalized.extend(extra.values);
                real.extend(chunks.values);
                us = timing.sample_us;
            }
            cands.insert(n, (normalized, real, us));
        }

        // Winners per (selector, N), with the time the selection took (in us).
        let mut winners: HashMap<(EvalSelector, usize), (usize, u64)> = HashMap::new();
        let mut critic_build_us = None;
        for &n in &needed {
            let (normalized, real, _) = &cands[&n];
            for &sel in &o.selectors {
                let picked = match sel {
                    EvalSelector::Medoid => {
                        let t = Instant::now();
                        let chunks: Vec<&[f32]> = normalized.chunks_exact(len).collect();
                        let w = medoid(&chunks, d);
                        (w, t.elapsed().as_micros() as u64)
                    }
                    EvalSelector::Random => {
                        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ ((n as u64) << 48));
                        (rng.random_range(0..n), 0)
                    }
                    EvalSelector::Critic => {
                        // The critic's per-context features: built by the first Compare on
                        // this context; its time is charged to every critic setting.
                        if critic_build_us.is_none() {
                            let out =
                                compare(&engine, &id, &real[..len], &real[len..2 * len], &caller)
                                    .await
                                    .with_context(fail)?;
                            critic_build_us = Some(out.timing.critic_us);
                        }
                        let (w, us) = critic_tournament(&engine, &id, real, n, len, &caller)
                            .await
                            .with_context(fail)?;
                        (w, us + critic_build_us.unwrap_or(0))
                    }
                };
                winners.insert((sel, n), picked);
            }
        }
        if let Ok(id) = ContextId::new(id, &PlainNames) {
            let _ = engine.release(&id, &caller).await;
        }

        let never_chunk = &never.normalized.values[..len];
        let never_mse = masked_mse(never_chunk, &expert, &pad, d);
        let never_dtw = masked_dtw(never_chunk, &expert, &pad, d);
        let base_us = prefill_us + first.timing.sample_us;
        let mut rows = Vec::with_capacity(plan.len());
        for (s, _) in &plan {
            let triggered = auto_deliberates(u, s.threshold);
            let (chunk, winner, us) = if triggered {
                let (normalized, _, draw_us) = &cands[&s.candidates];
                let (w, sel_us) = winners[&(s.selector, s.candidates)];
                (
                    &normalized[w * len..(w + 1) * len],
                    w,
                    base_us + draw_us + sel_us,
                )
            } else {
                (&first.normalized.values[..len], 0, base_us)
            };
            rows.push(FrameSetting {
                triggered,
                winner,
                mse: masked_mse(chunk, &expert, &pad, d),
                dtw: masked_dtw(chunk, &expert, &pad, d),
                ms: ms(us),
            });
        }
        per_frame.push(FrameResult {
            frame: i,
            seed,
            uncertainty: u,
            valid_steps: pad.iter().filter(|&&p| !p).count(),
            never_mse,
            never_dtw,
            never_ms: ms(prefill_us + never.timing.sample_us),
            settings: rows,
        });
        bar.inc(1);
        bar.set_message(format!("frame {i}, U {u:.4}"));
    }
    bar.finish();
    let done = per_frame.len();
    let col = |f: &dyn Fn(&FrameResult) -> f64| -> Vec<f64> { per_frame.iter().map(f).collect() };
    let never = NeverResult {
        frames: done,
        mse: Stat::of(&col(&|r| r.never_mse)),
        dtw: Stat::of(&col(&|r| r.never_dtw)),
        ms_per_step: Stat::of(&col(&|r| r.never_ms)),
    };
    let frac = |n: usize, of: usize| if of == 0 { 0.0 } else { n as f64 / of as f64 };
    let settings = plan
        .iter()
        .enumerate()
        .map(|(k, (s, sweeps))| {
            let rows: Vec<(&FrameResult, &FrameSetting)> =
                per_frame.iter().map(|r| (r, &r.settings[k])).collect();
            let vals = |f: &dyn Fn(&FrameSetting) -> f64| -> Vec<f64> {
                rows.iter().map(|(_, x)| f(x)).collect()
            };
            let delib = rows.iter().filter(|(_, x)| x.triggered).count();
            let better = rows.iter().filter(|(r, x)| x.mse < r.never_mse).count();
            let better_delib = rows
                .iter()
                .filter(|(r, x)| x.triggered && x.mse < r.never_mse)
                .count();
            SettingResult {
                setting: *s,
                sweeps: sweeps.clone(),
                frames: done,
                mse: Stat::of(&vals(&|x| x.mse)),
                dtw: Stat::of(&vals(&|x| x.dtw)),
                deliberation_rate: frac(delib, done),
                ms_per_step: Stat::of(&vals(&|x| x.ms)),
                improved: frac(better, done),
                improved_when_deliberating: (delib > 0).then(|| frac(better_delib, delib)),
                worsened: frac(
                    rows.iter().filter(|(r, x)| x.mse > r.never_mse).count(),
                    done,
                ),
                improved_dtw: frac(
                    rows.iter().filter(|(r, x)| x.dtw < r.never_dtw).count(),
                    done,
                ),
            }
        })
        .collect();
    Ok(EvalClutchReport {
        model,
        critic: o.critic.clone(),
        calibration: o.calibration.clone(),
        dataset: o.dataset.clone(),
        frame_pool,
        frames_planned: pool.len(),
        frames: done,
        interrupted: done < pool.len(),
        steps,
        seed: o.seed,
        at_candidates: at_n,
        at_percentile: at_p,
        never,
        settings,
        per_frame,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// One one-sided `Compare` of the pairs `a[k]` vs `b[k]` (real-unit chunks, row-major) on a
/// stored context, through the engine's own request check.
async fn compare(
    engine: &Engine,
    id: &str,
    a: &[f32],
    b: &[f32],
    caller: &Caller,
) -> anyhow::Result<CompareOutput> {
    let p = &engine.info().policy;
    let (horizon, action_dim) = (p.horizon, p.action_dim);
    let chunk = |values: &[f32]| ChunkInput {
        horizon,
        action_dim,
        values: values.to_vec(),
    };
    let len = horizon * action_dim;
    let pairs = a
        .chunks_exact(len)
        .zip(b.chunks_exact(len))
        .map(|(x, y)| (Some(chunk(x)), Some(chunk(y))))
        .collect();
    let req = CompareRequest::new(id.to_string(), pairs, false, engine.info(), &PlainNames)?;
    Ok(engine.compare(req, caller).await?)
}

/// The server's tournament over `n` real-unit candidates on a stored context, each round
/// one `Compare`; the winner and the critic's time (us) from the server's `Timing`. Async
/// all the way (no blocking on the runtime), so it runs on any tokio runtime.
async fn critic_tournament(
    engine: &Engine,
    id: &str,
    real: &[f32],
    n: usize,
    len: usize,
    caller: &Caller,
) -> anyhow::Result<(usize, u64)> {
    let candidates: Vec<&[f32]> = real.chunks_exact(len).collect();
    let mut bracket = Bracket::new(n);
    let mut us = 0u64;
    loop {
        if let Some(r) = bracket.result() {
            return Ok((r.winner, us));
        }
        let round = bracket.pairs();
        let (a, b) = bracket
            .sides(&candidates)
            .with_context(|| format!("a round names a candidate beyond the {n} drawn"))?;
        let out = compare(engine, id, &a, &b, caller).await?;
        anyhow::ensure!(
            out.p.len() == round.len(),
            "Compare answered {} probabilities for {} pairs",
            out.p.len(),
            round.len()
        );
        us += out.timing.critic_us;
        bracket.play(&out.p);
    }
}

impl EvalClutchReport {
    /// The tables in the paper's layout: rows = settings, columns = error, deliberation
    /// rate, ms per step; one table per sweep, NEVER first.
    pub fn tables(&self) -> String {
        let mut out = String::new();
        out.push_str(&format!(
            "eval-clutch: {} frames ({}{}), {} Euler steps, seed {}; errors against the expert \
             chunk (normalized actions, valid steps)\n",
            self.frames,
            self.frame_pool,
            if self.interrupted {
                ", interrupted"
            } else {
                ""
            },
            self.steps,
            self.seed
        ));
        for (sweep, title) in [
            (
                "percentile",
                format!("percentile sweep (N = {})", self.at_candidates),
            ),
            (
                "candidates",
                format!("candidate sweep (p{})", fmt_p(self.at_percentile)),
            ),
        ] {
            out.push('\n');
            out.push_str(&title);
            out.push('\n');
            out.push_str(&format!(
                "{:<8} {:>6} {:>4} {:>9} {:>10} {:>10} {:>10} {:>10} {:>6} {:>9} {:>9}\n",
                "selector",
                "pct",
                "N",
                "threshold",
                "MSE mean",
                "MSE med",
                "DTW mean",
                "DTW med",
                "rate",
                "improved",
                "ms/step"
            ));
            out.push_str(&format!(
                "{:<8} {:>6} {:>4} {:>9} {:>10.5} {:>10.5} {:>10.4} {:>10.4} {:>6.2} {:>9} {:>9.2}\n",
                "NEVER",
                "-",
                1,
                "-",
                self.never.mse.mean,
                self.never.mse.median,
                self.never.dtw.mean,
                self.never.dtw.median,
                0.0,
                "-",
                self.never.ms_per_step.mean
            ));
            let mut by: BTreeMap<(EvalSelector, u32, usize), &SettingResult> = BTreeMap::new();
            for r in self.settings.iter().filter(|r| r.sweeps.contains(&sweep)) {
                let key = (
                    r.setting.selector,
                    (r.setting.percentile * 100.0) as u32,
                    r.setting.candidates,
                );
                by.insert(key, r);
            }
            for r in by.values() {
                out.push_str(&format!(
                    "{:<8} {:>6} {:>4} {:>9.4} {:>10.5} {:>10.5} {:>10.4} {:>10.4} {:>6.2} {:>9.2} {:>9.2}\n",
                    r.setting.selector.as_str(),
                    format!("p{}", fmt_p(r.setting.percentile)),
                    r.setting.candidates,
                    r.setting.threshold,
                    r.mse.mean,
                    r.mse.median,
                    r.dtw.mean,
                    r.dtw.median,
                    r.deliberation_rate,
                    r.improved,
                    r.ms_per_step.mean
                ));
            }
        }
        out.push_str(
            "\nrate: fraction of steps that deliberated (U > threshold); improved: fraction of \
             frames whose chunk has a lower MSE than NEVER's; ms/step: prefill + samples + \
             selection, from the server's Timing (mean)\n",
        );
        out
    }
}

fn fmt_p(p: f32) -> String {
    if p.fract() == 0.0 {
        format!("{}", p as u32)
    } else {
        format!("{p}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_errors_skip_the_padding() {
        // Two steps of 2 dims; the second is padding.
        let expert = [0.0, 0.0, 5.0, 5.0];
        let chunk = [1.0, 3.0, -9.0, 9.0];
        let pad = [false, true];
        assert_eq!(masked_mse(&chunk, &expert, &pad, 2), (1.0 + 9.0) / 2.0);
        assert_eq!(masked_mse(&chunk, &expert, &[false, false], 2), {
            (1.0 + 9.0 + 196.0 + 16.0) / 4.0
        });
        let one = masked_dtw(&chunk, &expert, &pad, 2);
        assert!((one - f64::from(dtw_distance(&chunk[..2], &expert[..2], 2))).abs() < 1e-9);
        assert_eq!(masked_mse(&chunk, &expert, &[true, true], 2), 0.0);
    }

    #[test]
    fn stats_are_mean_and_median() {
        let s = Stat::of(&[3.0, 1.0, 2.0, 10.0]);
        assert_eq!((s.mean, s.median), (4.0, 2.5));
        let s = Stat::of(&[3.0, 1.0, 2.0]);
        assert_eq!(s.median, 2.0);
        assert_eq!(Stat::of(&[]), Stat::default());
    }

    #[test]
    fn frame_seeds_differ_by_frame_and_seed() {
        assert_ne!(frame_seed(0, 1), frame_seed(0, 2));
        assert_ne!(frame_seed(0, 1), frame_seed(1, 1));
        assert_eq!(frame_seed(3, 7), frame_seed(3, 7));
    }
}
