//! `sgwam-config`: the training configuration of SG-WAM Train, free of libtorch, so the
//! trainer, the worker, the coordinator and the CLI share one model of it.
//!
//! - [`train`]: [`TrainConfig`], the whole document (model, optimization, loop, data), its
//!   checks and `PATH=VALUE` overrides.
//! - [`model`]: the SG-WAM policy (backbone, dynamics tokens, geometry, world model, action
//!   expert), with the paper's defaults.
//! - [`baseline`]: which policy to build and the positive-control baselines' settings.
//! - [`qwen3_5`]: the Qwen3.5 backbone's configuration and its presets.
//! - [`adamw`], [`schedule`], [`retention`], [`data`]: the optimizer, the learning-rate
//!   schedule, which checkpoints survive, and the loader settings shared with `sgwam-dataset`.
//! - [`overrides`]: dotted paths and values, the one syntax of `--set`, job overrides and
//!   sweep parameters.
//! - [`store_url`]: what a store, cache or output location may be (a path or a URL of a
//!   known scheme), judged from its text.
//! - [`job`]: a job of the job API (its `TrainingConfig` fields, URLs and overrides) resolved
//!   into a checked [`TrainConfig`], with the one mapping from those fields to config paths.
//! - `proto` (feature `proto`): a `sgwam.v1.JobSpec` as a [`JobConfig`], for the coordinator
//!   and the CLI's `submit --dry-run`.
//! - [`error`]: [`ConfigError`], the file a config came from and its key at fault.
//!
//! Every struct denies unknown fields, and every error names its key by dotted path
//! (`model.world_model.lambda`).

pub mod adamw;
pub mod baseline;
pub mod data;
pub mod error;
pub mod job;
pub mod model;
pub mod overrides;
#[cfg(feature = "proto")]
pub mod proto;
pub mod qwen3_5;
pub mod retention;
pub mod schedule;
pub mod store_url;
pub mod train;

pub use error::ConfigError;
pub use job::{JobConfig, JobConfigError, Origin};
pub use model::SgWamConfig;
pub use qwen3_5::Qwen3_5Config;
pub use train::TrainConfig;
