//! `sgwam`, a thin gRPC client of the job API (submit, list, get, watch, wait, metrics,
//! checkpoints, cancel) and of the sweep API (`sgwam sweep submit|show|wait|export|list|
//! cancel`). Everything it shows comes from the coordinator; the logic here is reading job
//! files, formatting answers for people ([`format`], [`sweep_format`]) or programs
//! ([`json`], `--json`), and the exit statuses of the waits ([`outcome`]).
//!
//! [`demo`] runs `sgwam demo` on a [`local_cluster`]: the real coordinator and worker binaries
//! on loopback, the launcher the workspace tests use too.

pub mod client;
pub mod commands;
pub mod demo;
pub mod demo_teacher;
pub mod format;
pub mod job_file;
pub mod json;
pub mod local_cluster;
pub mod outcome;
pub mod output;
pub mod sweep_commands;
pub mod sweep_file;
pub mod sweep_format;

/// The API this client speaks.
pub fn api_version() -> &'static str {
    sgwam_proto::API_VERSION
}
