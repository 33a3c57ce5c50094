//! Where a store lives: an `object_store` backend plus a prefix, with blocking helpers.
//!
//! The library is synchronous (the loader's decode threads and the importers are plain
//! threads), so each call runs the object store's future on one shared Tokio runtime; call
//! them from plain threads, not from inside another runtime. Local paths and `file://` URLs
//! always work; `s3://`, `gs://` and `az://` need the crate features `s3`, `gcs`, `azure` (off
//! by default because of their build cost) and the usual environment credentials (`AWS_*`,
//! `GOOGLE_*`, `AZURE_*`; an S3-compatible server is reached with `AWS_ENDPOINT` and, over
//! plain HTTP, `AWS_ALLOW_HTTP=true`).

use std::io::{Read, Write};
use std::ops::Range;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use object_store::local::LocalFileSystem;
use object_store::path::Path;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload, WriteMultipart};
use tokio::runtime::Runtime;

use crate::error::{DatasetError, Result};

pub use sgwam_config::store_url::{STORE_URL_SCHEMES, store_url_problem};

/// Whether `url` names the local filesystem (a plain path or `file://`).
pub fn is_local_url(url: &str) -> bool {
    local_path(url).is_some()
}

/// The local path of a plain path or `file://` URL; `None` for any other URL.
pub fn local_path(url: &str) -> Option<PathBuf> {
    match url.split_once("://") {
        None => Some(PathBuf::from(url)),
        Some(("file", rest)) => Some(PathBuf::from(rest)),
        Some(_) => None,
    }
}

/// Why this build cannot open a URL of `scheme`, when a crate feature it lacks is needed.
fn missing_feature(scheme: &str) -> Option<String> {
    let feature = STORE_URL_SCHEMES
        .iter()
        .find(|(known, _)| *known == scheme)
        .and_then(|(_, feature)| *feature)?;
    let built = match feature {
        "s3" => cfg!(feature = "s3"),
        "gcs" => cfg!(feature = "gcs"),
        "azure" => cfg!(feature = "azure"),
        _ => false,
    };
    (!built).then(|| {
        format!("this build has no {scheme}:// support: rebuild with `--features {feature}`")
    })
}

/// Objects up to this size are written in one request; larger files go up in parts of it.
const PART_BYTES: usize = 16 << 20;

/// A store root: backend, prefix inside it, and the URL it was opened from (for messages).
#[derive(Clone)]
pub struct StoreLocation {
    url: String,
    store: Arc<dyn ObjectStore>,
    prefix: Path,
    /// The root directory when the backend is the local filesystem.
    local_root: Option<PathBuf>,
}

impl std::fmt::Debug for StoreLocation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "StoreLocation({})", self.url)
    }
}

/// The runtime that drives object-store futures; two workers are plenty for I/O.
fn runtime() -> &'static Runtime {
    static RUNTIME: OnceLock<Runtime> = OnceLock::new();
    RUNTIME.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("sgwam-dataset-io")
            .enable_all()
            .build()
            .expect("cannot start the object store runtime")
    })
}

impl StoreLocation {
    /// Opens the location named by `url`: a local path, `file://`, or a cloud URL.
    /// With `create`, a missing local directory is created (for writers).
    pub fn open(url: &str, create: bool) -> Result<StoreLocation> {
        Self::open_with_options(url, create, &[])
    }

    /// [`Self::open`] with backend options laid over the environment's (the keys of
    /// `object_store`'s builders, e.g. `aws_endpoint`, `aws_allow_http`), for a store
    /// configured in code rather than in the process environment. Local paths take none.
    pub fn open_with_options(
        url: &str,
        create: bool,
        options: &[(String, String)],
    ) -> Result<StoreLocation> {
        let invalid = |reason: String| DatasetError::InvalidUrl {
            url: url.to_owned(),
            reason,
        };
        if let Some(path) = local_path(url) {
            if create {
                std::fs::create_dir_all(&path).map_err(|source| DatasetError::Io {
                    path: path.clone(),
                    source,
                })?;
            }
            if !path.is_dir() {
                return Err(DatasetError::NotFound {
                    url: url.to_owned(),
                });
            }
            let root = path.canonicalize().map_err(|e| invalid(e.to_string()))?;
            let store = LocalFileSystem::new_with_prefix(&root)
                .map_err(|e| invalid(e.to_string()))?
                .with_automatic_cleanup(true);
            return Ok(StoreLocation {
                url: url.to_owned(),
                store: Arc::new(store),
                prefix: Path::default(),
                local_root: Some(root),
            });
        }
        if let Some(problem) = store_url_problem(url) {
            return Err(invalid(problem));
        }
        let parsed = url::Url::parse(url).map_err(|e| invalid(e.to_string()))?;
        if let Some(problem) = missing_feature(parsed.scheme()) {
            return Err(invalid(problem));
        }
        let settings = std::env::vars().chain(options.iter().cloned());
        let (store, prefix) =
            object_store::parse_url_opts(&parsed, settings).map_err(|e| invalid(e.to_string()))?;
        Ok(Self::with_store(url, Arc::from(store), prefix))
    }

