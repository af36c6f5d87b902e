//! The policy network in pure candle: no tokio, tonic or proto types here.
//!
//! A [`Policy`] is a loaded LeRobot PI0 / PI0.5 checkpoint. The request path through it is
//! `preprocess` (decode, resize-with-pad, normalize, tokenize) -> `prefill` (SigLIP + Gemma
//! VLM once, into an immutable [`PrefixContext`]) -> `sample` (N Euler integrations of the
//! action expert that all read the same prefix K/V) -> `postprocess` (slice + unnormalize).

mod error;
pub use error::ModelError;

pub type Result<T> = std::result::Result<T, ModelError>;

/// Which policy family a checkpoint is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyKind {
    Pi0,
    Pi05,
}

impl PolicyKind {
    /// The name used in `config.json` (`"type"`) and in `ModelInfo.model_type`.
    pub fn as_str(&self) -> &'static str {
        match self {
            PolicyKind::Pi0 => "pi0",
            PolicyKind::Pi05 => "pi05",
        }
    }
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
    pub vocab_size: usize,
    pub tokenizer_max_length: usize,
}

pub use crate::domain::{Pixels, RawImage, RawObservation};

mod policy;
pub use policy::{LoadOptions, Policy, PrefixContext, PreparedObservation, StepGroup, MASK_VALUE};
pub mod rtc;
pub use rtc::{Guidance, RtcConfig, RtcSchedule};
pub mod config;
pub mod critic;
pub mod gemma;
pub mod image;
mod kernels;
pub mod layers;
pub mod make_tiny;
pub mod placement;
pub mod preprocess;
pub use placement::{Placement, Precision};
pub use preprocess::Preprocessor;
pub mod processor;
pub mod siglip;
pub mod weights;
