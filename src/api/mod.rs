//! The gRPC front end: the only module that sees generated proto types.
//!
//! Request path: [`service::PolicyApi`] handler -> [`validate`] (proto -> validated domain
//! values, every field destructured) -> [`crate::engine::service::Engine`] -> [`convert`]
//! (domain -> proto) -> response; errors go through the one mapping in [`status`].
//! [`server`] starts tonic with health, reflection and message size limits.

pub mod auth;
pub mod caller;
pub mod control;
pub mod convert;
pub mod metrics;
pub mod server;
pub mod service;
pub mod status;
pub mod validate;

/// Generated protobuf and tonic types of `proto/vla_attc/v1/policy.proto`.
#[allow(clippy::all, clippy::pedantic, missing_docs)]
pub mod pb {
    tonic::include_proto!("vla_attc.v1");

    /// The encoded file descriptor set of the proto, for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/vla_attc_v1_descriptor.bin"));
}