    /// A location on an already built backend (an in-memory store in tests, a store
    /// configured in code); `url` names it in messages.
    pub fn with_store(url: &str, store: Arc<dyn ObjectStore>, prefix: Path) -> StoreLocation {
        StoreLocation {
            url: url.trim_end_matches('/').to_owned(),
            store,
            prefix,
            local_root: None,
        }
    }

    /// A fresh, empty store in this process's memory, named `url` in messages: the backend
    /// of tests of code that writes to object stores. Clones share it.
    pub fn in_memory(url: &str) -> StoreLocation {
        Self::with_store(
            url,
            Arc::new(object_store::memory::InMemory::new()),
            Path::default(),
        )
    }

    /// The location of `relative` under this one (`<url>/<relative>`), on the same backend.
    /// A local location's directory is not created.
    pub fn child(&self, relative: &str) -> StoreLocation {
        let relative = relative.trim_matches('/');
        StoreLocation {
            url: format!("{}/{relative}", self.url.trim_end_matches('/')),
            store: self.store.clone(),
            prefix: self.path(relative),
            local_root: self.local_root.as_ref().map(|root| root.join(relative)),
        }
    }

    /// The URL this location was opened from.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The local root directory, when the store is on the local filesystem.
    pub fn local_root(&self) -> Option<&std::path::Path> {
        self.local_root.as_deref()
    }

    fn path(&self, relative: &str) -> Path {
        let mut path = self.prefix.clone();
        for part in relative.split('/').filter(|p| !p.is_empty()) {
            path = path.clone().join(part);
        }
        path
    }

    fn store_error(&self, relative: &str, source: object_store::Error) -> DatasetError {
        DatasetError::ObjectStore {
            location: format!("{}/{relative}", self.url),
            source,
        }
    }

    /// The whole object, or `None` if it does not exist.
    pub fn get(&self, relative: &str) -> Result<Option<Vec<u8>>> {
        let path = self.path(relative);
        let result = runtime().block_on(async {
            let response = self.store.get(&path).await?;
            response.bytes().await
        });
        match result {
            Ok(bytes) => Ok(Some(bytes.to_vec())),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(source) => Err(self.store_error(relative, source)),
        }
    }

    /// A byte range of an object.
    pub fn get_range(&self, relative: &str, range: Range<u64>) -> Result<Vec<u8>> {
        let path = self.path(relative);
        let bytes = runtime()
            .block_on(self.store.get_range(&path, range))
            .map_err(|source| self.store_error(relative, source))?;
        Ok(bytes.to_vec())
    }

    /// Writes an object (atomically on every backend: local writes go through a rename).
    pub fn put(&self, relative: &str, data: Vec<u8>) -> Result<()> {
        let path = self.path(relative);
        runtime()
            .block_on(self.store.put(&path, PutPayload::from(data)))
            .map_err(|source| self.store_error(relative, source))?;
        Ok(())
    }

    /// Whether the object exists.
    pub fn exists(&self, relative: &str) -> Result<bool> {
        let path = self.path(relative);
        match runtime().block_on(self.store.head(&path)) {
            Ok(_) => Ok(true),
            Err(object_store::Error::NotFound { .. }) => Ok(false),
            Err(source) => Err(self.store_error(relative, source)),
        }
    }

