//! Generated protobuf and tonic types of `proto/vla_attc/v1/policy.proto`: a leaf shared by
//! the gRPC front end (`api`) and the gRPC client (`loadtest`).

#![allow(clippy::all, clippy::pedantic, missing_docs)]

tonic::include_proto!("vla_attc.v1");

/// The encoded file descriptor set of the proto, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/vla_attc_v1_descriptor.bin"));
