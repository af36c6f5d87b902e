//! Compiles `proto/vla_attc/v1/policy.proto` with the pure-Rust `protox` (no system
//! `protoc`) into tonic/prost code, and writes its encoded file descriptor set to
//! `$OUT_DIR/vla_attc_v1_descriptor.bin` for server reflection.

use std::path::PathBuf;

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    const PROTO: &str = "proto/vla_attc/v1/policy.proto";
    println!("cargo:rerun-if-changed={PROTO}");

    let fds = protox::compile([PROTO], ["proto"])?;
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out_dir.join("vla_attc_v1_descriptor.bin"),
        fds.encode_to_vec(),
    )?;

    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}
