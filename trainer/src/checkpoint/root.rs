//! Where a run's checkpoints live, by URL: a local directory (a path or `file://`), written
//! with the rename protocol of the module documentation, or an object store, written with
//! the manifest-last protocol of [`super::remote`]. Callers name a root or a checkpoint by
//! its URL and never see which.

use std::path::{Path, PathBuf};

use sgwam_dataset::{StoreLocation, local_path};
use tch::Tensor;

use super::remote::{self, LocalCopy};
use super::{
    Checkpoint, CheckpointError, CheckpointWriter, RetentionPolicy, apply_retention, latest_valid,
    list_checkpoints, parse_step_dir_name, read_checkpoint, remove_stale_temp_dirs, step_dir_name,
};

/// The root directory of a run's checkpoints.
#[derive(Debug, Clone)]
pub enum CheckpointRoot {
    Local(PathBuf),
    Remote(StoreLocation),
}

impl CheckpointRoot {
    /// The root named by `url`: a local path, `file://`, or an object-store URL (which this
    /// build must support: see `sgwam_dataset::StoreLocation`). Nothing is created or read.
    pub fn open(url: &str) -> Result<CheckpointRoot, CheckpointError> {
        if let Some(path) = local_path(url) {
            return Ok(CheckpointRoot::Local(path));
        }
        let location =
            StoreLocation::open(url, false).map_err(CheckpointError::store(Path::new(url), "."))?;
        Ok(CheckpointRoot::Remote(location))
    }

    /// A local root.
    pub fn local(path: impl Into<PathBuf>) -> CheckpointRoot {
        CheckpointRoot::Local(path.into())
    }

    /// The root `<self>/<name>` (e.g. a run directory's `checkpoints`).
    pub fn child(&self, name: &str) -> CheckpointRoot {
        match self {
            CheckpointRoot::Local(path) => CheckpointRoot::Local(path.join(name)),
            CheckpointRoot::Remote(location) => CheckpointRoot::Remote(location.child(name)),
        }
    }

    /// The root's URL: `file://<path>` for a local root.
    pub fn url(&self) -> String {
        match self {
            CheckpointRoot::Local(path) => format!("file://{}", path.display()),
            CheckpointRoot::Remote(location) => location.url().to_string(),
        }
    }

    /// The URL of the checkpoint of `step` under this root.
    pub fn checkpoint_url(&self, step: u64) -> String {
        format!("{}/{}", self.url(), step_dir_name(step))
    }

    /// Starts the checkpoint of `step`; nothing is visible until [`PendingCheckpoint::commit`].
    pub fn begin(&self, step: u64) -> Result<PendingCheckpoint, CheckpointError> {
        match self {
            CheckpointRoot::Local(path) => Ok(PendingCheckpoint {
                writer: CheckpointWriter::begin(path, step)?,
                root: self.clone(),
                _staging: None,
            }),
            CheckpointRoot::Remote(location) => {
                let shown = Path::new(location.url());
                let staging = LocalCopy::new("checkpoint-upload")
                    .map_err(CheckpointError::io(shown, ".", "stage"))?;
                Ok(PendingCheckpoint {
                    writer: CheckpointWriter::begin(staging.path(), step)?,
                    root: self.clone(),
                    _staging: Some(staging),
                })
            }
        }
    }

    /// The committed checkpoints' steps, ascending, unverified. A missing root has none.
    pub fn steps(&self) -> Result<Vec<u64>, CheckpointError> {
        match self {
            CheckpointRoot::Local(path) => Ok(list_checkpoints(path)?
                .into_iter()
                .map(|(step, _)| step)
                .collect()),
            CheckpointRoot::Remote(location) => Ok(remote::scan(location)?.0),
        }
    }

    /// Reads and verifies the checkpoint of `step`.
    pub fn read(&self, step: u64) -> Result<Checkpoint, CheckpointError> {
        match self {
            CheckpointRoot::Local(path) => read_checkpoint(&path.join(step_dir_name(step))),
            CheckpointRoot::Remote(location) => {
                remote::download(&location.child(&step_dir_name(step)))
            }
        }
    }

