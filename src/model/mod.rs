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

/// The pixels of one camera image as a client sends them.
#[derive(Debug, Clone)]
pub enum Pixels {
    /// HWC row-major RGB8.
    Rgb8 {
        height: u32,
        width: u32,
        data: Vec<u8>,
    },
    /// A JPEG or PNG file.
    Encoded(Vec<u8>),
}

/// One camera image, named by its short camera name.
#[derive(Debug, Clone)]
pub struct RawImage {
    pub camera: String,
    pub pixels: Pixels,
}

/// An observation in the client's units: raw state, images, instruction or token ids.
#[derive(Debug, Clone, Default)]
pub struct RawObservation {
    pub images: Vec<RawImage>,
    /// Raw (unnormalized) state, real dims.
    pub state: Vec<f32>,
    pub instruction: String,
    /// Token ids; when non-empty they replace the tokenized instruction.
    pub token_ids: Vec<u32>,
}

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
pub use placement::{Placement, Precision};
pub mod processor;
pub mod siglip;
pub mod weights;
