//! `make-tiny`: writes a random checkpoint in the full LeRobot layout (config.json,
//! model.safetensors, pre/post processor JSON + normalizer safetensors, tokenizer.json and
//! the `vla_attc.json` sidecar) that [`crate::model::Policy::load`] reads back: PI0 / PI0.5
//! in `pi`, SmolVLA in `smolvla`; what both share in `common`.
//!
//! Weights are drawn like the shared fixtures: matrices N(0, 1/fan_in), vectors
//! 0.1·N(0, 1), from a ChaCha8 stream seeded by `--seed`, so a seed always gives the same
//! checkpoint.

mod common;
mod pi;
mod smolvla;

use common::create_dir;
pub use common::{
    tokenizer_json, Features, MakeTinyOptions, Preset, ACTION_DIM, CAMERAS, LIBERO_CAMERAS,
    SMOLVLA_ACTION_DIM, SMOLVLA_CAMERAS, SMOLVLA_STATE_DIM, STATE_DIM,
};

use super::{ModelError, PolicyKind, Result};

/// Writes a random checkpoint directory with the family's default features
/// ([`Features::default_for`]).
pub fn write_checkpoint(opts: &MakeTinyOptions) -> Result<()> {
    write_checkpoint_with(opts, &Features::default_for(opts.kind))
}

/// Writes a random checkpoint directory whose image features are `cameras` (the other
/// features the family's defaults: PI state 8, actions 7; [`LIBERO_CAMERAS`] gives
/// LIBERO-shaped features for PI, [`Features::libero`] for any family).
pub fn write_checkpoint_with_cameras(opts: &MakeTinyOptions, cameras: &[&str]) -> Result<()> {
    write_checkpoint_with(
        opts,
        &Features {
            cameras: cameras.iter().map(|c| c.to_string()).collect(),
            ..Features::default_for(opts.kind)
        },
    )
}

/// Writes a random checkpoint directory declaring `features`.
pub fn write_checkpoint_with(opts: &MakeTinyOptions, features: &Features) -> Result<()> {
    if features.cameras.is_empty() {
        return Err(ModelError::invalid(
            "cameras",
            "a checkpoint needs at least one camera",
        ));
    }
    create_dir(&opts.out)?;
    match opts.kind {
        PolicyKind::Pi0 | PolicyKind::Pi05 => pi::write(opts, features),
        PolicyKind::SmolVla => smolvla::write(opts, features),
    }
}
