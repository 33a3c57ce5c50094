//! The error of a config: the file it came from and the key at fault, by its dotted path
//! (`model.world_model.lambda`), so a user fixes a config without reading our code.

use std::path::{Path, PathBuf};

/// A config that cannot be read or is wrong.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}invalid config key `{key}`: {message}", file.as_ref().map(|f| format!("{}: ", f.display())).unwrap_or_default())]
    Invalid {
        file: Option<PathBuf>,
        /// The dotted path of the key (`optim.warmup_steps`); empty for the document itself.
        key: String,
        message: String,
    },
}

impl ConfigError {
    /// Deserializes `T`, naming a bad value by its dotted path; `root` names the document
    /// itself when the fault is at its top.
    pub fn deserialize_keyed<'de, T, D>(deserializer: D, root: &str) -> Result<T, ConfigError>
    where
        T: serde::Deserialize<'de>,
        D: serde::Deserializer<'de>,
        D::Error: std::fmt::Display,
    {
        serde_path_to_error::deserialize(deserializer).map_err(|err| {
            let key = err.path().to_string();
            ConfigError::Invalid {
                file: None,
                key: if key == "." { root.into() } else { key },
                message: err.into_inner().to_string(),
            }
        })
    }

    /// A config value that is wrong, named by its key path (e.g. `model.world_model.lambda`).
    pub fn invalid(key: &str, message: impl Into<String>) -> Self {
        ConfigError::Invalid {
            file: None,
            key: key.into(),
            message: message.into(),
        }
    }

    /// Names the file a config error came from.
    pub fn in_file(self, path: &Path) -> Self {
        match self {
            ConfigError::Invalid { key, message, .. } => ConfigError::Invalid {
                file: Some(path.to_path_buf()),
                key,
                message,
            },
            other => other,
        }
    }

    /// The dotted path of the key at fault, if the error is about one.
    pub fn key(&self) -> Option<&str> {
        match self {
            ConfigError::Invalid { key, .. } => Some(key),
            ConfigError::Io { .. } => None,
        }
    }

    /// What is wrong, without the key and file.
    pub fn message(&self) -> String {
        match self {
            ConfigError::Invalid { message, .. } => message.clone(),
            other => other.to_string(),
        }
    }
}
