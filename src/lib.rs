//! vla-attc: a gRPC inference server for PI0 / PI0.5 robot policies with adaptive
//! test-time compute (VLA-ATTC). Dependencies point one way (`docs/ARCHITECTURE.md`):
//! front ends (`api`, `openpi`, `jobs`) -> `engine` -> `model`, with the leaves `domain`,
//! `telemetry`, `shutdown` and `proto` shared; `cli` composes them.

pub mod api;
pub mod auth;
pub mod cli;
pub mod dataset;
pub mod domain;
pub mod engine;
pub mod jobs;
pub mod loadtest;
pub mod model;
pub mod openpi;
pub mod proto;
pub mod shutdown;
pub mod telemetry;
