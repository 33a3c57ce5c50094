//! `sgwam-trainer`: the SG-WAM model and its training, on tch (libtorch).
//!
//! This crate knows nothing of gRPC, SQL or Kubernetes: it runs on a laptop from a config
//! file alone. The coordinator never links it.
//!
//! - [`qwen3_5`]: the Qwen3.5 vision-language backbone with Hugging Face parameter names.
//! - [`preprocess`]: images and instructions to model inputs, as transformers' processor.
//! - [`weights`]: loading safetensors checkpoints (single file or sharded) by tensor name.
//! - [`sgwam`]: SG-WAM itself: dynamics tokens, the geometry branch, the Self-Guided World
//!   Predictor with its EMA target, the flow-matching action expert, the joint loss.
//! - [`vggt`]: the frozen VGGT geometry teacher and the teacher-feature cache builder.
//! - [`baselines`]: the positive controls (privileged-state MLP, pixel ResNet) the same
//!   trainer, serving and evaluation run beside SG-WAM.
//! - [`train`]: the training loop, its config (from `sgwam-config`), sample sources, the data
//!   pipeline, metrics sinks, the `GradientSync` trait, the probe.
//! - [`optim`]: AdamW with named parameter groups and exportable state, gradient clipping,
//!   the warmup + cosine schedule.
//! - [`collective`]: gradient all-reduce between data-parallel ranks: TCP for CPU workers,
//!   NCCL for GPU workers.
//! - [`checkpoint`]: checksummed checkpoints (online, EMA, optimizer, data cursor), local or on
//!   an object store, and their retention.
//! - [`serving`]: the deployed policy from a checkpoint or an export: training preprocessing
//!   in, action chunks in the store's units out.
//! - [`aten_ext`]: ATen functions tch does not bind (fused AdamW, `_foreach_*`, allocator
//!   counters, CUDA sync accounting), compiled from `csrc/aten_ext.cpp`, and the one-chunk
//!   gated delta rule as an autograd function of its own (`csrc/delta_rule.cpp`).
//! - [`cuda_graph`]: CUDA graphs (`csrc/cuda_graph.cpp`, built where libtorch has CUDA).
//! - [`profiler`]: counts of the operators, kernel launches and GPU kernels a piece of work
//!   runs, from libtorch's Kineto profiler (`csrc/profiler.cpp`).
//! - [`error`]: [`ModelError`], which names the file, key or tensor at fault.

// `a += b` on a tch tensor is the in-place `add_`, which autograd may forbid or which would
// change a tensor another holds; `a = a + b` is the out-of-place sum this crate means.
#![allow(clippy::assign_op_pattern)]

pub mod aten_ext;
pub mod baselines;
pub mod checkpoint;
pub mod collective;
pub mod cuda_graph;
pub mod error;
pub mod optim;
pub mod preprocess;
pub mod profiler;
pub mod qwen3_5;
pub mod serving;
pub mod sgwam;
pub mod train;
pub mod vggt;
pub mod weights;

#[cfg(test)]
mod test_support;

pub use error::ModelError;

/// The default device: the first CUDA device when libtorch sees one, else the CPU.
pub fn default_device() -> tch::Device {
    tch::Device::cuda_if_available()
}

/// Parses `cpu`, `cuda`, `cuda:N` or `auto` (CUDA when libtorch sees a device).
pub fn parse_device(name: &str) -> Result<tch::Device, String> {
    Ok(match name {
        "auto" => default_device(),
        "cpu" => tch::Device::Cpu,
        "cuda" => tch::Device::Cuda(0),
        other => match other.strip_prefix("cuda:").and_then(|n| n.parse().ok()) {
            Some(index) => tch::Device::Cuda(index),
            None => {
                return Err(format!(
                    "unknown device `{other}` (cpu, cuda, cuda:N, auto)"
                ));
            }
        },
    })
}
