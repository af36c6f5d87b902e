//! Flags of the offline jobs (`calibrate`, ...) and their summaries on stdout.

use std::path::PathBuf;

use clap::Args;

use crate::jobs::calibrate::{self, CalibrateOptions};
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
