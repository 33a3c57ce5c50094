//! Compiles `sgwam/v1/*.proto` with `protox` (pure Rust, no system `protoc`) into `OUT_DIR`,
//! and writes the encoded descriptor set that the reflection service serves.

use std::path::PathBuf;

use prost::Message;

/// Every proto file of the API, relative to this crate's root (which is the include root).
const PROTO_FILES: &[&str] = &[
    "sgwam/v1/common.proto",
    "sgwam/v1/job.proto",
    "sgwam/v1/policy.proto",
    "sgwam/v1/sweep.proto",
    "sgwam/v1/worker.proto",
];

/// Messages that job and sweep files (YAML/JSON) are read into: serde on the generated type
/// keeps the file format equal to the proto field names with no second copy of the schema.
const SERDE_MESSAGES: &[&str] = &[
    ".sgwam.v1.JobSpec",
    ".sgwam.v1.TrainingConfig",
    ".sgwam.v1.EvaluationSpec",
    ".sgwam.v1.SweepSpec",
    ".sgwam.v1.SearchParameter",
    ".sgwam.v1.EarlyStopping",
];

/// Enum-typed fields of those messages, and the serde adapter that writes them as short
/// lower-case names (`device: cuda`) instead of the wire's integers.
const SERDE_ENUM_FIELDS: &[(&str, &str)] = &[
    (".sgwam.v1.JobSpec.device", "crate::serde_enum::device_kind"),
    (
        ".sgwam.v1.SweepSpec.method",
        "crate::serde_enum::search_method",
    ),
    (
        ".sgwam.v1.SweepSpec.objective_goal",
        "crate::serde_enum::metric_goal",
    ),
    (
        ".sgwam.v1.EarlyStopping.goal",
        "crate::serde_enum::metric_goal",
    ),
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=sgwam");
    let file_descriptor_set = protox::Compiler::new(["."])?
        .include_imports(true)
        .include_source_info(true)
        .open_files(PROTO_FILES)?
        .file_descriptor_set();

    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out_dir.join("sgwam_v1_descriptor.bin"),
        file_descriptor_set.encode_to_vec(),
    )?;

    let mut builder = tonic_prost_build::configure()
        .build_client(true)
        .build_server(true);
    for message in SERDE_MESSAGES {
        builder = builder
            .type_attribute(message, "#[derive(serde::Serialize, serde::Deserialize)]")
            .type_attribute(message, "#[serde(default, deny_unknown_fields)]");
    }
    for (field, adapter) in SERDE_ENUM_FIELDS {
        builder = builder.field_attribute(field, format!("#[serde(with = \"{adapter}\")]"));
    }
    builder.compile_fds(file_descriptor_set)?;
    Ok(())
}
