//! Flags of the offline jobs (`calibrate`, ...) and their summaries on stdout.

use std::path::PathBuf;

use clap::Args;
use serde::Serialize;

use crate::jobs::calibrate::{self, CalibrateOptions};
use crate::jobs::curate::{self, CurateOptions};
use crate::jobs::eval_clutch::{self, EvalClutchOptions, EvalSelector};
use crate::jobs::train::{self, EvalOptions, EvalSplit, TrainOptions};
use crate::jobs::Interrupt;
use crate::model::critic::Ablation;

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
    /// Dataset feature renames, `observation.images.top=base_0_rgb` or `observation.joints=state`;
    /// `none=CAMERA`: the dataset has no feature for that checkpoint camera (absent in every frame).
    #[arg(long, value_name = "FEATURE=NAME", env = "VLA_ATTC_RENAME")]
    pub rename: Vec<String>,
    #[command(flatten)]
    pub placement: super::placement::PlacementArgs,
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
    print_summary(&summary);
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
    /// Extra noises per frame and mixture element for cross-noise pairs (good of one noise
    /// vs bad of another, expert vs bad of another noise), so the critic learns to rank
    /// independent candidates as a tournament asks; 0: the paper's same-noise pairs only.
    #[arg(long, value_name = "K", default_value_t = curate::DEFAULT_CROSS_NOISES as u64,
          value_parser = clap::value_parser!(u64).range(0..=32), env = "VLA_ATTC_CROSS_NOISES")]
    pub cross_noises: u64,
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
        cross_noises: args.cross_noises as usize,
    };
    let summary = curate::run(&opts, &Interrupt::on_signals()).await?;
    tracing::info!(
        pairs = summary.pairs,
        complete = summary.complete,
        "wrote {}",
        summary.out.display()
    );
    print_summary(&summary);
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
    /// Optimizer steps (the paper: 30000). `--steps` is an alias (elsewhere `--steps` and
    /// VLA_ATTC_STEPS are Euler steps).
    #[arg(
        long = "train-steps",
        visible_alias = "steps",
        value_name = "N",
        default_value_t = 30_000,
        env = "VLA_ATTC_TRAIN_STEPS"
    )]
    pub train_steps: usize,
    /// Remove RAC components (the paper's ablations): `gate` (no learnable gate g_l on
    /// the query branch), `action-diff` (no a_i - a_j token), `queries` (no learnable
    /// queries through the VLM, no query branch). Repeatable or comma-separated; recorded
    /// in the critic's config.json.
    #[arg(long, value_name = "PART", value_delimiter = ',', value_parser = Ablation::parse,
          env = "VLA_ATTC_ABLATE")]
    pub ablate: Vec<Ablation>,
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
    /// Linear warm-up steps (default: 500, or a tenth of --train-steps when that is
    /// shorter, so a short run reaches its peak rate and decays).
    #[arg(long, value_name = "N", env = "VLA_ATTC_WARMUP")]
    pub warmup: Option<usize>,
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
        steps: args.train_steps,
        ablate: args.ablate,
        batch_size: args.batch_size,
        lr: args.lr,
        min_lr: args.min_lr,
        warmup: args
            .warmup
            .unwrap_or_else(|| train::default_warmup(args.train_steps)),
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
    print_summary(&summary);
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
    /// Tournaments to run, over the evaluated frames in turn (each with its own noise).
    #[arg(
        long,
        visible_alias = "tournaments",
        value_name = "N",
        default_value_t = 128,
        env = "VLA_ATTC_TOURNAMENT_FRAMES"
    )]
    pub tournament_frames: usize,
    /// Which frames to score: `auto` (the held-out ones when the critic's split.json
    /// covers these pairs, else all), `heldout` or `all`.
    #[arg(long, value_enum, default_value_t = SplitArg::Auto, env = "VLA_ATTC_SPLIT")]
    pub split: SplitArg,
    /// Seed of the tournaments' noise and candidate order.
    #[arg(long, value_name = "S", default_value_t = 0, env = "VLA_ATTC_SEED")]
    pub seed: u64,
    /// Euler steps of the tournaments' good and bad candidates (default: the first
    /// `<N_high, N_low>` of the pairs' mixture).
    #[arg(long, value_name = "HIGH:LOW", value_parser = parse_mix, env = "VLA_ATTC_TOURNAMENT_STEPS")]
    pub tournament_steps: Option<(usize, usize)>,
    /// Judge the tournaments' pairs in both orders (`p = sigmoid((l(a,b) - l(b,a)) / 2)`),
    /// as `Act` with `symmetric` does.
    #[arg(long, env = "VLA_ATTC_SYMMETRIC")]
    pub symmetric: bool,
    /// Also write the results as JSON.
    #[arg(long, value_name = "FILE", env = "VLA_ATTC_JSON")]
    pub json: Option<PathBuf>,
}

