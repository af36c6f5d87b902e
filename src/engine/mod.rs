//! The paper's logic and the concurrency around the model: requests validated by their
//! constructors ([`request`]), the [`Engine`] handle, the model worker and its queue, the
//! clutch, DTW, the tournament, calibration and the context store.

pub mod admission;
mod batch;
pub mod calibration;
pub mod clutch;
pub mod config;
pub mod contexts;
mod demo;
pub mod dtw;
pub mod error;
pub mod noise;
pub mod request;
pub mod rtc;
pub mod scheduler;
pub mod service;
mod share;
pub mod tournament;
pub mod types;
pub mod worker;

pub use crate::model::RtcSchedule;
pub use admission::AdmissionLimits;
pub use clutch::Shed;
pub use config::{CriticSource, DemoCalibration, EngineConfig};
pub use error::EngineError;
pub use request::{
    ActRequest, ChunkInput, Clutch, ClutchOptions, CompareRequest, ContextId, Field, FieldNames,
    Noise, NoiseSpec, Observation, PlainNames, PrefillRequest, SampleRequest,
};
pub use rtc::{Rtc, RtcOptions, RtcPart, RtcReport, RtcStream, StreamRtc};
pub use scheduler::{IterationHook, SchedulerConfig};
pub use service::{ClutchDefaults, Engine};
pub use types::{
    ActOutput, Caller, Chunks, ClutchMode, ClutchSettings, CompareOutput, Deliberation, EngineInfo,
    EngineStats, Limits, PrefillOutput, SampleOutput, Selector, Timing,
};
