//! Compiles `proto/vlngpt.proto` with protox (no protoc needed); the generated code stays
//! in OUT_DIR.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/vlngpt.proto");
    let descriptors = protox::compile(["proto/vlngpt.proto"], ["proto"])?;
    tonic_prost_build::configure().bytes(".vlngpt.v1").compile_fds(descriptors)?;
    Ok(())
}
