//! The policy network in pure candle: no tokio, tonic or proto types here.
//!
//! A [`Policy`] is a loaded LeRobot checkpoint of one of the flow-matching families
//! ([`PolicyKind`]: PI0, PI0.5, SmolVLA). The request path through it is `preprocess`
//! (decode, resize-with-pad, normalize, tokenize) -> `prefill` (vision tower + VLM once, into
//! an immutable [`PrefixContext`]) -> `sample` (N Euler integrations of the action expert
//! that all read the same prefix K/V) -> `postprocess` (slice + unnormalize).
//!
//! [`Policy`] is the one type the engine and the jobs use; what differs between families
//! lives behind the [`family::Network`] trait (`pi.rs`, `smolvla.rs`), chosen by the
//! registry (`registry.rs`) from `config.json`'s `type`. docs/ARCHITECTURE.md lists the
//! places a new family touches.

mod error;
pub use error::{ModelError, Result};

mod info;
pub use info::{PolicyInfo, PolicyKind, PrefixLayout};

pub use crate::domain::{Pixels, RawImage, RawObservation};

mod policy;
pub use policy::{LoadOptions, Policy, StepGroup};
mod prefix;
pub use prefix::{PrefixContext, PreparedObservation, MASK_VALUE};
mod registry;
pub mod rtc;
pub use rtc::{Guidance, RtcConfig, RtcSchedule};
#[cfg(feature = "openblas")]
pub mod blas;
pub mod config;
pub mod critic;
pub mod decoder;
pub mod family;
pub mod image;
mod kernels;
mod keys;
pub mod layers;
pub mod make_tiny;
pub mod placement;
pub mod preprocess;
pub use placement::{Placement, Precision};
pub use preprocess::Preprocessor;
mod pi;
pub mod processor;
pub mod siglip;
mod smolvla;
pub mod weights;
