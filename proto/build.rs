//! Compiles `proto/drfsearch/v1/*.proto` with protox (pure Rust, no system `protoc`), generates
//! the tonic/prost code, and writes the encoded file descriptor set that gRPC reflection serves
//! (`tonic-prost-build`'s `compile_fds` does not write it itself).

use std::path::PathBuf;

use prost::Message;

const PROTOS: [&str; 5] = [
    "proto/drfsearch/v1/scenario.proto",
    "proto/drfsearch/v1/settings.proto",
    "proto/drfsearch/v1/results.proto",
    "proto/drfsearch/v1/search_service.proto",
    "proto/drfsearch/v1/work_service.proto",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    for p in PROTOS {
        println!("cargo:rerun-if-changed={p}");
    }
    println!("cargo:rerun-if-changed=build.rs");
    let fds = protox::compile(PROTOS, ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("drfsearch_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        // Malformed requests are the sender's fault: InvalidArgument, not Internal.
        .codec_path("crate::codec::Codec")
        // A lease's window is sent as the coordinator holds it: a clone of the bytes is a
        // reference count, not a copy of a few hundred kB.
        .bytes(".drfsearch.v1.ShardLease.scenario")
        .bytes(".drfsearch.v1.TrainingJob.scenario")
        .compile_fds(fds)?;
    Ok(())
}
