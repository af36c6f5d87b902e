//! The model a command runs: where (`--device`, `--dtype`) and, without `--model`, the
//! embedded demo checkpoint.

use anyhow::Context;
use clap::Args;

use crate::model::make_tiny::{self, MakeTinyOptions, Preset};
use crate::model::{LoadOptions, ModelError, Placement, Policy, PolicyKind, Precision};

/// Where the model runs: `--device` and `--dtype`, resolved once at start.
#[derive(Debug, Clone, Args)]
pub struct PlacementArgs {
    /// Device the model runs on: cpu, cuda or cuda:N (CUDA needs a build with
    /// `--features cuda`). The sampling noise is drawn on the host either way, so a seed
    /// gives the same samples on every device.
    #[arg(
        help_heading = "Model",
        long,
        value_name = "DEVICE",
        default_value = "cpu",
        env = "VLA_ATTC_DEVICE"
    )]
    pub device: String,
    /// Compute dtype: f32, or bf16 on a CUDA device (LeRobot's mixed rule: the VLM and
    /// expert matrices in bf16; SigLIP, the projector, norms and the small projections f32).
    #[arg(
        help_heading = "Model",
        long,
        value_name = "DTYPE",
        default_value = "f32",
        env = "VLA_ATTC_DTYPE"
    )]
    pub dtype: String,
}

impl PlacementArgs {
    /// Opens the device and checks the dtype against it; logs the result once.
    pub fn resolve(&self) -> anyhow::Result<Placement> {
        let precision = Precision::parse(&self.dtype)?;
        let device = Placement::device(&self.device)?;
        if device.is_cpu() && precision != Precision::F32 {
            anyhow::bail!(
                "--dtype {}: on CPU the model computes in f32 whatever the checkpoint stores; \
                 bf16 is for --device cuda[:N]",
                self.dtype
            );
        }
        let placement = Placement { device, precision };
        tracing::info!(placement = %placement.describe(), "model placement");
        Ok(placement)
    }
}

/// The loader of the embedded demo model: a tiny checkpoint of the family `kind` (`serve`
/// with no --model: PI0) with random weights (seed 0) written to a temporary directory,
/// loaded, and the directory deleted.
pub fn demo_model(
    kind: PolicyKind,
    placement: Placement,
) -> anyhow::Result<impl FnOnce() -> Result<Policy, ModelError> + Send + 'static> {
    let dir = tempfile::Builder::new()
        .prefix("vla-attc-demo-")
        .tempdir()
        .context("cannot make a temporary directory for the demo model")?;
    Ok(move || {
        make_tiny::write_checkpoint(&MakeTinyOptions {
            kind,
            preset: Preset::Tiny,
            seed: 0,
            out: dir.path().to_path_buf(),
        })?;
        // `dir` is dropped (deleted) once the weights are in memory.
        Policy::load(
            dir.path(),
            &LoadOptions {
                tokenizer: None,
                placement,
            },
        )
    })
}
