//! The library's one error type.
//!
//! Every variant names where the problem is (store URL, shard, episode, file, key) so that a
//! message read in a job log is enough to find the damaged input without a debugger.

use std::path::PathBuf;

/// Result alias used throughout the crate.
pub type Result<T, E = DatasetError> = std::result::Result<T, E>;

/// Errors raised while reading, writing, importing or loading demonstration data.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// The URL could not be turned into an object store location.
    #[error("invalid store URL {url:?}: {reason}")]
    InvalidUrl { url: String, reason: String },

    /// The object store failed (I/O, permissions, network).
    #[error("object store error at {location}: {source}")]
    ObjectStore {
        location: String,
        #[source]
        source: object_store::Error,
    },

    /// No manifest at the URL: the store does not exist or was never published.
    #[error("no store at {url} (no manifest.json; an unfinished write leaves none)")]
    NotFound { url: String },

    /// A store already exists where a new one was to be written.
    #[error("a store already exists at {url}; pass overwrite to replace it")]
    AlreadyExists { url: String },

    /// The manifest cannot be parsed or is inconsistent.
    #[error("bad manifest at {url}: {reason}")]
    BadManifest { url: String, reason: String },

    /// The store was written by an incompatible format version.
    #[error("store {url} has format version {found}; this build reads {supported:?}")]
    UnsupportedVersion {
        url: String,
        found: u32,
        supported: Vec<u32>,
    },

    /// A shard's bytes do not match what the manifest or its index promise.
    #[error("damaged shard {shard}{}: {reason}", episode_suffix(*.episode, *.frame))]
    DamagedShard {
        shard: String,
        episode: Option<u64>,
        frame: Option<u64>,
        reason: String,
    },

    /// An image could not be encoded or decoded.
    #[error("image codec error ({context}): {reason}")]
    Codec { context: String, reason: String },

    /// A request for data that the store does not hold.
    #[error("episode {episode} frame {frame} is out of range: {reason}")]
    OutOfRange {
        episode: u64,
        frame: u64,
        reason: String,
    },

    /// Input to an importer is malformed. Names the file, the episode and the key.
    #[error("bad input {file}{}{}: {reason}",
        .episode.as_ref().map(|e| format!(", episode {e}")).unwrap_or_default(),
        .key.as_ref().map(|k| format!(", key {k:?}")).unwrap_or_default())]
    BadInput {
        file: PathBuf,
        episode: Option<String>,
        key: Option<String>,
        reason: String,
    },

    /// A configuration value is invalid.
    #[error("invalid configuration: {field}: {reason}")]
    InvalidConfig { field: String, reason: String },

    /// Filesystem error outside the object store (importer inputs).
    #[error("i/o error on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// The configured teacher-feature cache does not exist.
    #[error(
        "no teacher-feature cache at {url} (no cache.json); build it with \
             `sgwam-dataset teacher-cache --store {store} --teacher DIR`"
    )]
    TeacherCacheMissing { url: String, store: String },

    /// A teacher-feature cache whose build was interrupted.
    #[error(
        "the teacher-feature cache at {url} is incomplete ({done} of {total} episodes, \
             no cache.json); resume it with \
             `sgwam-dataset teacher-cache --store {store} --teacher DIR --out {url}`"
    )]
    TeacherCacheIncomplete {
        url: String,
        store: String,
        done: u64,
        total: u64,
    },

    /// A teacher-feature cache of another store, teacher or preprocessing.
    #[error(
        "the teacher-feature cache at {url} is stale: {reason}; rebuild it with \
             `sgwam-dataset teacher-cache --store {store} --teacher DIR`"
    )]
    StaleTeacherCache {
        url: String,
        store: String,
        reason: String,
    },

    /// A teacher-cache file is damaged.
    #[error("damaged teacher-cache file {file}{}: {reason}",
        .frame.map(|f| format!(" (frame {f})")).unwrap_or_default())]
    DamagedTeacherCache {
        file: String,
        frame: Option<u64>,
        reason: String,
    },

    /// A loader worker thread died or the pipeline was shut down.
    #[error("loader pipeline failed: {0}")]
    Pipeline(String),
}

fn episode_suffix(episode: Option<u64>, frame: Option<u64>) -> String {
    match (episode, frame) {
        (Some(e), Some(f)) => format!(" (episode {e}, frame {f})"),
        (Some(e), None) => format!(" (episode {e})"),
        _ => String::new(),
    }
}

impl DatasetError {
    /// A [`DatasetError::BadInput`] for an importer, with the episode and key when known.
    pub fn bad_input(
        file: impl Into<PathBuf>,
        episode: Option<&str>,
        key: Option<&str>,
        reason: impl Into<String>,
    ) -> Self {
        DatasetError::BadInput {
            file: file.into(),
            episode: episode.map(str::to_owned),
            key: key.map(str::to_owned),
            reason: reason.into(),
        }
    }

    /// A [`DatasetError::InvalidConfig`].
    pub fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        DatasetError::InvalidConfig {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// Whether the store or its teacher cache is missing, unreachable or damaged (rather than
    /// the request or the code being wrong): reading it again will not help.
    pub fn is_store_fault(&self) -> bool {
        matches!(
            self,
            DatasetError::InvalidUrl { .. }
                | DatasetError::ObjectStore { .. }
                | DatasetError::NotFound { .. }
                | DatasetError::BadManifest { .. }
                | DatasetError::UnsupportedVersion { .. }
                | DatasetError::DamagedShard { .. }
                | DatasetError::Io { .. }
                | DatasetError::TeacherCacheMissing { .. }
                | DatasetError::TeacherCacheIncomplete { .. }
                | DatasetError::StaleTeacherCache { .. }
                | DatasetError::DamagedTeacherCache { .. }
        )
    }
}