/// `--split` of `eval-critic`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SplitArg {
    Auto,
    Heldout,
    All,
}

/// `vla-attc eval-critic`: `accuracy: 0.NNN` (over the scored pairs: the held-out frames
/// when known), then by pair type and on the cross-noise pairs, and the tournament's
/// good-winner rate with its setting.
pub async fn eval_critic(args: EvalCriticArgs) -> anyhow::Result<()> {
    let json = args.json.clone();
    let o = EvalOptions {
        tokenizer: args.tokenizer,
        candidates: args.candidates,
        tournaments: args.tournament_frames,
        seed: args.seed,
        symmetric: args.symmetric,
        steps: args.tournament_steps,
        split: match args.split {
            SplitArg::Auto => EvalSplit::Auto,
            SplitArg::Heldout => EvalSplit::Heldout,
            SplitArg::All => EvalSplit::All,
        },
        ..EvalOptions::new(args.model, args.critic, args.pairs)
    };
    let summary = tokio::task::spawn_blocking(move || train::evaluate_critic(&o)).await??;
    print!("{}", summary.lines());
    write_json(json, &summary)?;
    Ok(())
}

/// Flags of `eval-clutch`.
#[derive(Debug, Args)]
pub struct EvalClutchArgs {
    #[command(flatten)]
    pub input: ModelDatasetArgs,
    /// The critic directory (for the `critic` selector; its split.json names the frames it
    /// never trained on, which are the ones evaluated).
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_CRITIC")]
    pub critic: Option<PathBuf>,
    /// The calibration file (`vla-attc calibrate`) the percentiles resolve through.
    #[arg(long, value_name = "FILE", env = "VLA_ATTC_CALIBRATION")]
    pub calibration: PathBuf,
    /// Frames to evaluate: a seeded choice among the held-out ones (default: all).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..), env = "VLA_ATTC_FRAMES")]
    pub frames: Option<u64>,
    /// Percentiles of the percentile sweep (AUTO's threshold from the calibration). The
    /// three lists have no environment variable: `VLA_ATTC_CANDIDATES` is one count elsewhere.
    #[arg(
        long,
        value_name = "P",
        value_delimiter = ',',
        default_value = "0,40,60,80,95"
    )]
    pub percentiles: Vec<f32>,
    /// Candidate counts of the candidate sweep.
    #[arg(
        long,
        value_name = "N",
        value_delimiter = ',',
        default_value = "2,4,8,16"
    )]
    pub candidates: Vec<usize>,
    /// Selectors: critic (the RAC tournament), medoid, random (a seeded random candidate).
    #[arg(long, value_name = "S", value_delimiter = ',', default_value = "critic,medoid,random",
          value_parser = EvalSelector::parse)]
    pub selectors: Vec<EvalSelector>,
    /// Candidates of the percentile sweep (default: 16 if listed, else the largest).
    #[arg(long, value_name = "N", env = "VLA_ATTC_AT_CANDIDATES")]
    pub at_candidates: Option<usize>,
    /// Percentile of the candidate sweep (default: 80 if listed, else the largest).
    #[arg(long, value_name = "P", env = "VLA_ATTC_AT_PERCENTILE")]
    pub at_percentile: Option<f32>,
    /// Euler steps per sample (default: the calibration's).
    #[arg(long, value_name = "S", value_parser = clap::value_parser!(u64).range(1..=100), env = "VLA_ATTC_STEPS")]
    pub steps: Option<u64>,
    /// Seed of the frame choice and of every frame's noise.
    #[arg(long, value_name = "S", default_value_t = 0, env = "VLA_ATTC_SEED")]
    pub seed: u64,
    /// Also write every number (per setting and per frame) as JSON.
    #[arg(long, value_name = "FILE", env = "VLA_ATTC_JSON")]
    pub json: Option<PathBuf>,
}

