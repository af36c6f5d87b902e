//! Flags of the offline jobs (`calibrate`, ...) and their summaries on stdout.

use std::path::PathBuf;

use clap::Args;

use crate::jobs::calibrate::{self, CalibrateOptions};
use crate::jobs::curate::{self, CurateOptions};
use crate::jobs::train::{self, TrainOptions};
use crate::jobs::Interrupt;

/// The checkpoint and the dataset of `calibrate` and `curate`.
#[derive(Debug, Args)]
pub struct ModelDatasetArgs {
    /// LeRobot checkpoint directory (the base model).
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_MODEL")]
    pub model: PathBuf,
    /// A tokenizer.json to use instead of the one in the model directory.
    #[arg(long, value_name = "FILE", env = "VLA_ATTC_TOKENIZER")]
    pub tokenizer: Option<PathBuf>,
    /// LeRobot dataset directory (format v3.0).
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_DATASET")]
    pub dataset: PathBuf,
    /// Dataset feature renames, `observation.images.top=base_0_rgb` or `observation.joints=state`.
    #[arg(long, value_name = "FEATURE=NAME", env = "VLA_ATTC_RENAME")]
    pub rename: Vec<String>,
    #[command(flatten)]
    pub placement: super::PlacementArgs,
}

/// Flags of `calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    #[command(flatten)]
    pub input: ModelDatasetArgs,
    /// The calibration JSON to write.
    #[arg(long, value_name = "FILE", env = "VLA_ATTC_OUT")]
    pub out: PathBuf,
    /// Frames to use, spread evenly over the dataset (default: all).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..), env = "VLA_ATTC_FRAMES")]
    pub frames: Option<u64>,
    /// Euler steps per sample (default: the model's; serve's AUTO should use the same).
    #[arg(long, value_name = "S", value_parser = clap::value_parser!(u64).range(1..=100), env = "VLA_ATTC_STEPS")]
    pub steps: Option<u64>,
    /// Seed of the sampling noise (frame k uses seed + k).
    #[arg(long, value_name = "S", default_value_t = 0, env = "VLA_ATTC_SEED")]
    pub seed: u64,
}

/// `vla-attc calibrate`: the calibration file, and a JSON summary line on stdout.
pub async fn calibrate(args: CalibrateArgs) -> anyhow::Result<()> {
    let opts = CalibrateOptions {
        model: args.input.model,
        tokenizer: args.input.tokenizer,
        placement: args.input.placement.resolve()?,
        dataset: args.input.dataset,
        renames: args.input.rename,
        out: args.out,
        frames: args.frames.map(|n| n as usize),
        steps: args.steps.map(|n| n as usize),
        seed: args.seed,
    };
    let summary = calibrate::run(&opts, &Interrupt::on_signals()).await?;
    tracing::info!(
        frames = summary.frames,
        p80 = summary.p80,
        "wrote {}",
        summary.out.display()
    );
    println!(
        "{}",
        serde_json::to_string(&summary).expect("the summary serializes")
    );
    Ok(())
}

/// `N_HIGH:N_LOW` of `--mixture`.
fn parse_mix(s: &str) -> Result<(usize, usize), String> {
    let (hi, lo) = s
        .split_once(':')
        .ok_or_else(|| format!("`{s}`: expected N_HIGH:N_LOW, e.g. 10:3"))?;
    let num = |x: &str| {
        x.trim()
            .parse::<usize>()
            .map_err(|_| format!("`{s}`: `{x}` is not a step count"))
    };
    let (hi, lo) = (num(hi)?, num(lo)?);
    if !((1..=100).contains(&hi) && (1..=100).contains(&lo) && hi > lo) {
        return Err(format!(
            "`{s}`: steps must be in 1..=100 with N_HIGH > N_LOW"
        ));
    }
    Ok((hi, lo))
}

/// Flags of `curate`.
#[derive(Debug, Args)]
pub struct CurateArgs {
    #[command(flatten)]
    pub input: ModelDatasetArgs,
    /// Output directory (shards + manifest.json); a run there with the same settings continues.
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_OUT")]
    pub out: PathBuf,
    /// Frames to use, spread evenly over the dataset (default: all).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..), env = "VLA_ATTC_FRAMES")]
    pub frames: Option<u64>,
    /// The <N_high, N_low> Euler steps of good and bad chunks.
    #[arg(long, value_name = "HIGH:LOW", value_delimiter = ',', default_value = "10:3,9:2",
          value_parser = parse_mix, env = "VLA_ATTC_MIXTURE")]
    pub mixture: Vec<(usize, usize)>,
    /// Seed of the sampling noise.
    #[arg(long, value_name = "S", default_value_t = 0, env = "VLA_ATTC_SEED")]
    pub seed: u64,
    /// Frames per shard (a Ctrl-C loses at most the shard in progress).
    #[arg(long, value_name = "N", default_value_t = 32, value_parser = clap::value_parser!(u64).range(1..), env = "VLA_ATTC_SHARD_FRAMES")]
    pub shard_frames: u64,
}

