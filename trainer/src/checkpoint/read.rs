//! Reading and verifying checkpoints, and finding the newest one that is valid.

use std::collections::HashMap;
use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde_json::Value;
use tch::Tensor;

use super::remote::LocalCopy;
use super::write::hash_file;
use super::{
    CHECKPOINT_FORMAT_VERSION, CheckpointError, FileEntry, FileKind, MANIFEST_FILE, Manifest,
    file_kind, invalid_file_name, parse_step_dir_name,
};
use crate::weights::SafetensorsFile;

/// A checkpoint that passed verification when it was read.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// The local directory holding its files: the checkpoint itself, or the verified copy of
    /// a checkpoint of an object store (removed when the last clone is dropped).
    pub dir: PathBuf,
    /// Where it was read from, for messages and reports: its local path, or its URL.
    pub location: String,
    pub step: u64,
    pub manifest: Manifest,
    copy: Option<Arc<LocalCopy>>,
}

impl Checkpoint {
    /// The checkpoint read from an object store at `location`, verified in `copy`.
    pub(super) fn copied(mut self, location: String, copy: LocalCopy) -> Self {
        self.location = location;
        self.copy = Some(Arc::new(copy));
        self
    }

    /// Whether the manifest lists `file`.
    pub fn has_file(&self, file: &str) -> bool {
        self.manifest.files.contains_key(file)
    }

    /// The local path of a listed file (verified when the checkpoint was read).
    pub fn file_path(&self, file: &str) -> Result<PathBuf, CheckpointError> {
        self.check_listed(file)?;
        Ok(self.dir.join(file))
    }

    /// The tensors of one safetensors file of the checkpoint, as CPU tensors of their stored
    /// dtype, sorted by name.
    pub fn tensors(&self, file: &str) -> Result<Vec<(String, Tensor)>, CheckpointError> {
        self.check_listed(file)?;
        let tensors = SafetensorsFile::open(&self.dir.join(file))
            .map_err(|err| CheckpointError::tensors(&self.dir, file, err))?;
        tensors
            .entries()
            .keys()
            .map(|name| {
                let tensor = tensors
                    .tensor(name)
                    .map_err(|err| CheckpointError::tensors(&self.dir, file, err))?;
                Ok((name.clone(), tensor))
            })
            .collect()
    }

    /// [`Self::tensors`] by name.
    pub fn tensor_map(&self, file: &str) -> Result<HashMap<String, Tensor>, CheckpointError> {
        Ok(self.tensors(file)?.into_iter().collect())
    }

    /// One JSON document of the checkpoint.
    pub fn json(&self, file: &str) -> Result<Value, CheckpointError> {
        self.check_listed(file)?;
        read_json(&self.dir, file)
    }

    /// Only files of the manifest were verified; anything else in the directory is not part
    /// of the checkpoint.
    fn check_listed(&self, file: &str) -> Result<(), CheckpointError> {
        if self.manifest.files.contains_key(file) {
            Ok(())
        } else {
            Err(CheckpointError::UnknownFile {
                dir: self.dir.clone(),
                file: file.to_string(),
            })
        }
    }
}

/// Reads the checkpoint in `dir` and verifies all of it: manifest, format version, step, and
/// the size, sha256 and format of every listed file. This reads every byte once.
pub fn read_checkpoint(dir: &Path) -> Result<Checkpoint, CheckpointError> {
    let manifest = read_manifest(dir)?;
    let named_step = dir
        .file_name()
        .and_then(|name| name.to_str())
        .and_then(parse_step_dir_name);
    if let Some(expected) = named_step
        && expected != manifest.step
    {
        return Err(CheckpointError::StepMismatch {
            dir: dir.to_path_buf(),
            file: MANIFEST_FILE.to_string(),
            expected,
            found: manifest.step,
        });
    }
    for (file, entry) in &manifest.files {
        verify_file(dir, file, entry)?;
    }
    Ok(Checkpoint {
        dir: dir.to_path_buf(),
        location: dir.display().to_string(),
        step: manifest.step,
        manifest,
        copy: None,
    })
}

/// The checkpoints under `root` by ascending step, unverified. Hidden directories of the
/// write protocol and anything not named `step-<8 digits>` are ignored; a missing root is an
/// empty list (a first run).
pub fn list_checkpoints(root: &Path) -> Result<Vec<(u64, PathBuf)>, CheckpointError> {
    let entries = match fs::read_dir(root) {
        Ok(entries) => entries,
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(err) => return Err(CheckpointError::io(root, ".", "list")(err)),
    };
    let mut found = Vec::new();
    for entry in entries {
        let path = entry
            .map_err(CheckpointError::io(root, ".", "list"))?
            .path();
        let step = path
            .file_name()
            .and_then(|name| name.to_str())
            .and_then(parse_step_dir_name);
        if let Some(step) = step
            && path.is_dir()
        {
            found.push((step, path));
        }
    }
    found.sort();
    Ok(found)
}

