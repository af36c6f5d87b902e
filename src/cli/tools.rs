//! `make-tiny` and `parity`: writing random checkpoints and checking one against its
//! LeRobot goldens.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};

use super::placement::PlacementArgs;
use crate::model::critic::Critic;
use crate::model::make_tiny::{self, Features, MakeTinyOptions, Preset};
use crate::model::{LoadOptions, Policy, PolicyKind};

/// Policy family for `make-tiny` and `demo`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum KindArg {
    Pi0,
    Pi05,
    /// SmolVLA (cameras camera1..3, state 6, actions 6, as lerobot/smolvla_base).
    #[value(name = "smolvla")]
    SmolVla,
}

/// Size preset for `make-tiny`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PresetArg {
    /// Fixture-sized (PI: 64-wide Gemma, 32-wide SigLIP; SmolVLA: the tiny_smolvla
    /// fixture's dims): for tests.
    Tiny,
    /// PI0 proportions at 1/4 width and 1/3 depth, SmolVLA's at 1/2 width and depth: the
    /// performance yardstick.
    Bench,
    /// The real shapes with random weights, stored bf16: PI0 (~3.5B parameters, 7 GB),
    /// SmolVLA (lerobot/smolvla_base, ~450M parameters, 0.9 GB). For GPU timing.
    Full,
}

/// Flags of `make-tiny`.
#[derive(Debug, Args)]
pub struct MakeTinyArgs {
    /// Policy family.
    #[arg(long, value_enum, default_value_t = KindArg::Pi0, env = "VLA_ATTC_KIND")]
    pub kind: KindArg,
    /// Size preset.
    #[arg(long, value_enum, default_value_t = PresetArg::Tiny, env = "VLA_ATTC_PRESET")]
    pub preset: PresetArg,
    /// Seed of the random weights and statistics.
    #[arg(long, value_name = "S", default_value_t = 0, env = "VLA_ATTC_SEED")]
    pub seed: u64,
    /// Output directory.
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_OUT")]
    pub out: PathBuf,
    /// LIBERO-shaped features: cameras `image` and `image2` (LeRobot's LIBERO wrapper),
    /// state 8, actions 7, for `python -m vla_attc_client.eval_libero` (any --kind).
    #[arg(long, env = "VLA_ATTC_LIBERO")]
    pub libero: bool,
    /// Write a random critic matched to the base checkpoint in --model instead (`--critic`
    /// is an alias).
    #[arg(
        long = "random-critic",
        alias = "critic",
        env = "VLA_ATTC_RANDOM_CRITIC"
    )]
    pub critic: bool,
    /// The base checkpoint a --random-critic is made for (required with it).
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_MODEL")]
    pub model: Option<PathBuf>,
    /// Width of a --random-critic.
    #[arg(long, value_name = "D", default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..),
          env = "VLA_ATTC_D_MODEL")]
    pub d_model: u32,
}

impl From<KindArg> for PolicyKind {
    fn from(k: KindArg) -> Self {
        match k {
            KindArg::Pi0 => PolicyKind::Pi0,
            KindArg::Pi05 => PolicyKind::Pi05,
            KindArg::SmolVla => PolicyKind::SmolVla,
        }
    }
}

impl From<PresetArg> for Preset {
    fn from(p: PresetArg) -> Self {
        match p {
            PresetArg::Tiny => Preset::Tiny,
            PresetArg::Bench => Preset::Bench,
            PresetArg::Full => Preset::Full,
        }
    }
}

/// Flags of `parity`.
#[derive(Debug, Args)]
pub struct ParityArgs {
    /// Checkpoint directory holding golden_io.safetensors and golden_meta.json.
    #[arg(long, value_name = "DIR", env = "VLA_ATTC_MODEL")]
    pub model: PathBuf,
    #[command(flatten)]
    pub placement: PlacementArgs,
    /// One JSON object on stdout instead of the table. No environment variable: the
    /// `VLA_ATTC_JSON` of the report-writing jobs names a file, this one is a switch.
    #[arg(long)]
    pub json: bool,
}

/// Runs `make-tiny`.
pub(crate) fn make_tiny(args: MakeTinyArgs) -> anyhow::Result<()> {
    if args.critic {
        let Some(model) = &args.model else {
            anyhow::bail!("make-tiny --random-critic needs --model BASE_DIR");
        };
        let policy = Policy::load(model, &LoadOptions::default())
            .with_context(|| format!("cannot load the base model {}", model.display()))?;
        Critic::write_random(&policy, args.d_model as usize, args.seed, &args.out)
            .with_context(|| format!("cannot write a critic to {}", args.out.display()))?;
        println!("{}", args.out.display());
        return Ok(());
    }
    let opts = MakeTinyOptions {
        kind: args.kind.into(),
        preset: args.preset.into(),
        seed: args.seed,
        out: args.out.clone(),
    };
    let features = if args.libero {
        Features::libero(opts.kind)
    } else {
        Features::default_for(opts.kind)
    };
    make_tiny::write_checkpoint_with(&opts, &features)
        .with_context(|| format!("cannot write a checkpoint to {}", args.out.display()))?;
    println!("{}", args.out.display());
    Ok(())
}

/// Runs `parity`: exits 1 over budget.
pub(crate) fn parity(args: ParityArgs) -> anyhow::Result<()> {
    let report = crate::jobs::parity::run(&args.model, args.placement.resolve()?)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{}", report.table());
    }
    anyhow::ensure!(
        report.passed,
        "parity: over the budget (max {:.0e}, mean {:.0e})",
        report.budget_max,
        report.budget_mean
    );
    Ok(())
}
