// Compiles proto/scipad/v1/scipad.proto with protox (pure Rust), so no system `protoc` is needed.
fn main() -> Result<(), Box<dyn std::error::Error>> {
    // Read at run time, not baked in with env!(): a cached build script must still find the
    // proto file when the same target folder serves a clone at another path.
    let root = format!("{}/../../proto", std::env::var("CARGO_MANIFEST_DIR")?);
    let file = format!("{root}/scipad/v1/scipad.proto");
    println!("cargo:rerun-if-changed={file}");
    let descriptors = protox::compile([&file], [&root])?;
    tonic_prost_build::configure()
        .bytes(".")
        .compile_fds(descriptors)?;
    Ok(())
}