/// The newest checkpoint under `root` that passes [`read_checkpoint`], skipping (with a
/// warning that says why) newer ones that do not, so a run resumes from the last good state.
pub fn latest_valid(root: &Path) -> Result<Option<Checkpoint>, CheckpointError> {
    for (step, dir) in list_checkpoints(root)?.into_iter().rev() {
        match read_checkpoint(&dir) {
            Ok(checkpoint) => return Ok(Some(checkpoint)),
            Err(err) => tracing::warn!(step, %err, "skipping an invalid checkpoint"),
        }
    }
    Ok(None)
}

fn read_manifest(dir: &Path) -> Result<Manifest, CheckpointError> {
    let bytes = match fs::read(dir.join(MANIFEST_FILE)) {
        Ok(bytes) => bytes,
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => {
            return Err(CheckpointError::Incomplete {
                dir: dir.to_path_buf(),
                file: MANIFEST_FILE.to_string(),
            });
        }
        Err(err) => return Err(CheckpointError::io(dir, MANIFEST_FILE, "read")(err)),
    };
    parse_manifest(dir, &bytes)
}

/// Parses and checks the manifest of the checkpoint `dir` (named in errors).
pub(super) fn parse_manifest(dir: &Path, bytes: &[u8]) -> Result<Manifest, CheckpointError> {
    let malformed = |message: String| CheckpointError::Manifest {
        dir: dir.to_path_buf(),
        file: MANIFEST_FILE.to_string(),
        message,
    };
    // The version is checked before the layout, so a newer manifest is reported as a newer
    // version rather than as a parse error of fields this build does not know.
    let value: Value = serde_json::from_slice(bytes).map_err(|err| malformed(err.to_string()))?;
    let version = value
        .get("format_version")
        .and_then(Value::as_u64)
        .ok_or_else(|| malformed("it has no integer `format_version`".to_string()))?;
    if version != u64::from(CHECKPOINT_FORMAT_VERSION) {
        return Err(CheckpointError::UnsupportedVersion {
            dir: dir.to_path_buf(),
            file: MANIFEST_FILE.to_string(),
            found: version,
            supported: CHECKPOINT_FORMAT_VERSION,
        });
    }
    let manifest: Manifest =
        serde_json::from_value(value).map_err(|err| malformed(err.to_string()))?;
    for file in manifest.files.keys() {
        if let Some(reason) = invalid_file_name(file) {
            return Err(CheckpointError::InvalidName {
                dir: dir.to_path_buf(),
                file: file.clone(),
                reason: format!("listed in {MANIFEST_FILE}, but {reason}"),
            });
        }
    }
    Ok(manifest)
}

/// Checks one listed file: present, of the recorded size (cheap, catches truncation first),
/// of the recorded sha256, and parseable as what its extension says.
fn verify_file(dir: &Path, file: &str, entry: &FileEntry) -> Result<(), CheckpointError> {
    let path = dir.join(file);
    let handle = match File::open(&path) {
        Ok(handle) => handle,
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => {
            return Err(CheckpointError::MissingFile {
                dir: dir.to_path_buf(),
                file: file.to_string(),
            });
        }
        Err(err) => return Err(CheckpointError::io(dir, file, "open")(err)),
    };
    let size = handle
        .metadata()
        .map_err(CheckpointError::io(dir, file, "inspect"))?
        .len();
    if size != entry.bytes {
        return Err(CheckpointError::WrongSize {
            dir: dir.to_path_buf(),
            file: file.to_string(),
            expected: entry.bytes,
            found: size,
        });
    }
    let found = hash_file(handle).map_err(CheckpointError::io(dir, file, "read"))?;
    if !found.sha256.eq_ignore_ascii_case(&entry.sha256) {
        return Err(CheckpointError::Corrupted {
            dir: dir.to_path_buf(),
            file: file.to_string(),
            expected: entry.sha256.clone(),
            found: found.sha256,
        });
    }
    match file_kind(file) {
        FileKind::Tensors => {
            SafetensorsFile::open(&path).map_err(|err| CheckpointError::tensors(dir, file, err))?;
        }
        FileKind::Json => {
            read_json(dir, file)?;
        }
        FileKind::Other => {}
    }
    Ok(())
}

fn read_json(dir: &Path, file: &str) -> Result<Value, CheckpointError> {
    let bytes = fs::read(dir.join(file)).map_err(CheckpointError::io(dir, file, "read"))?;
    serde_json::from_slice(&bytes).map_err(|source| CheckpointError::Json {
        dir: dir.to_path_buf(),
        file: file.to_string(),
        source,
    })
}
