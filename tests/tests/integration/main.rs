//! The workspace's integration tests, one binary (it links libtorch once): parity against the
//! reference implementations, clusters of the real binaries on loopback, fault injection, the
//! experiment scripts and the deploy manifests.

mod cluster;
mod evaluation_cluster;
mod faults;
mod gpu_long_run_script;
mod k8s_manifests;
mod qwen3_5_parity;
mod replication_script;
mod sweep_cluster;
mod vggt_parity;
