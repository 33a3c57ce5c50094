//! Which checkpoints a run keeps: the latest N, plus the best K by a metric.
//!
//! A full-size SG-WAM checkpoint holds online and EMA parameters and two AdamW moments (about
//! 14 GB for the 0.9B policy in fp32), so a 40k-step run that checkpoints every 1k steps
//! would fill a disk if every one were kept. Retention runs after each commit. It never
//! removes the newest checkpoint, and it removes a directory by first renaming it to a hidden
//! name (atomic), so a crash mid-removal leaves hidden litter that
//! [`super::remove_stale_temp_dirs`] deletes, never a half-deleted `step-N` that would look
//! like damage.

use std::fs;
use std::path::Path;

pub use sgwam_config::retention::{KeepBest, MetricGoal, RetentionPolicy};

use super::write::aside_path;
use super::{CheckpointError, list_checkpoints};

/// Removes the checkpoints under `root` that `policy` does not keep and returns the removed
/// steps. `metric_of` reads a checkpoint directory's value of the `keep_best` metric (None
/// when it has none, e.g. the file is damaged: such a checkpoint is only kept as one of the
/// newest). Only the root's single writer may call it.
pub fn apply_retention(
    root: &Path,
    policy: &RetentionPolicy,
    metric_of: impl Fn(&Path) -> Option<f64>,
) -> Result<Vec<u64>, CheckpointError> {
    if policy.keep_last == 0 {
        return Ok(Vec::new());
    }
    let found = list_checkpoints(root)?;
    let scored: Vec<(u64, Option<f64>)> = found
        .iter()
        .map(|(step, dir)| {
            let value = policy.keep_best.as_ref().and_then(|_| metric_of(dir));
            (*step, value)
        })
        .collect();
    let keep = policy.steps_to_keep(&scored);
    let mut removed = Vec::new();
    for (step, dir) in found {
        if keep.binary_search(&step).is_err() {
            remove_checkpoint(root, &dir)?;
            removed.push(step);
        }
    }
    Ok(removed)
}

/// Hides `dir` by an atomic rename, then deletes it.
fn remove_checkpoint(root: &Path, dir: &Path) -> Result<(), CheckpointError> {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let hidden = aside_path(root, &name);
    fs::rename(dir, &hidden).map_err(CheckpointError::io(root, &name, "hide for removal"))?;
    if let Err(err) = fs::remove_dir_all(&hidden) {
        tracing::warn!(dir = %hidden.display(), %err, "cannot delete a retired checkpoint");
    }
    Ok(())
}