impl EvalClutchArgs {
    /// The job's options (resolves the placement).
    pub fn options(self) -> anyhow::Result<EvalClutchOptions> {
        Ok(EvalClutchOptions {
            tokenizer: self.input.tokenizer,
            placement: self.input.placement.resolve()?,
            renames: self.input.rename,
            frames: self.frames.map(|n| n as usize),
            percentiles: self.percentiles,
            candidates: self.candidates,
            selectors: self.selectors,
            at_candidates: self.at_candidates,
            at_percentile: self.at_percentile,
            steps: self.steps.map(|n| n as usize),
            seed: self.seed,
            ..EvalClutchOptions::new(
                self.input.model,
                self.critic,
                self.calibration,
                self.input.dataset,
            )
        })
    }
}

/// `vla-attc eval-clutch`: the percentile and candidate sweep tables on stdout (and every
/// number with `--json FILE`).
pub async fn eval_clutch(args: EvalClutchArgs) -> anyhow::Result<()> {
    let json = args.json.clone();
    let opts = args.options()?;
    let report = eval_clutch::run(&opts, &Interrupt::on_signals()).await?;
    print!("{}", report.tables());
    write_json(json, &report)?;
    Ok(())
}

/// A job's summary on stdout: one JSON line (what scripts read).
fn print_summary(summary: &impl Serialize) {
    println!(
        "{}",
        serde_json::to_string(summary).expect("the summary serializes")
    );
}

