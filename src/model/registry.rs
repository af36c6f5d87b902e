//! The registry of families: `config.json`'s `type` ([`PolicyKind`]) picks the family's
//! loader, and what every family must satisfy is checked once here.

use super::family::{Loaded, Source};
use super::{ModelError, PolicyKind, Result};

/// The registry of families: loads `kind`'s network from `src`, then checks what every
/// family must satisfy.
pub fn load(kind: PolicyKind, src: &Source<'_>) -> Result<Loaded> {
    let loaded = match kind {
        PolicyKind::Pi0 | PolicyKind::Pi05 => super::pi::load(src)?,
        PolicyKind::SmolVla => super::smolvla::load(src)?,
    };
    let info = &loaded.info;
    if info.state_dim > info.max_state_dim || info.action_dim > info.max_action_dim {
        return Err(ModelError::Checkpoint {
            path: src.dir.join("config.json"),
            msg: format!(
                "state dim {} / action dim {} exceed max_state_dim {} / max_action_dim {}",
                info.state_dim, info.action_dim, info.max_state_dim, info.max_action_dim
            ),
        });
    }
    Ok(loaded)
}

/// `tokenizer_max_length` when `config.json` does not say (LeRobot's class defaults).
pub fn default_tokenizer_max_length(kind: PolicyKind) -> usize {
    match kind {
        PolicyKind::Pi0 | PolicyKind::SmolVla => 48,
        PolicyKind::Pi05 => 200,
    }
}
