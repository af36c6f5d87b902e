//! What a loaded policy is: its family and the description clients get (cameras, dims,
//! horizon, image size, prompt length, prefix layout).

use super::image;

/// Which policy family a checkpoint is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyKind {
    Pi0,
    Pi05,
    SmolVla,
}

impl PolicyKind {
    /// Every family this server serves.
    pub const ALL: [PolicyKind; 3] = [PolicyKind::Pi0, PolicyKind::Pi05, PolicyKind::SmolVla];

    /// The name used in `config.json` (`"type"`) and in `ModelInfo.model_type`.
    pub fn as_str(&self) -> &'static str {
        match self {
            PolicyKind::Pi0 => "pi0",
            PolicyKind::Pi05 => "pi05",
            PolicyKind::SmolVla => "smolvla",
        }
    }

    /// The family named `name` (`config.json`'s `type`).
    pub fn from_name(name: &str) -> Option<PolicyKind> {
        PolicyKind::ALL.into_iter().find(|k| k.as_str() == name)
    }
}

/// How many prefix tokens an observation becomes (the scheduler's budget unit), beside its
/// prompt tokens.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PrefixLayout {
    /// Tokens per present camera (its image tokens and any special tokens around them).
    pub per_camera: usize,
    /// Tokens an absent camera still takes (SmolVLA's special tokens around an empty
    /// camera), for at most `empty_cameras` absent cameras.
    pub per_empty_camera: usize,
    pub empty_cameras: usize,
    /// Tokens after the prompt (SmolVLA's state token).
    pub trailing: usize,
}

/// What a client needs to know about a loaded policy.
#[derive(Debug, Clone)]
pub struct PolicyInfo {
    pub kind: PolicyKind,
    /// Short camera names (`observation.images.<name>`), in `config.json` order.
    pub cameras: Vec<String>,
    pub state_dim: usize,
    pub action_dim: usize,
    /// Action chunk length H (`chunk_size`).
    pub horizon: usize,
    pub max_state_dim: usize,
    pub max_action_dim: usize,
    pub default_steps: usize,
    pub image_size: usize,
    /// Where resize-with-pad puts the padding (PI: centred; SmolVLA: left and top).
    pub image_pad: image::Pad,
    pub vocab_size: usize,
    pub tokenizer_max_length: usize,
    pub prefix: PrefixLayout,
}
