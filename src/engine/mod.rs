//! The paper's logic and the concurrency around the model: requests validated by their
//! constructors ([`request`]), the [`Engine`] handle, the model worker and its queue, the
//! clutch, DTW, the tournament, calibration and the context store.

pub mod admission;
mod batch;
pub mod calibration;
mod chunk;
pub mod clutch;
pub mod config;
pub mod contexts;
mod demo;
pub mod dtw;
pub mod error;
pub mod fields;
pub mod noise;
mod protocol;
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
pub use calibration::ClutchDefaults;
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
