//! `make-tiny`: writes a random checkpoint in the full LeRobot layout (config.json,
//! model.safetensors, pre/post processor JSON + normalizer safetensors, tokenizer.json and
//! the `vla_attc.json` sidecar) that [`crate::model::Policy::load`] reads back.

use std::path::PathBuf;

use super::{PolicyKind, Result};

/// Size presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// The fixture-sized `dummy` Gemma (64 wide, 4 deep) with a 32-wide SigLIP.
    Tiny,
    /// PI0 proportions at 1/4 width and 1/3 depth (SPEC section 7): the performance yardstick.
    Bench,
}

/// What to write.
#[derive(Debug, Clone)]
pub struct MakeTinyOptions {
    pub kind: PolicyKind,
    pub preset: Preset,
    pub seed: u64,
    pub out: PathBuf,
}

/// Writes a random checkpoint directory.
pub fn write_checkpoint(_opts: &MakeTinyOptions) -> Result<()> {
    todo!()
}
