//! The paper's logic served, and the concurrency around the model: requests validated by
//! their constructors ([`request`]), the [`Engine`] handle, the model worker and its queue,
//! the clutch's machine and the context store. The algorithms it runs (DTW, the noise
//! rows, the tournament, calibration) are in [`crate::method`].

pub mod admission;
mod batch;
mod chunk;
pub mod clutch;
pub mod config;
pub mod contexts;
mod demo;
pub mod error;
pub mod fields;
mod lanes;
mod protocol;
pub mod request;
pub mod rtc;
pub mod scheduler;
pub mod service;
mod share;
pub mod types;
pub mod worker;

pub use crate::method::calibration::ClutchDefaults;
pub use crate::model::RtcSchedule;
pub use admission::AdmissionLimits;
pub use chunk::ChunkInput;
pub use config::{CriticSource, DemoCalibration, EngineConfig, IterationHook, SchedulerConfig};
pub use error::EngineError;
pub use fields::{Field, FieldNames, PlainNames, RtcPart};
pub use request::{
    ActRequest, Clutch, ClutchOptions, CompareRequest, Noise, NoiseSpec, Observation,
    PrefillRequest, Rules, SampleRequest,
};
pub use rtc::{Rtc, RtcOptions, RtcStream, StreamRtc};
pub use service::Engine;
pub use types::{
    ActOutput, Caller, Chunks, ClutchMode, ClutchSettings, CompareOutput, ContextId, Deliberation,
    EngineInfo, EngineStats, Limits, PrefillOutput, RtcReport, SampleOutput, Selector, Shed,
    Timing,
};