    /// Uploads the local file `source` as the object `relative`: in one request when it is
    /// small, else as a multipart upload read in parts, so a file of many gigabytes is never
    /// held in memory. The object appears whole or not at all on every backend.
    pub fn put_file(&self, relative: &str, source: &std::path::Path) -> Result<()> {
        let io = |err| DatasetError::Io {
            path: source.to_path_buf(),
            source: err,
        };
        let mut file = std::fs::File::open(source).map_err(io)?;
        let size = file.metadata().map_err(io)?.len();
        if size <= PART_BYTES as u64 {
            let mut bytes = Vec::with_capacity(size as usize);
            file.read_to_end(&mut bytes).map_err(io)?;
            return self.put(relative, bytes);
        }
        let path = self.path(relative);
        let result = runtime().block_on(async {
            let upload = self.store.put_multipart(&path).await?;
            let mut writer = WriteMultipart::new_with_chunk_size(upload, PART_BYTES);
            let mut part = vec![0u8; PART_BYTES];
            loop {
                let n = match read_full(&mut file, &mut part) {
                    Ok(n) => n,
                    Err(err) => {
                        // No part of a half-read file may ever become the object.
                        let _ = writer.abort().await;
                        return Err(object_store::Error::Generic {
                            store: "local file",
                            source: Box::new(err),
                        });
                    }
                };
                if n == 0 {
                    break;
                }
                writer.wait_for_capacity(4).await?;
                writer.write(&part[..n]);
            }
            writer.finish().await?;
            Ok(())
        });
        result.map_err(|source| self.store_error(relative, source))
    }

    /// Downloads the object `relative` into the local file `target` (created or truncated),
    /// in ranges, so a large object is never held in memory. Returns its size; a missing
    /// object is `NotFound`.
    pub fn get_to_file(&self, relative: &str, target: &std::path::Path) -> Result<u64> {
        let path = self.path(relative);
        let size = match runtime().block_on(self.store.head(&path)) {
            Ok(meta) => meta.size,
            Err(object_store::Error::NotFound { .. }) => {
                return Err(DatasetError::NotFound {
                    url: format!("{}/{relative}", self.url),
                });
            }
            Err(source) => return Err(self.store_error(relative, source)),
        };
        let io = |err| DatasetError::Io {
            path: target.to_path_buf(),
            source: err,
        };
        let mut file = std::fs::File::create(target).map_err(io)?;
        let mut offset = 0u64;
        while offset < size {
            let end = (offset + PART_BYTES as u64).min(size);
            let bytes = self.get_range(relative, offset..end)?;
            file.write_all(&bytes).map_err(io)?;
            offset = end;
        }
        file.sync_all().map_err(io)?;
        Ok(size)
    }

    /// Deletes one object; a missing object is not an error.
    pub fn delete(&self, relative: &str) -> Result<()> {
        let path = self.path(relative);
        match runtime().block_on(self.store.delete(&path)) {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(source) => Err(self.store_error(relative, source)),
        }
    }

    /// Relative paths of every object under `relative_prefix` (recursively).
    pub fn list(&self, relative_prefix: &str) -> Result<Vec<String>> {
        let mut found = Vec::new();
        let mut pending = vec![self.path(relative_prefix)];
        while let Some(prefix) = pending.pop() {
            let listing = runtime()
                .block_on(self.store.list_with_delimiter(Some(&prefix)))
                .map_err(|source| self.store_error(relative_prefix, source))?;
            pending.extend(listing.common_prefixes);
            for object in listing.objects {
                found.push(self.relative(&object.location));
            }
        }
        found.sort();
        Ok(found)
    }

    /// Deletes every object under `relative_prefix`.
    pub fn delete_prefix(&self, relative_prefix: &str) -> Result<()> {
        for object in self.list(relative_prefix)? {
            self.delete(&object)?;
        }
        Ok(())
    }

    /// The names of the "directories" directly under `relative_prefix` (common prefixes of
    /// its objects), sorted.
    pub fn list_dirs(&self, relative_prefix: &str) -> Result<Vec<String>> {
        let prefix = self.path(relative_prefix);
        let listing = runtime()
            .block_on(self.store.list_with_delimiter(Some(&prefix)))
            .map_err(|source| self.store_error(relative_prefix, source))?;
        let mut names: Vec<String> = listing
            .common_prefixes
            .iter()
            .filter_map(|path| path.filename().map(str::to_owned))
            .collect();
        names.sort();
        Ok(names)
    }

