//! Generates the gRPC API (`proto/hdmi.proto`) with tonic; `protoc` comes from Debian's
//! `protobuf-compiler` (ops/setup.sh installs it).

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("hdmi_descriptor.bin"))
        .compile_protos(&["proto/hdmi.proto"], &["proto"])?;
    println!("cargo:rerun-if-changed=proto/hdmi.proto");
    Ok(())
}
