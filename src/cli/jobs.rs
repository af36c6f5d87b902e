//! Flags of the offline jobs (`calibrate`, ...) and their summaries on stdout.

use std::path::PathBuf;

use clap::Args;

use crate::jobs::calibrate::{self, CalibrateOptions};
use crate::jobs::curate::{self, CurateOptions};
use crate::jobs::Interrupt;

/// Flags of `calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// LeRobot checkpoint directory.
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
        model: args.model,
        tokenizer: args.tokenizer,
        dataset: args.dataset,
        renames: args.rename,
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
    /// LeRobot checkpoint directory (the base model, frozen).
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_MODEL")]
    pub model: PathBuf,
    /// A tokenizer.json to use instead of the one in the model directory.
    #[arg(long, value_name = "FILE", env = "VLA_ATTC_TOKENIZER")]
    pub tokenizer: Option<PathBuf>,
    /// LeRobot dataset directory (format v3.0) with the expert actions.
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_DATASET")]
    pub dataset: PathBuf,
    /// Dataset feature renames, `observation.images.top=base_0_rgb` or `observation.joints=state`.
    #[arg(long, value_name = "FEATURE=NAME", env = "VLA_ATTC_RENAME")]
    pub rename: Vec<String>,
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
        model: args.model,
        tokenizer: args.tokenizer,
        dataset: args.dataset,
        renames: args.rename,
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
