//! Compiles the .proto files with protox (pure Rust, no system protoc) and
//! keeps the FileDescriptorSet for gRPC reflection and MCAP schemas.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // The Foxglove schemas recordings also carry come from the `foxglove`
    // crate (e3pose-server), not from here.
    let protos = ["proto/e3pose/v1/e3pose.proto"];
    for p in protos {
        println!("cargo:rerun-if-changed={p}");
    }
    let descriptors = protox::compile(protos, ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("e3pose_descriptor.bin"),
        prost::Message::encode_to_vec(&descriptors),
    )?;
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .compile_fds(descriptors)?;
    Ok(())
}
