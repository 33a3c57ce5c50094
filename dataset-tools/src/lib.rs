//! The data side of SG-WAM Train: the versioned shard store, importers (LIBERO HDF5,
//! LeRobot), the synthetic tabletop simulator and the training loader.
//!
//! This library knows nothing of gRPC, SQL or Kubernetes and does not link libtorch: it hands
//! out plain Rust data ([`Sample`], [`RgbImage`]) and the trainer makes tensors of it.
//!
//! - [`store`]: the on-disk format ([`StoreWriter`], [`StoreReader`], [`validate_store`]).
//! - [`sim`]: the procedural tabletop simulator and its scripted expert.
//! - [`synth`]: writes simulator demonstrations as a store.
//! - [`loader`]: the training loader ([`Loader`], [`LoaderConfig`], [`Cursor`]).
//! - [`teacher_cache`]: the on-disk teacher-feature cache format ([`TeacherCache`],
//!   [`teacher_cache::CacheWriter`]); the trainer computes the features.
//! - [`import`]: LIBERO HDF5 (feature `import-libero`) and LeRobot (features
//!   `import-lerobot`, `import-lerobot-video`) importers.
//! - [`sample`]: what the loader hands out ([`Sample`], [`Batch`]), plain data.
//! - [`image`]: plain RGB8 images and the pixel operations the loader needs.
//! - [`codec`]: how frames are encoded inside shards (PNG by default, JPEG, raw).
//! - [`normalize`]: action and state normalisation and its inverse for inference.
//! - [`stats`]: exact per-dimension action and state statistics, kept in the manifest.
//! - [`rng`]: the deterministic generator behind epoch orders, augmentation and scenes.
//! - [`error`]: [`DatasetError`], which names the store, shard, episode or file at fault.

pub mod codec;
pub mod error;
pub mod image;
pub mod import;
pub mod loader;
pub mod normalize;
pub mod rng;
pub mod sample;
pub mod sim;
pub mod stats;
pub mod store;
pub mod synth;
pub mod teacher_cache;

#[cfg(test)]
mod test_support;

pub use codec::ImageCodec;
pub use error::{DatasetError, Result};
pub use image::{ImageSize, RgbImage};
pub use loader::{AugmentationConfig, Cursor, Loader, LoaderConfig, LoaderViews};
pub use normalize::{Normalization, Normalizer};
pub use sample::{ACTION_DIM, Action, Batch, Sample, TeacherFeatures};
pub use store::{
    ImageOrientation, Manifest, StoreLocation, StoreReader, StoreWriter, WriterConfig,
    is_local_url, local_path, store_url_problem, validate_store,
};
pub use teacher_cache::TeacherCache;

/// Version of the on-disk shard format this library writes.
pub const STORE_FORMAT_VERSION: u32 = 1;

/// Versions this library reads.
pub const SUPPORTED_FORMAT_VERSIONS: &[u32] = &[1];
