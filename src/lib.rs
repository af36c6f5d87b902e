//! vla-attc: a gRPC inference server for PI0 / PI0.5 robot policies with adaptive
//! test-time compute (VLA-ATTC). Dependencies point one way: `api -> engine -> model`.

pub mod api;
pub mod cli;
pub mod dataset;
pub mod engine;
pub mod jobs;
pub mod loadtest;
pub mod model;
pub mod openpi;
