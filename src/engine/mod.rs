//! The paper's logic and the concurrency around the model.

pub mod calibration;
pub mod contexts;
pub mod dtw;
pub mod error;
pub mod noise;
pub mod service;
pub mod tournament;
pub mod worker;