    fn relative(&self, path: &Path) -> String {
        let parts: Vec<String> = path
            .prefix_match(&self.prefix)
            .map(|parts| parts.map(|p| p.as_ref().to_owned()).collect())
            .unwrap_or_default();
        parts.join("/")
    }
}

/// Reads until `buffer` is full or the file ends; returns the bytes read.
fn read_full(file: &mut std::fs::File, buffer: &mut [u8]) -> std::io::Result<usize> {
    let mut filled = 0;
    while filled < buffer.len() {
        match file.read(&mut buffer[filled..])? {
            0 => break,
            n => filled += n,
        }
    }
    Ok(filled)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_round_trip_list_and_delete() {
        let dir = crate::test_support::temp_dir("location");
        let location = StoreLocation::open(dir.to_str().unwrap(), true).unwrap();
        location.put("a/b/c.bin", vec![1, 2, 3, 4]).unwrap();
        location.put("a/d.bin", vec![5]).unwrap();
        assert_eq!(location.get("a/b/c.bin").unwrap(), Some(vec![1, 2, 3, 4]));
        assert_eq!(location.get_range("a/b/c.bin", 1..3).unwrap(), vec![2, 3]);
        assert_eq!(location.get("missing").unwrap(), None);
        assert_eq!(location.list("a").unwrap(), vec!["a/b/c.bin", "a/d.bin"]);
        location.delete_prefix("a").unwrap();
        assert!(location.list("").unwrap().is_empty());
    }

    #[test]
    fn files_go_up_and_come_down_in_parts() {
        let dir = crate::test_support::temp_dir("location-files");
        let memory = StoreLocation::in_memory("memory://test");
        let root = memory.child("runs/a");
        assert_eq!(root.url(), "memory://test/runs/a");
        // Larger than one part, so the upload is multipart and the download ranged.
        let data: Vec<u8> = (0..PART_BYTES + 12_345).map(|i| (i % 251) as u8).collect();
        let source = dir.join("source.bin");
        std::fs::write(&source, &data).unwrap();
        root.put_file("step-1/big.bin", &source).unwrap();
        std::fs::write(dir.join("small.bin"), b"small").unwrap();
        root.put_file("step-1/small.bin", &dir.join("small.bin"))
            .unwrap();
        assert!(root.exists("step-1/big.bin").unwrap());
        assert!(!root.exists("step-1/none.bin").unwrap());
        assert_eq!(memory.list_dirs("runs/a").unwrap(), vec!["step-1"]);
        let target = dir.join("target.bin");
        assert_eq!(
            root.get_to_file("step-1/big.bin", &target).unwrap(),
            data.len() as u64
        );
        assert_eq!(std::fs::read(&target).unwrap(), data);
        assert_eq!(root.get("step-1/small.bin").unwrap().unwrap(), b"small");
        let err = root.get_to_file("step-1/none.bin", &target).unwrap_err();
        assert!(matches!(err, DatasetError::NotFound { .. }), "{err}");
    }

    #[test]
    fn local_urls_are_told_from_cloud_ones() {
        assert!(is_local_url("file:///tmp") && is_local_url("rel/dir"));
        assert!(!is_local_url("s3://b") && !is_local_url("gs://b/x"));
        let err = StoreLocation::open("ftp://host/x", false)
            .unwrap_err()
            .to_string();
        assert!(err.contains("unknown URL scheme `ftp`"), "{err}");
    }

    #[test]
    fn a_cloud_url_without_its_feature_names_the_feature() {
        if cfg!(feature = "gcs") {
            return;
        }
        let err = StoreLocation::open("gs://bucket/x", false)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("no gs:// support") && err.contains("--features gcs"),
            "{err}"
        );
    }

    #[test]
    fn missing_local_directory_is_not_found_and_bad_scheme_is_invalid() {
        let err = StoreLocation::open("/nonexistent/sgwam/store", false).unwrap_err();
        assert!(matches!(err, DatasetError::NotFound { .. }), "{err}");
        let err = StoreLocation::open("nosuchscheme://bucket/x", false).unwrap_err();
        assert!(matches!(err, DatasetError::InvalidUrl { .. }), "{err}");
    }
}
