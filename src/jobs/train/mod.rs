//! `vla-attc train-critic` and `vla-attc eval-critic`: the Relative Action Critic trained on
//! curated preference pairs (`docs/MODEL.md#relative-action-critic`), the base model frozen.
//!
//! Data flow per step: a batch of pairs drawn from the training frames (seeded by the run
//! seed and the step, so a resumed run draws the same batches) -> grouped by frame -> each
//! frame's prefix context (prefilled once with its hidden states, frozen, cached) -> the
//! critic built from the trainable variables: the query tokens run through the frozen VLM
//! layers (the gradient reaches them through those layers), per-layer K/V, pair logits ->
//! binary focal loss -> backward -> global-norm clipping -> AdamW (warm-up, cosine decay).
//!
//! Invariants: only the critic's tensors (queries included) are variables, the base model
//! never changes; a checkpoint holds the critic (loadable by `serve --critic`), the AdamW
//! moments and the step, and `resume` continues from exactly there; held-out pairs come
//! from frames never trained on.
//!
//! One concern per file: [`data`] (pairs, frames and their contexts, the split),
//! [`optim`] (AdamW, the schedule, clipping), [`loss`] (focal loss), [`checkpoint`]
//! (variables, checkpoints, resume), [`eval`] (pairwise accuracy, tournaments, eval-critic),
//! `options` (`TrainOptions`, the paper's defaults); here the training loop.
//!
//! Ablations (`--ablate gate|action-diff|queries`, the paper's RAC variants) are made when
//! the random initial critic is written and recorded in its `config.json`, so every loader
//! (eval-critic, eval-clutch, serve) builds the same ablated critic.

pub mod checkpoint;
pub mod data;
pub mod eval;
pub mod loss;
pub mod optim;
mod options;

use std::collections::HashSet;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;
use candle_core::Tensor;
use rand::seq::SliceRandom as _;
use rand::{Rng as _, SeedableRng as _};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use checkpoint::{latest_checkpoint, Params, TrainerState};
pub use data::{split_frames, Frames, PairSet, Split, SPLIT_FILE};
pub use eval::{evaluate, evaluate_critic, Accuracy, EvalOptions, EvalSplit, EvalSummary, Premise};
pub use loss::focal_loss;
pub use optim::{clip_global_norm, AdamW, AdamWConfig, Schedule};
pub use options::TrainOptions;

use super::Interrupt;
use crate::model::critic::{Ablation, Critic};
use data::by_frame;

/// One logged step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LogPoint {
    pub step: usize,
    pub loss: f64,
    pub lr: f64,
    pub grad_norm: f64,
}

/// The JSON summary of a training run (`summary.json` and stdout).
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    pub out: PathBuf,
    pub steps: usize,
    pub resumed_from: Option<usize>,
    pub interrupted: bool,
    pub frames_train: usize,
    pub frames_heldout: usize,
    pub pairs_train: usize,
    pub pairs_heldout: usize,
    /// Held-out accuracy before this run's first step and after its last.
    pub heldout_before: Accuracy,
    pub heldout: Accuracy,
    /// Mean loss of the first and of the last tenth of this run's steps.
    pub loss_first: f64,
    pub loss_last: f64,
    /// The largest norm of the queries' gradient in this run (it is 0 at the very first
    /// step: the query branch's gate starts at 0), and how far the queries moved (L2)
    /// from where this run started.
    pub query_grad_norm_max: f64,
    pub query_change: f64,
    /// The critic's ablations (empty: the full RAC).
    pub ablate: Vec<Ablation>,
    /// The whole run, and the optimizer steps alone (no loading, prefills or evaluation).
    pub seconds: f64,
    pub train_seconds: f64,
    /// Pairs per second of `train_seconds`.
    pub pairs_per_second: f64,
    pub log: Vec<LogPoint>,
    pub evals: Vec<(usize, Accuracy)>,
}

/// The warm-up of `train-critic` when none is given: 500 steps, or a tenth of the run when
/// that is shorter (a warm-up longer than the run never reaches the peak rate).
pub fn default_warmup(steps: usize) -> usize {
    500.min(steps / 10)
}

