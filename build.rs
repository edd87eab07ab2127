//! Compiles the API and the Foxglove schemas with a pure-Rust protobuf
//! compiler (no system `protoc`), generates the tonic service, and writes the
//! descriptor sets that reflection and the MCAP schemas embed.
use std::{env, error::Error, fs, path::PathBuf};

use prost::Message;

fn main() -> Result<(), Box<dyn Error>> {
    println!("cargo:rerun-if-changed=proto");
    let out = PathBuf::from(env::var("OUT_DIR")?);
    // Build description written into every MCAP file's `partiflow` record.
    println!(
        "cargo:rustc-env=PARTIFLOW_BUILD={} {}",
        env::var("TARGET").unwrap_or_default(),
        env::var("PROFILE").unwrap_or_default()
    );

    let api = protox::Compiler::new(["proto"])?
        .include_imports(true)
        .include_source_info(true)
        .open_files(["partiflow/v1/simulation.proto"])?
        .file_descriptor_set();
    fs::write(out.join("partiflow_v1_descriptor.bin"), api.encode_to_vec())?;
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .compile_fds(api)?;

    // One self-contained descriptor set per MCAP schema (the schema record's
    // data), and Rust types for both messages.
    for name in ["PointCloud", "Grid"] {
        let set = protox::Compiler::new(["proto"])?
            .include_imports(true)
            .include_source_info(false)
            .open_files([format!("foxglove/{name}.proto")])?
            .file_descriptor_set();
        fs::write(
            out.join(format!("foxglove_{name}.bin")),
            set.encode_to_vec(),
        )?;
    }
    let schemas = protox::Compiler::new(["proto"])?
        .include_imports(true)
        .open_files(["foxglove/PointCloud.proto", "foxglove/Grid.proto"])?
        .file_descriptor_set();
    tonic_prost_build::configure()
        .build_server(false)
        .build_client(false)
        .compile_fds(schemas)?;
    Ok(())
}
