//! The training loader: sharded, deterministic, resumable, decoding on a bounded pool.

pub mod assemble;
pub mod augment;
pub mod config;
pub mod data_loader;
pub mod pipeline;
pub mod schedule;

pub use config::{AugmentationConfig, LoaderConfig, LoaderViews};
pub use data_loader::Loader;
pub use schedule::{Cursor, SampleKey, Schedule};