/// `vla-attc curate`: the pair shards and manifest, and a JSON summary line on stdout.
pub async fn curate(args: CurateArgs) -> anyhow::Result<()> {
    let opts = CurateOptions {
        model: args.input.model,
        tokenizer: args.input.tokenizer,
        placement: args.input.placement.resolve()?,
        dataset: args.input.dataset,
        renames: args.input.rename,
        out: args.out,
        frames: args.frames.map(|n| n as usize),
        mixture: args.mixture,
        seed: args.seed,
        shard_frames: args.shard_frames as usize,
    };
    let summary = curate::run(&opts, &Interrupt::on_signals()).await?;
    tracing::info!(
        pairs = summary.pairs,
        complete = summary.complete,
        "wrote {}",
        summary.out.display()
    );
    println!(
        "{}",
        serde_json::to_string(&summary).expect("the summary serializes")
    );
    Ok(())
}

/// Flags of `train-critic`.
#[derive(Debug, Args)]
pub struct TrainCriticArgs {
    /// The base checkpoint the pairs were curated with (frozen).
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_MODEL")]
    pub model: PathBuf,
    /// A tokenizer.json to use instead of the one in the model directory.
    #[arg(long, value_name = "FILE", env = "VLA_ATTC_TOKENIZER")]
    pub tokenizer: Option<PathBuf>,
    /// A `curate` output directory.
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_PAIRS")]
    pub pairs: PathBuf,
    /// Output: the trained critic (config.json, model.safetensors: `serve --critic DIR`),
    /// checkpoints/ and summary.json.
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_OUT")]
    pub out: PathBuf,
    /// Continue from the newest checkpoint in --out (same step, same optimizer state).
    #[arg(long, env = "VLA_ATTC_RESUME")]
    pub resume: bool,
    /// Start from this critic instead of a random one.
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_INIT")]
    pub init: Option<PathBuf>,
    /// Width of a new critic.
    #[arg(
        long,
        value_name = "D",
        default_value_t = 256,
        env = "VLA_ATTC_D_MODEL"
    )]
    pub d_model: usize,
    /// Optimizer steps (the paper: 30000).
    #[arg(
        long,
        value_name = "N",
        default_value_t = 30_000,
        env = "VLA_ATTC_STEPS"
    )]
    pub steps: usize,
    /// Pairs per step.
    #[arg(
        long,
        value_name = "N",
        default_value_t = 32,
        env = "VLA_ATTC_BATCH_SIZE"
    )]
    pub batch_size: usize,
    /// Peak learning rate (AdamW).
    #[arg(long, value_name = "LR", default_value_t = 1e-4, env = "VLA_ATTC_LR")]
    pub lr: f64,
    /// Learning rate at the end of the cosine decay.
    #[arg(
        long,
        value_name = "LR",
        default_value_t = 1e-6,
        env = "VLA_ATTC_MIN_LR"
    )]
    pub min_lr: f64,
    /// Linear warm-up steps.
    #[arg(long, value_name = "N", default_value_t = 500, env = "VLA_ATTC_WARMUP")]
    pub warmup: usize,
    /// AdamW weight decay (decoupled).
    #[arg(
        long,
        value_name = "W",
        default_value_t = 0.01,
        env = "VLA_ATTC_WEIGHT_DECAY"
    )]
    pub weight_decay: f64,
    /// Largest global gradient norm (0: no clipping).
    #[arg(
        long,
        value_name = "NORM",
        default_value_t = 1.0,
        env = "VLA_ATTC_CLIP"
    )]
    pub clip: f64,
    /// Focal loss gamma.
    #[arg(long, value_name = "G", default_value_t = 2.0, env = "VLA_ATTC_GAMMA")]
    pub gamma: f64,
    /// Focal loss alpha (weight of label 1).
    #[arg(long, value_name = "A", default_value_t = 0.5, env = "VLA_ATTC_ALPHA")]
    pub alpha: f64,
    /// Write a checkpoint every N steps.
    #[arg(
        long,
        value_name = "N",
        default_value_t = 1000,
        env = "VLA_ATTC_CHECKPOINT_EVERY"
    )]
    pub checkpoint_every: usize,
    /// Log held-out pairwise accuracy every N steps (0: only at the end).
    #[arg(
        long,
        value_name = "N",
        default_value_t = 500,
        env = "VLA_ATTC_EVAL_EVERY"
    )]
    pub eval_every: usize,
    /// Fraction of the frames held out for evaluation.
    #[arg(
        long,
        value_name = "F",
        default_value_t = 0.1,
        env = "VLA_ATTC_HOLDOUT"
    )]
    pub holdout: f64,
    /// Seed of the initialisation, the hold-out split and the batches.
    #[arg(long, value_name = "S", default_value_t = 0, env = "VLA_ATTC_SEED")]
    pub seed: u64,
}

