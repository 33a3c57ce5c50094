//! Errors of the checkpoint store. Every variant names the checkpoint directory (its URL for
//! an object store) and the file in it, so an operator can tell which copy of which file to
//! restore or delete.

use std::path::PathBuf;

use crate::error::ModelError;

/// An error writing, verifying or reading a checkpoint.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {dir}: cannot {action} {file}: {source}")]
    Io {
        dir: PathBuf,
        file: String,
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("checkpoint {dir} is incomplete: it has no {file} (was its write interrupted?)")]
    Incomplete { dir: PathBuf, file: String },
    #[error("checkpoint {dir} is incomplete: its {file} is malformed: {message}")]
    Manifest {
        dir: PathBuf,
        file: String,
        message: String,
    },
    #[error(
        "checkpoint {dir}: {file} has format_version {found}, this build reads only format_version {supported}"
    )]
    UnsupportedVersion {
        dir: PathBuf,
        file: String,
        found: u64,
        supported: u32,
    },
    #[error("checkpoint {dir}: {file} says step {found}, the directory name says step {expected}")]
    StepMismatch {
        dir: PathBuf,
        file: String,
        expected: u64,
        found: u64,
    },
    #[error("checkpoint {dir}: {file} is listed in the manifest but does not exist")]
    MissingFile { dir: PathBuf, file: String },
    #[error("checkpoint {dir}: {file} is {found} bytes, the manifest says {expected}: {}",
        if found < expected { "it is truncated" } else { "it has extra bytes (corrupted)" })]
    WrongSize {
        dir: PathBuf,
        file: String,
        expected: u64,
        found: u64,
    },
    #[error(
        "checkpoint {dir}: {file} is corrupted: its sha256 is {found}, the manifest says {expected}"
    )]
    Corrupted {
        dir: PathBuf,
        file: String,
        expected: String,
        found: String,
    },
    #[error("checkpoint {dir}: {file} is not a valid safetensors file: {message}")]
    Tensors {
        dir: PathBuf,
        file: String,
        message: String,
    },
    #[error("checkpoint {dir}: {file} is not valid JSON: {source}")]
    Json {
        dir: PathBuf,
        file: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("checkpoint {dir}: invalid file name `{file}`: {reason}")]
    InvalidName {
        dir: PathBuf,
        file: String,
        reason: String,
    },
    #[error("checkpoint {dir}: {file} is not listed in its manifest")]
    UnknownFile { dir: PathBuf, file: String },
    #[error("checkpoint {dir}: cannot transfer {file}: {source}")]
    Store {
        dir: PathBuf,
        file: String,
        /// Boxed: an object store's error is large, and every other variant is small.
        #[source]
        source: Box<sgwam_dataset::DatasetError>,
    },
    #[error("checkpoint {dir}: cannot serialize tensors into {file}: {source}")]
    Torch {
        dir: PathBuf,
        file: String,
        #[source]
        source: tch::TchError,
    },
}

impl CheckpointError {
    pub(crate) fn io(
        dir: &std::path::Path,
        file: &str,
        action: &'static str,
    ) -> impl FnOnce(std::io::Error) -> Self {
        let (dir, file) = (dir.to_path_buf(), file.to_string());
        move |source| Self::Io {
            dir,
            file,
            action,
            source,
        }
    }

    pub(crate) fn store(
        dir: &std::path::Path,
        file: &str,
    ) -> impl FnOnce(sgwam_dataset::DatasetError) -> Self {
        let (dir, file) = (dir.to_path_buf(), file.to_string());
        move |source| Self::Store {
            dir,
            file,
            source: Box::new(source),
        }
    }

    /// The same error naming `dir` as the checkpoint: a checkpoint of an object store is
    /// verified in a local copy, and the operator needs to hear of the original.
    pub(crate) fn relocated(mut self, dir: &std::path::Path) -> Self {
        match &mut self {
            Self::Io { dir: at, .. }
            | Self::Incomplete { dir: at, .. }
            | Self::Manifest { dir: at, .. }
            | Self::UnsupportedVersion { dir: at, .. }
            | Self::StepMismatch { dir: at, .. }
            | Self::MissingFile { dir: at, .. }
            | Self::WrongSize { dir: at, .. }
            | Self::Corrupted { dir: at, .. }
            | Self::Tensors { dir: at, .. }
            | Self::Json { dir: at, .. }
            | Self::InvalidName { dir: at, .. }
            | Self::UnknownFile { dir: at, .. }
            | Self::Store { dir: at, .. }
            | Self::Torch { dir: at, .. } => *at = dir.to_path_buf(),
        }
        self
    }

    /// Wraps an error of [`crate::weights::SafetensorsFile`], keeping only its message: the
    /// path it names is already in ours.
    pub(crate) fn tensors(dir: &std::path::Path, file: &str, err: ModelError) -> Self {
        let message = match err {
            ModelError::SafetensorsFormat { message, .. } => message,
            other => other.to_string(),
        };
        Self::Tensors {
            dir: dir.to_path_buf(),
            file: file.to_string(),
            message,
        }
    }
}