/// Trains (or, with `resume`, continues) and writes the critic to `out`.
pub fn run(o: &TrainOptions, stop: &Interrupt) -> anyhow::Result<TrainSummary> {
    let start = Instant::now();
    anyhow::ensure!(o.batch_size >= 1, "--batch-size must be at least 1");
    anyhow::ensure!(o.lr > 0.0 && o.lr.is_finite(), "--lr must be > 0");
    anyhow::ensure!(
        (0.0..1.0).contains(&o.holdout),
        "--holdout must be in [0, 1)"
    );
    anyhow::ensure!((0.0..=1.0).contains(&o.alpha), "--alpha must be in 0..=1");
    anyhow::ensure!(o.gamma >= 0.0, "--gamma must be >= 0");
    let pairs = PairSet::load(&o.pairs)?;
    anyhow::ensure!(!pairs.is_empty(), "{} has no pairs", o.pairs.display());
    let mut frames = Frames::open(&o.model, o.tokenizer.clone(), &pairs.manifest)?;
    std::fs::create_dir_all(&o.out)
        .with_context(|| format!("cannot create {}", o.out.display()))?;

    let resume_from = if o.resume {
        latest_checkpoint(&o.out)
    } else {
        None
    };
    anyhow::ensure!(
        !o.resume || resume_from.is_some(),
        "--resume: no checkpoint under {}/checkpoints",
        o.out.display()
    );
    let ablate = o.ablations();
    let (params, mut adam, first_step) = match &resume_from {
        Some((step, dir)) => {
            let state = TrainerState::load(dir)?;
            anyhow::ensure!(
                state.base_model_hash == pairs.manifest.base_model_hash,
                "the checkpoint {} was trained on another base model",
                dir.display()
            );
            let params = Params::load(dir, &frames.policy)?;
            anyhow::ensure!(
                o.init.is_some() || params.cfg.ablate == ablate,
                "the checkpoint {} was trained with another --ablate ({}); use the same or \
                 another --out",
                dir.display(),
                names(&params.cfg.ablate)
            );
            let adam = AdamW::load(&params.names, &dir.join("optimizer.safetensors"))?;
            tracing::info!("resuming from {} (step {step})", dir.display());
            (params, adam, *step)
        }
        None => {
            let init = match &o.init {
                Some(dir) => dir.clone(),
                None => {
                    let dir = o.out.join("init");
                    Critic::write_random_ablated(&frames.policy, o.d_model, o.seed, &ablate, &dir)?;
                    dir
                }
            };
            let params = Params::load(&init, &frames.policy)?;
            anyhow::ensure!(
                o.init.is_none() || ablate.is_empty() || params.cfg.ablate == ablate,
                "--ablate {} differs from the --init critic's ({}); the initial critic decides",
                names(&ablate),
                names(&params.cfg.ablate)
            );
            let adam = AdamW::new(&params.vars)?;
            (params, adam, 0)
        }
    };

    let (train_split, held_frames) = split_frames(&pairs.manifest.frames, o.holdout, o.seed);
    let held: HashSet<usize> = held_frames.iter().copied().collect();
    let (mut train_idx, mut held_idx) = (Vec::new(), Vec::new());
    for i in 0..pairs.len() {
        if held.contains(&pairs.frame[i]) {
            held_idx.push(i);
        } else {
            train_idx.push(i);
        }
    }
    anyhow::ensure!(
        !train_idx.is_empty(),
        "no training pairs left after the hold-out"
    );
    let train_by_frame = by_frame(&pairs, &train_idx);
    let train_frames: Vec<usize> = train_by_frame.keys().copied().collect();

    let heldout_before = evaluate(
        &params.frozen()?,
        &mut frames,
        &pairs,
        &held_idx,
        o.gamma,
        o.alpha,
    )?;
    let queries_start = params.queries()?;
    let q_index = params.queries_index();
    let (adamw, schedule) = (o.adamw(), o.schedule());
    let bar = super::progress(o.steps as u64, "train");
    bar.set_position(first_step as u64);
    let (mut log, mut evals) = (Vec::new(), Vec::new());
    let mut losses = Vec::new();
    let mut query_grad_norm_max = 0f64;
    let pd = params.cfg.max_action_dim;
    let mut step = first_step;
    let mut interrupted = false;
    let mut train_seconds = 0f64;
    while step < o.steps {
        let step_start = Instant::now();
        if stop.is_set() {
            interrupted = true;
            break;
        }
        let mut rng =
            ChaCha8Rng::seed_from_u64(o.seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        // Whole frames, so that one pass of the queries through the VLM serves all of a
        // frame's pairs: random frames, each with a random subset of its pairs.
        let mut batch: Vec<usize> = Vec::with_capacity(o.batch_size);
        while batch.len() < o.batch_size {
            let frame = train_frames[rng.random_range(0..train_frames.len())];
            let mut own = train_by_frame[&frame].clone();
            own.shuffle(&mut rng);
            own.truncate(o.batch_size - batch.len());
            batch.extend(own);
        }
        let critic = params.critic()?;
        let mut terms = Vec::new();
        for (frame, group) in by_frame(&pairs, &batch) {
            let (policy, ctx) = frames.context(frame)?;
            let cctx = critic.context(policy, ctx)?;
            let (a, b, y) = pairs.batch(&group, pd)?;
            let z = critic.logits_padded(&cctx, &a, &b)?;
            terms.push(focal_loss(&z, &y, o.gamma, o.alpha)?.sum_all()?);
        }
        let loss = (Tensor::stack(&terms, 0)?.sum_all()? / batch.len() as f64)?;
        let grads = loss.backward()?;
        let mut g: Vec<Option<Tensor>> = params
            .vars
            .iter()
            .map(|v| grads.get(v.as_tensor()).cloned())
            .collect();
        if let Some(t) = q_index.and_then(|q| g[q].as_ref()) {
            let n = t.sqr()?.sum_all()?.to_scalar::<f32>()?.sqrt() as f64;
            query_grad_norm_max = query_grad_norm_max.max(n);
        }
        let norm = clip_global_norm(&mut g, o.clip)?;
        let lr = schedule.at(step);
        adam.step(&params.vars, &g, lr, &adamw)?;
        let l = loss.to_scalar::<f32>()? as f64;
        anyhow::ensure!(l.is_finite(), "the loss is {l} at step {step}");
        losses.push(l);
        step += 1;
        train_seconds += step_start.elapsed().as_secs_f64();
        bar.set_message(format!("step {step}, loss {l:.4}, lr {lr:.2e}"));
        bar.inc(1);
        if step % (o.steps / 100).max(1) == 0 || step == o.steps {
            log.push(LogPoint {
                step,
                loss: l,
                lr,
                grad_norm: norm,
            });
        }
        if o.eval_every > 0 && step % o.eval_every == 0 && !held_idx.is_empty() {
            let acc = evaluate(
                &params.frozen()?,
                &mut frames,
                &pairs,
                &held_idx,
                o.gamma,
                o.alpha,
            )?;
            tracing::info!(
                step,
                accuracy = acc.accuracy,
                loss = acc.loss,
                "held-out pairwise accuracy"
            );
            evals.push((step, acc));
        }
        if o.checkpoint_every > 0 && step % o.checkpoint_every == 0 {
            checkpoint::save_checkpoint(&params, &adam, o, &pairs.manifest, step)?;
        }
    }
    bar.finish();
    if step > first_step && (o.checkpoint_every == 0 || step % o.checkpoint_every != 0) {
        checkpoint::save_checkpoint(&params, &adam, o, &pairs.manifest, step)?;
    }
    params.save(&o.out)?;
    let mut train_sorted = train_split;
    train_sorted.sort_unstable();
    let mut held_sorted = held_frames.clone();
    held_sorted.sort_unstable();
    Split {
        pairs: o.pairs.clone(),
        dataset: pairs.manifest.dataset.clone(),
        base_model_hash: pairs.manifest.base_model_hash.clone(),
        holdout: o.holdout,
        seed: o.seed,
        train_frames: train_sorted,
        heldout_frames: held_sorted,
    }
    .save(&o.out)?;
    let heldout = evaluate(
        &params.frozen()?,
        &mut frames,
        &pairs,
        &held_idx,
        o.gamma,
        o.alpha,
    )?;
    let tenth = (losses.len() / 10).max(1);
    let mean = |v: &[f64]| {
        if v.is_empty() {
            0.0
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let queries_end = params.queries()?;
    let query_change = queries_start
        .iter()
        .zip(&queries_end)
        .map(|(a, b)| ((a - b) as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    let seconds = start.elapsed().as_secs_f64();
    let summary = TrainSummary {
        out: o.out.clone(),
        steps: step,
        resumed_from: resume_from.map(|(s, _)| s),
        interrupted,
        frames_train: train_frames.len(),
        frames_heldout: held_frames.len(),
        pairs_train: train_idx.len(),
        pairs_heldout: held_idx.len(),
        heldout_before,
        heldout,
        loss_first: mean(&losses[..tenth.min(losses.len())]),
        loss_last: mean(&losses[losses.len().saturating_sub(tenth)..]),
        query_grad_norm_max,
        query_change,
        ablate: params.cfg.ablate.clone(),
        seconds,
        train_seconds,
        pairs_per_second: (step - first_step) as f64 * o.batch_size as f64
            / train_seconds.max(1e-9),
        log,
        evals,
    };
    std::fs::write(
        o.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    Ok(summary)
}

/// `gate,queries` (or `none`).
fn names(a: &[Ablation]) -> String {
    if a.is_empty() {
        "none".into()
    } else {
        a.iter().map(|x| x.as_str()).collect::<Vec<_>>().join(",")
    }
}