/// `vla-attc train-critic`: the critic, checkpoints and summary.json; the summary (without
/// its logs) on stdout.
pub async fn train_critic(args: TrainCriticArgs) -> anyhow::Result<()> {
    let opts = TrainOptions {
        tokenizer: args.tokenizer,
        init: args.init,
        d_model: args.d_model,
        steps: args.steps,
        batch_size: args.batch_size,
        lr: args.lr,
        min_lr: args.min_lr,
        warmup: args.warmup,
        weight_decay: args.weight_decay,
        clip: args.clip,
        gamma: args.gamma,
        alpha: args.alpha,
        checkpoint_every: args.checkpoint_every,
        eval_every: args.eval_every,
        holdout: args.holdout,
        seed: args.seed,
        resume: args.resume,
        ..TrainOptions::new(args.model, args.pairs, args.out)
    };
    let stop = Interrupt::on_signals();
    let mut summary = tokio::task::spawn_blocking(move || train::run(&opts, &stop)).await??;
    tracing::info!(
        steps = summary.steps,
        accuracy = summary.heldout.accuracy,
        "wrote {}",
        summary.out.display()
    );
    summary.log.clear();
    println!(
        "{}",
        serde_json::to_string(&summary).expect("the summary serializes")
    );
    Ok(())
}

/// Flags of `eval-critic`.
#[derive(Debug, Args)]
pub struct EvalCriticArgs {
    /// The base checkpoint.
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_MODEL")]
    pub model: PathBuf,
    /// A tokenizer.json to use instead of the one in the model directory.
    #[arg(long, value_name = "FILE", env = "VLA_ATTC_TOKENIZER")]
    pub tokenizer: Option<PathBuf>,
    /// The critic directory.
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_CRITIC")]
    pub critic: PathBuf,
    /// A `curate` output directory (every pair is scored).
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_PAIRS")]
    pub pairs: PathBuf,
    /// Candidates per tournament (half good, half bad).
    #[arg(
        long,
        value_name = "N",
        default_value_t = 8,
        env = "VLA_ATTC_CANDIDATES"
    )]
    pub candidates: usize,
    /// Frames to run tournaments on.
    #[arg(
        long,
        value_name = "N",
        default_value_t = 32,
        env = "VLA_ATTC_TOURNAMENT_FRAMES"
    )]
    pub tournament_frames: usize,
    /// Seed of the tournaments' noise and candidate order.
    #[arg(long, value_name = "S", default_value_t = 0, env = "VLA_ATTC_SEED")]
    pub seed: u64,
    /// Also write the results as JSON.
    #[arg(long, value_name = "FILE", env = "VLA_ATTC_JSON")]
    pub json: Option<PathBuf>,
}

/// `vla-attc eval-critic`: `accuracy: 0.NNN` lines (overall, then by pair type) and the
/// tournament's good-winner rate.
pub async fn eval_critic(args: EvalCriticArgs) -> anyhow::Result<()> {
    let json = args.json.clone();
    let summary = tokio::task::spawn_blocking(move || {
        train::evaluate_critic(
            &args.model,
            args.tokenizer,
            &args.critic,
            &args.pairs,
            args.candidates,
            args.tournament_frames,
            args.seed,
        )
    })
    .await??;
    println!("accuracy: {:.3}", summary.pairs.accuracy);
    for (kind, acc) in &summary.pairs.by_type {
        println!("{kind} accuracy: {acc:.3}");
    }
    println!(
        "tournament good-winner rate: {:.3} ({} frames, {} candidates, half good)",
        summary.tournament_good_rate, summary.tournament_frames, summary.tournament_candidates
    );
    if let Some(path) = json {
        std::fs::write(&path, serde_json::to_string_pretty(&summary)? + "\n")
            .map_err(|e| anyhow::anyhow!("cannot write --json {}: {e}", path.display()))?;
    }
    Ok(())
}
