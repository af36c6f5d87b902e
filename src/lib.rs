//! vla-attc: a gRPC inference server for LeRobot's PI0 / PI0.5 / SmolVLA robot policies
//! with adaptive test-time compute (VLA-ATTC). Dependencies point one way
//! (`docs/ARCHITECTURE.md`): front ends (`api`, `openpi`, `jobs`) -> `engine` -> `model`,
//! with the leaves `domain`, `method` (the paper's algorithms), `telemetry`,
//! `shutdown` and `proto` shared; `cli` composes them.

/// `--features mimalloc`: mimalloc as the allocator of every binary built on this crate.
/// glibc's malloc serves each block over its mmap threshold (at most 32 MiB) with a fresh
/// `mmap` and unmaps it on `free`, so the activations of a batched prefill (`[sum P, mlp]`:
/// 37 MB for 4 bench observations) are page-faulted in again at every layer; mimalloc keeps
/// freed memory for reuse (bench preset: a prefill of 4 observations ~10 % faster in
/// adjacent runs, its page faults cut 28-fold; the debug test binaries about twice as
/// fast). It also keeps what loading the model freed: resident memory after load 411 MB
/// instead of 312 MB on the bench preset, past the server's memory bound, so it is not the
/// default (docs/MODEL.md). `serve` gets the reuse from glibc itself instead, once the model
/// is loaded (`cli::alloc`).
#[cfg(feature = "mimalloc")]
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

pub mod api;
pub mod auth;
pub mod cli;
pub mod dataset;
pub mod domain;
pub mod engine;
pub mod jobs;
pub mod loadtest;
pub mod method;
pub mod model;
pub mod openpi;
pub mod proto;
pub mod shutdown;
pub mod telemetry;
