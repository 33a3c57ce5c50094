//! `sgwam`, a thin gRPC client of the job API (submit, list, get, watch, wait, metrics,
//! checkpoints, cancel) and of the sweep API (`sgwam sweep submit|show|wait|export|list|
//! cancel`). Everything it shows comes from the coordinator; the logic here is reading job
//! files, formatting answers for people ([`format`], [`sweep_format`]) or programs
//! ([`json`], `--json`), and the exit statuses of the waits ([`outcome`]).
//!
//! [`demo`] runs `sgwam demo` and [`replicate`] `sgwam replicate` on a [`local_cluster`]: the
//! real coordinator and worker binaries on loopback, the launcher the workspace tests use too.
//!
//! - [`client`]: the connection to the coordinator, with the bearer token on every call.
//! - [`commands`], [`sweep_commands`]: the job and sweep subcommands, each a call or two and
//!   a print.
//! - [`job_file`], [`sweep_file`]: job and sweep files, YAML or JSON with the proto field names.
//! - [`format`], [`sweep_format`]: tables for people; [`json`]: the `--json` documents.
//! - [`outcome`]: the exit statuses of `wait` and `sweep wait`; [`output`]: standard output,
//!   a closed pipe ending the command quietly.
//! - [`demo`], [`demo_teacher`] (the demo's store and random-weight VGGT teacher, built by the
//!   `sgwam-dataset` binary), [`local_cluster`].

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
pub mod replicate;
pub mod sweep_commands;
pub mod sweep_file;
pub mod sweep_format;

/// The API this client speaks.
pub fn api_version() -> &'static str {
    sgwam_proto::API_VERSION
}
