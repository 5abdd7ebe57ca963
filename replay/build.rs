//! Compiles `proto/opr/episode.proto`: the Rust message type (prost) and the FileDescriptorSet
//! that the episode log stores as its protobuf schema, both from the one file.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/opr/episode.proto");
    let descriptors = protox::compile(["opr/episode.proto"], ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("episode_descriptor.bin"), prost::Message::encode_to_vec(&descriptors))?;
    prost_build::Config::new().compile_fds(descriptors)?;
    Ok(())
}