    /// The newest checkpoint that passes verification, skipping (with a warning) newer ones
    /// that do not.
    pub fn latest_valid(&self) -> Result<Option<Checkpoint>, CheckpointError> {
        match self {
            CheckpointRoot::Local(path) => latest_valid(path),
            CheckpointRoot::Remote(_) => {
                for step in self.steps()?.into_iter().rev() {
                    match self.read(step) {
                        Ok(checkpoint) => return Ok(Some(checkpoint)),
                        Err(err) => tracing::warn!(step, %err, "skipping an invalid checkpoint"),
                    }
                }
                Ok(None)
            }
        }
    }

    /// One small file of the checkpoint of `step`, unverified (retention reads a metric from
    /// it); `None` when it cannot be read.
    pub fn read_file(&self, step: u64, file: &str) -> Option<Vec<u8>> {
        let relative = format!("{}/{file}", step_dir_name(step));
        match self {
            CheckpointRoot::Local(path) => std::fs::read(path.join(relative)).ok(),
            CheckpointRoot::Remote(location) => location.get(&relative).ok().flatten(),
        }
    }

    /// Removes the checkpoints `policy` does not keep (see [`apply_retention`]) and returns
    /// their steps; `metric_of` gives a step's value of the `keep_best` metric. Only the
    /// root's single writer may call it.
    pub fn apply_retention(
        &self,
        policy: &RetentionPolicy,
        metric_of: impl Fn(u64) -> Option<f64>,
    ) -> Result<Vec<u64>, CheckpointError> {
        match self {
            CheckpointRoot::Local(path) => apply_retention(path, policy, |dir| {
                dir.file_name()
                    .and_then(|name| name.to_str())
                    .and_then(parse_step_dir_name)
                    .and_then(&metric_of)
            }),
            CheckpointRoot::Remote(location) => remote::retain(location, policy, metric_of),
        }
    }

    /// Removes what interrupted writes left (hidden local directories, `step-N` prefixes
    /// without a manifest) and returns their names. Call it only while no writer uses the
    /// root, e.g. when a run starts.
    pub fn remove_stale(&self) -> Result<Vec<String>, CheckpointError> {
        match self {
            CheckpointRoot::Local(path) => Ok(remove_stale_temp_dirs(path)?
                .into_iter()
                .map(|dir| dir.display().to_string())
                .collect()),
            CheckpointRoot::Remote(location) => {
                let (_, partial) = remote::scan(location)?;
                for name in &partial {
                    remote::remove(location, name)?;
                }
                Ok(partial)
            }
        }
    }
}

/// Reads and verifies the checkpoint at `url`: a local directory (a path or `file://`), or a
/// checkpoint's prefix on an object store, downloaded into a temporary directory that lives as
/// long as the returned [`Checkpoint`].
pub fn open_checkpoint(url: &str) -> Result<Checkpoint, CheckpointError> {
    if let Some(path) = local_path(url) {
        return read_checkpoint(&path);
    }
    let location = StoreLocation::open(url.trim_end_matches('/'), false)
        .map_err(CheckpointError::store(Path::new(url), "."))?;
    remote::download(&location)
}

/// A checkpoint being written under a [`CheckpointRoot`]: the local writer, in the root itself
/// or in a staging directory that [`Self::commit`] uploads.
#[derive(Debug)]
pub struct PendingCheckpoint {
    writer: CheckpointWriter,
    root: CheckpointRoot,
    /// The staging directory of a remote root, removed once the upload is done (or failed).
    _staging: Option<LocalCopy>,
}

impl PendingCheckpoint {
    /// See [`CheckpointWriter::tensors`].
    pub fn tensors<S: AsRef<str>>(
        &mut self,
        file: &str,
        tensors: &[(S, Tensor)],
    ) -> Result<(), CheckpointError> {
        self.writer.tensors(file, tensors)
    }

    /// See [`CheckpointWriter::json`].
    pub fn json<T: serde::Serialize + ?Sized>(
        &mut self,
        file: &str,
        value: &T,
    ) -> Result<(), CheckpointError> {
        self.writer.json(file, value)
    }

    /// See [`CheckpointWriter::bytes`].
    pub fn bytes(&mut self, file: &str, bytes: &[u8]) -> Result<(), CheckpointError> {
        self.writer.bytes(file, bytes)
    }

    /// Publishes the checkpoint and returns its URL.
    pub fn commit(self) -> Result<String, CheckpointError> {
        let step = self.writer.step();
        let committed = self.writer.commit()?;
        if let CheckpointRoot::Remote(location) = &self.root {
            remote::upload(location, &committed, step)?;
        }
        Ok(self.root.checkpoint_url(step))
    }
}
