//! The coordinator: takes jobs over gRPC, gang-schedules data-parallel workers, stores jobs,
//! metrics and checkpoint records, and serves loss curves.
//!
//! It never touches tensors or blobs and never links libtorch: it records the URIs and steps
//! that workers report, so every scheduling and resume decision is metadata only.
//!
//! Map:
//! - Pure decisions (no IO, no tokio): [`job_state`] (the state machine), [`scheduler`] (gang
//!   placement), [`membership`] (workers and liveness), [`validate`] (JobSpec fields),
//!   [`job_config`] (the resolved trainer config), [`downsample`] and [`curves`] (what a
//!   loss curve shows), [`restart`] (restart or fail a job whose run failed, and from where),
//!   [`evaluation`] (a job's evaluation spec, what rank 0 reports against it, its metrics).
//! - [`store`]: the `JobStore` trait, its sqlx SQLite/Postgres implementation, migrations and
//!   the conformance suite.
//! - [`control`]: the operations, sequencing the decisions with IO under one lock.
//! - [`grpc`]: handlers that translate proto <-> domain and delegate; auth; RPC metrics.
//! - [`sweep`]: sweeps (search spaces, trial scheduling, ASHA early stopping, their store and
//!   loop); [`dashboard`]: the web page and its JSON API on the HTTP port.
//! - [`server`], [`config`], [`telemetry`]: process wiring; [`config_check`]: the
//!   configuration as the process would start with it (`--check-config`).
//! - [`error`]: the coordinator's error type, mapped to gRPC status codes in one place;
//!   [`ids`]: the domain ids as newtypes.

pub mod config;
pub mod config_check;
pub mod control;
pub mod curves;
pub mod dashboard;
pub mod downsample;
pub mod error;
pub mod evaluation;
pub mod grpc;
pub mod ids;
pub mod job_config;
pub mod job_state;
pub mod membership;
pub mod restart;
pub mod scheduler;
pub mod server;
pub mod store;
pub mod sweep;
pub mod telemetry;
pub mod validate;

pub use config::CoordinatorConfig;
pub use server::{RunningCoordinator, start};

/// The API this coordinator serves.
pub fn api_version() -> &'static str {
    sgwam_proto::API_VERSION
}
