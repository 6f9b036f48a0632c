//! Compiles `sqdm/learner/v1/learner.proto` with protox (pure Rust), so a fresh machine needs no
//! system `protoc`.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = ["sqdm/learner/v1/learner.proto"];
    println!("cargo:rerun-if-changed=sqdm");
    let fds = protox::compile(protos, ["."])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    let descriptor_path = out.join("sqdm_learner_descriptor.bin");
    std::fs::write(&descriptor_path, prost::Message::encode_to_vec(&fds))?;
    tonic_prost_build::configure()
        .file_descriptor_set_path(&descriptor_path)
        .skip_protoc_run()
        // Bytes that are not a valid request are the client's: INVALID_ARGUMENT, not INTERNAL.
        .codec_path("crate::codec::LearnerCodec")
        .compile_fds(fds)?;
    Ok(())
}
