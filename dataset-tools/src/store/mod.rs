//! The versioned, sharded demonstration store.
//!
//! ```text
//! <root>/manifest.json                          written last: the store exists once it does
//! <root>/shards/<generation>/shard-000000.sgws  bounded size (default 128 MiB), see shard.rs
//! ```
//! A store lives on any `object_store` backend (local path by default).

pub mod location;
pub mod manifest;
pub mod reader;
pub mod shard;
pub mod validate;
pub mod writer;

pub use location::{STORE_URL_SCHEMES, StoreLocation, is_local_url, local_path, store_url_problem};
pub use manifest::{
    EpisodeEntry, ImageOrientation, MANIFEST_FILE, Manifest, SegmentEntry, ShardEntry, TaskEntry,
};
pub use reader::{FrameRecord, StoreReader};
pub use validate::{Problem, ValidationReport, validate_store};
pub use writer::{DEFAULT_MAX_SHARD_BYTES, EncodedFrame, Frame, StoreWriter, WriterConfig};
