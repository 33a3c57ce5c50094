//! Errors of the model library. Every variant names what is wrong: the file, the key or the
//! tensor, so a user can fix a checkpoint or an input without reading our code.

use std::path::PathBuf;

/// An error building, loading or running a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}invalid config key `{key}`: {message}", file.as_ref().map(|f| format!("{}: ", f.display())).unwrap_or_default())]
    Config {
        file: Option<PathBuf>,
        key: String,
        message: String,
    },
    #[error("{path}: {message}")]
    SafetensorsFormat { path: PathBuf, message: String },
    #[error("checkpoint {dir} is missing tensor `{name}`{}", if *more > 0 { format!(" (and {more} more)") } else { String::new() })]
    MissingTensor {
        dir: PathBuf,
        name: String,
        more: usize,
    },
    #[error("{file}: unexpected tensor `{name}`, which this model does not have")]
    UnexpectedTensor { file: PathBuf, name: String },
    #[error("{file}: tensor `{name}` has shape {found:?}, the model expects {expected:?}")]
    ShapeMismatch {
        file: PathBuf,
        name: String,
        expected: Vec<i64>,
        found: Vec<i64>,
    },
    #[error("image {path}: {message}")]
    Image { path: PathBuf, message: String },
    #[error("tokenizer {path}: {message}")]
    Tokenizer { path: PathBuf, message: String },
    #[error("input `{name}`: {message}")]
    Input { name: String, message: String },
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

impl From<sgwam_config::ConfigError> for ModelError {
    fn from(error: sgwam_config::ConfigError) -> Self {
        match error {
            sgwam_config::ConfigError::Io { path, source } => ModelError::Io { path, source },
            sgwam_config::ConfigError::Invalid { file, key, message } => {
                ModelError::Config { file, key, message }
            }
        }
    }
}

impl ModelError {
    /// A config value that is wrong, named by its key path (e.g. `model.world_model.lambda`).
    pub fn invalid_config(key: &str, message: impl Into<String>) -> Self {
        ModelError::Config {
            file: None,
            key: key.into(),
            message: message.into(),
        }
    }

    /// Names the file a config error came from.
    pub fn in_file(self, path: &std::path::Path) -> Self {
        match self {
            ModelError::Config { key, message, .. } => ModelError::Config {
                file: Some(path.to_path_buf()),
                key,
                message,
            },
            other => other,
        }
    }
}
