//! The gRPC front end: the only module that sees generated proto types.
//!
//! Request path: [`service::PolicyApi`] handler -> [`validate`] (proto -> validated domain
//! values, every field destructured) -> [`crate::engine::Engine`] -> [`convert`]
//! (domain -> proto) -> response; errors go through the one mapping in [`status`].
//! [`server`] starts tonic with health, reflection and message size limits.

pub mod auth;
pub mod caller;
pub mod control;
pub mod convert;
mod listener;
pub mod metrics_layer;
pub mod server;
pub mod service;
pub mod status;
pub mod validate;

// The generated proto types, under the name the handlers use.
use crate::proto as pb;
