//! Generates the gRPC service from `proto/coordinator.proto` with protox (pure Rust, so no
//! `protoc` is needed on the build machine).

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/coordinator.proto");
    let descriptors = protox::compile(["coordinator.proto"], ["proto"])?;
    tonic_prost_build::configure().compile_fds(descriptors)?;
    Ok(())
}
