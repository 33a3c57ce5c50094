//! Checkpoints on an object store (`s3://`, `gs://`, `az://`, through `sgwam_dataset`'s
//! [`StoreLocation`]).
//!
//! An object store has no rename, so the commit record does the work of the local protocol's
//! rename: `<root>/step-N/manifest.json` is uploaded after every file it lists, and a
//! `step-N/` without one is not a checkpoint (an upload that did not finish). Replacing or
//! removing a checkpoint deletes its manifest first, so no manifest ever vouches for files
//! that are being replaced. A checkpoint is staged by the local writer in a temporary
//! directory, then uploaded; it is read by downloading it into a temporary directory, where
//! the local reader verifies it, so both stores share one format and one set of checks.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use sgwam_dataset::StoreLocation;

use super::read::parse_manifest;
use super::{
    Checkpoint, CheckpointError, MANIFEST_FILE, RetentionPolicy, parse_step_dir_name,
    read_checkpoint, step_dir_name,
};

/// A private temporary directory, removed with everything in it when dropped.
#[derive(Debug)]
pub struct LocalCopy(PathBuf);

impl LocalCopy {
    /// A fresh directory under the system's temporary directory (`TMPDIR`), which must have
    /// room for a whole checkpoint.
    pub fn new(purpose: &str) -> std::io::Result<LocalCopy> {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or_default();
        let path = std::env::temp_dir().join(format!(
            "sgwam-{purpose}-{}-{nanos:x}{:x}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&path)?;
        Ok(LocalCopy(path))
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for LocalCopy {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The URL of `location` as a path, the form every [`CheckpointError`] names a checkpoint by.
fn shown(location: &StoreLocation) -> PathBuf {
    PathBuf::from(location.url())
}

/// Uploads the committed local checkpoint directory `local` as `<root>/step-N`: any earlier
/// copy of the step is unpublished and removed first, then every file but the manifest goes
/// up, then the manifest.
pub(super) fn upload(root: &StoreLocation, local: &Path, step: u64) -> Result<(), CheckpointError> {
    let name = step_dir_name(step);
    remove(root, &name)?;
    let target = root.child(&name);
    let at = shown(&target);
    let mut files = Vec::new();
    for entry in std::fs::read_dir(local).map_err(CheckpointError::io(local, ".", "list"))? {
        let entry = entry.map_err(CheckpointError::io(local, ".", "list"))?;
        let file = entry.file_name().to_string_lossy().into_owned();
        if file != MANIFEST_FILE {
            files.push(file);
        }
    }
    files.sort();
    for file in files.iter().map(String::as_str).chain([MANIFEST_FILE]) {
        target
            .put_file(file, &local.join(file))
            .map_err(CheckpointError::store(&at, file))?;
    }
    Ok(())
}

/// Downloads and verifies the checkpoint at `location` (a `step-N` prefix or any other name).
/// A prefix without a manifest is [`CheckpointError::Incomplete`]; every error names
/// `location`'s URL.
pub(super) fn download(location: &StoreLocation) -> Result<Checkpoint, CheckpointError> {
    let at = shown(location);
    let manifest_bytes = location
        .get(MANIFEST_FILE)
        .map_err(CheckpointError::store(&at, MANIFEST_FILE))?
        .ok_or_else(|| CheckpointError::Incomplete {
            dir: at.clone(),
            file: MANIFEST_FILE.to_string(),
        })?;
    // Checked before anything else is fetched: a newer format or a hostile name is refused
    // without downloading gigabytes.
    let manifest = parse_manifest(&at, &manifest_bytes)?;
    let copy = LocalCopy::new("checkpoint").map_err(CheckpointError::io(&at, ".", "stage"))?;
    let name = location.url().rsplit('/').next().unwrap_or("checkpoint");
    let dir = copy.path().join(name);
    std::fs::create_dir_all(&dir).map_err(CheckpointError::io(&at, ".", "stage"))?;
    std::fs::write(dir.join(MANIFEST_FILE), &manifest_bytes).map_err(CheckpointError::io(
        &at,
        MANIFEST_FILE,
        "stage",
    ))?;
    for file in manifest.files.keys() {
        match location.get_to_file(file, &dir.join(file)) {
            Ok(_) => {}
            Err(sgwam_dataset::DatasetError::NotFound { .. }) => {
                return Err(CheckpointError::MissingFile {
                    dir: at,
                    file: file.clone(),
                });
            }
            Err(err) => return Err(CheckpointError::store(&at, file)(err)),
        }
    }
    let checkpoint = read_checkpoint(&dir).map_err(|err| err.relocated(&at))?;
    Ok(checkpoint.copied(location.url().to_string(), copy))
}

/// The steps under `root` that have a manifest (committed), ascending, and the names of the
/// `step-N` prefixes that have none (interrupted uploads or removals).
pub(super) fn scan(root: &StoreLocation) -> Result<(Vec<u64>, Vec<String>), CheckpointError> {
    let at = shown(root);
    let mut committed = BTreeSet::new();
    let mut partial = Vec::new();
    for name in root
        .list_dirs("")
        .map_err(CheckpointError::store(&at, "."))?
    {
        let Some(step) = parse_step_dir_name(&name) else {
            continue;
        };
        let manifest = format!("{name}/{MANIFEST_FILE}");
        if root
            .exists(&manifest)
            .map_err(CheckpointError::store(&at, &manifest))?
        {
            committed.insert(step);
        } else {
            partial.push(name);
        }
    }
    Ok((committed.into_iter().collect(), partial))
}

/// Removes `<root>/step-N`: unpublished first (its manifest), then its files.
pub(super) fn remove(root: &StoreLocation, name: &str) -> Result<(), CheckpointError> {
    let target = root.child(name);
    let at = shown(&target);
    target
        .delete(MANIFEST_FILE)
        .map_err(CheckpointError::store(&at, MANIFEST_FILE))?;
    target
        .delete_prefix("")
        .map_err(CheckpointError::store(&at, "."))
}

/// [`super::apply_retention`] on an object store: the committed checkpoints `policy` does not
/// keep are removed; returns their steps.
pub(super) fn retain(
    root: &StoreLocation,
    policy: &RetentionPolicy,
    metric_of: impl Fn(u64) -> Option<f64>,
) -> Result<Vec<u64>, CheckpointError> {
    if policy.keep_last == 0 {
        return Ok(Vec::new());
    }
    let (steps, _) = scan(root)?;
    let scored: Vec<(u64, Option<f64>)> = steps
        .iter()
        .map(|&step| {
            (
                step,
                policy.keep_best.as_ref().and_then(|_| metric_of(step)),
            )
        })
        .collect();
    let keep = policy.steps_to_keep(&scored);
    let mut removed = Vec::new();
    for step in steps {
        if keep.binary_search(&step).is_err() {
            remove(root, &step_dir_name(step))?;
            removed.push(step);
        }
    }
    Ok(removed)
}