/// A report as pretty JSON to `--json FILE`, when given.
fn write_json(path: Option<PathBuf>, report: &impl Serialize) -> anyhow::Result<()> {
    if let Some(path) = path {
        std::fs::write(&path, serde_json::to_string_pretty(report)? + "\n")
            .map_err(|e| anyhow::anyhow!("cannot write --json {}: {e}", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    enum Jobs {
        TrainCritic(TrainCriticArgs),
        Curate(CurateArgs),
        EvalCritic(EvalCriticArgs),
        EvalClutch(EvalClutchArgs),
    }

    fn parse(args: &[&str]) -> Jobs {
        Jobs::try_parse_from(std::iter::once("jobs").chain(args.iter().copied())).unwrap()
    }

    #[test]
    fn train_steps_keeps_steps_as_an_alias_and_ablations_parse() {
        let base = [
            "train-critic",
            "--model",
            "/m",
            "--pairs",
            "/p",
            "--out",
            "/o",
        ];
        for flag in ["--train-steps", "--steps"] {
            let mut argv = base.to_vec();
            argv.extend([flag, "300"]);
            let Jobs::TrainCritic(a) = parse(&argv) else {
                panic!()
            };
            assert_eq!(a.train_steps, 300);
            assert!(a.ablate.is_empty());
            assert_eq!(a.warmup, None);
        }
        assert_eq!(train::default_warmup(300), 30);
        assert_eq!(train::default_warmup(30_000), 500);
        let mut argv = base.to_vec();
        argv.extend(["--ablate", "gate,queries", "--ablate", "action-diff"]);
        let Jobs::TrainCritic(a) = parse(&argv) else {
            panic!()
        };
        assert_eq!(
            a.ablate,
            vec![Ablation::Gate, Ablation::Queries, Ablation::ActionDiff]
        );
        let mut argv = base.to_vec();
        argv.extend(["--ablate", "heads"]);
        let argv = std::iter::once("jobs").chain(argv.iter().copied());
        let e = Jobs::try_parse_from(argv).unwrap_err().to_string();
        assert!(e.contains("gate, action-diff, queries"), "{e}");
    }

    #[test]
    fn curate_has_cross_noises_and_eval_critic_a_split() {
        let Jobs::Curate(c) = parse(&["curate", "--model", "/m", "--dataset", "/d", "--out", "/o"])
        else {
            panic!()
        };
        assert_eq!(c.cross_noises as usize, curate::DEFAULT_CROSS_NOISES);
        let base = [
            "eval-critic",
            "--model",
            "/m",
            "--critic",
            "/c",
            "--pairs",
            "/p",
        ];
        let with = |extra: &[&'static str]| [&base[..], extra].concat();
        let Jobs::EvalCritic(e) = parse(&with(&[
            "--split",
            "all",
            "--tournaments",
            "64",
            "--tournament-steps",
            "9:2",
            "--symmetric",
        ])) else {
            panic!()
        };
        assert_eq!((e.split, e.tournament_frames), (SplitArg::All, 64));
        assert_eq!((e.tournament_steps, e.symmetric), (Some((9, 2)), true));
        let Jobs::EvalCritic(e) = parse(&base) else {
            panic!()
        };
        assert_eq!(
            (e.tournament_frames, e.tournament_steps, e.symmetric),
            (128, None, false)
        );
        let argv = with(&["--tournament-steps", "3:9"]);
        let e = Jobs::try_parse_from(std::iter::once("jobs").chain(argv))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--tournament-steps") && e.contains("N_HIGH > N_LOW"),
            "{e}"
        );
    }

    #[test]
    fn eval_clutch_flags() {
        let Jobs::EvalClutch(a) = parse(&[
            "eval-clutch",
            "--model",
            "/m",
            "--critic",
            "/c",
            "--calibration",
            "/cal.json",
            "--dataset",
            "/d",
            "--frames",
            "20",
            "--percentiles",
            "0,80",
            "--candidates",
            "4,16",
            "--selectors",
            "medoid,random",
            "--json",
            "/r.json",
            "--rename",
            "observation.images.top=base_0_rgb",
            "--seed",
            "3",
        ]) else {
            panic!()
        };
        assert_eq!(a.frames, Some(20));
        assert_eq!(a.percentiles, vec![0.0, 80.0]);
        assert_eq!(a.candidates, vec![4, 16]);
        assert_eq!(
            a.selectors,
            vec![EvalSelector::Medoid, EvalSelector::Random]
        );
        assert_eq!(a.input.rename, vec!["observation.images.top=base_0_rgb"]);
        let o = a.options().unwrap();
        assert_eq!((o.seed, o.critic), (3, Some(PathBuf::from("/c"))));
        // The defaults are the paper's sweeps.
        let Jobs::EvalClutch(a) = parse(&[
            "eval-clutch",
            "--model",
            "/m",
            "--calibration",
            "/c.json",
            "--dataset",
            "/d",
        ]) else {
            panic!()
        };
        assert_eq!(a.percentiles, vec![0.0, 40.0, 60.0, 80.0, 95.0]);
        assert_eq!(a.candidates, vec![2, 4, 8, 16]);
        assert_eq!(a.selectors.len(), 3);
        let argv = [
            "jobs",
            "eval-clutch",
            "--model",
            "/m",
            "--calibration",
            "/c",
            "--dataset",
            "/d",
            "--selectors",
            "best",
        ];
        assert!(Jobs::try_parse_from(argv).is_err());
    }
}
