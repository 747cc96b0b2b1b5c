//! Compiles `proto/descrl/v1/*.proto` with `protox` (a protobuf compiler in Rust, so
//! no system `protoc` is needed) and generates the prost messages, and with the
//! `grpc` feature the tonic clients/servers, from the resulting descriptor set.

use std::path::PathBuf;

const FILES: &[&str] = &[
    "descrl/v1/tensor.proto",
    "descrl/v1/segment.proto",
    "descrl/v1/learner.proto",
    "descrl/v1/teacher.proto",
    "descrl/v1/simulator.proto",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = PathBuf::from("proto");
    let files: Vec<PathBuf> = FILES.iter().map(|f| root.join(f)).collect();
    for f in &files {
        println!("cargo:rerun-if-changed={}", f.display());
    }
    let fds = protox::compile(&files, [&root])?;
    // Every `bytes` field decodes into `bytes::Bytes`: decoding a tensor from a
    // `Bytes` buffer shares it instead of copying the payload.
    #[cfg(feature = "grpc")]
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .bytes(".")
        .compile_fds(fds)?;
    #[cfg(not(feature = "grpc"))]
    prost_build::Config::new().bytes(["."]).compile_fds(fds)?;
    Ok(())
}
