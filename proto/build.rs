//! Compiles `proto/vlngpt.proto` with protox (no protoc needed); the generated code stays
//! in OUT_DIR.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/vlngpt.proto");
    let descriptors = protox::compile(["proto/vlngpt.proto"], ["proto"])?;
    // malformed requests are the client's fault: INVALID_ARGUMENT, not tonic's INTERNAL
    tonic_prost_build::configure()
        .bytes(".vlngpt.v1")
        .codec_path("crate::grpc_codec::StrictCodec")
        .compile_fds(descriptors)?;
    Ok(())
}
