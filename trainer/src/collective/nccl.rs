//! Gradient all-reduce among GPU ranks through NCCL (cudarc's bindings), on the memory of
//! tch's own CUDA tensors.
//!
//! # How a step's gradients travel
//!
//! Gradients are grouped into buckets of at most `bucket_bytes` per dtype, in the optimizer's
//! fixed parameter order, so every rank issues the same calls in the same order. Each bucket
//! is packed into one contiguous buffer (`Tensor::cat` of flattened views), reduced in place
//! with `ncclAvg`, and unpacked back into the gradients. Bucketing trades one large extra
//! buffer (a full flat copy of every gradient) for a bounded one, and keeps each NCCL call
//! large enough to run near bus bandwidth.
//!
//! # Stream order
//!
//! The NCCL calls are enqueued on the calling thread's current stream, the one tch's kernels
//! go to: the legacy default stream (the null handle) in an eager step, the capture's side
//! stream while a step is captured as a CUDA graph (`train.step_execution: cuda_graph`), so the all-reduce
//! becomes part of the graph. Either way they run after the backward kernels that produced
//! the gradients and before the optimizer kernels that read them, with no host
//! synchronisation in between.
//!
//! # Not yet
//!
//! The all-reduce starts after the whole backward pass: libtorch's per-tensor gradient hooks
//! are not reachable through tch, so buckets cannot be reduced while backward still runs.
//!
//! # Finding NCCL
//!
//! cudarc opens `libnccl.so` at run time. The PyPI torch wheels ship NCCL as
//! `nvidia/nccl/lib/libnccl.so.2` (the name libtorch_cuda loads), which cudarc does not try;
//! `scripts/setup.sh` links it as `.venv/nccl/libnccl.so`, and a binary must find that folder
//! on `LD_LIBRARY_PATH`. [`NcclCollective::init`] checks first and names what is missing
//! instead of letting the loader panic.

#![allow(unsafe_code)]

use std::ffi::c_void;

use anyhow::{Context, bail, ensure};
use cudarc::nccl::sys as nccl;
use tch::{Device, Kind, Tensor};

use crate::train::GradientSync;

/// The 128-byte token every rank needs to join one NCCL communicator; rank 0 creates it and
/// the coordinator's rendezvous hands it to the others (as hex).
#[derive(Clone, PartialEq, Eq)]
pub struct NcclUniqueId(pub [u8; 128]);

impl std::fmt::Debug for NcclUniqueId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("NcclUniqueId(..)")
    }
}

impl NcclUniqueId {
    /// A fresh id (rank 0 only; needs the NCCL library, not a GPU).
    pub fn new() -> anyhow::Result<Self> {
        ensure_nccl_loadable()?;
        let id = cudarc::nccl::result::get_uniqueid()
            .map_err(|err| anyhow::anyhow!("ncclGetUniqueId: {err:?}"))?;
        let mut bytes = [0u8; 128];
        for (byte, value) in bytes.iter_mut().zip(id.internal.iter()) {
            *byte = *value as u8;
        }
        Ok(Self(bytes))
    }

    /// Lower-case hex, for the rendezvous.
    pub fn to_hex(&self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }

    /// Parses [`Self::to_hex`]'s output.
    pub fn from_hex(text: &str) -> anyhow::Result<Self> {
        ensure!(
            text.len() == 256 && text.is_ascii(),
            "an NCCL unique id is 256 hex digits, got {} characters",
            text.len()
        );
        let mut bytes = [0u8; 128];
        for (index, byte) in bytes.iter_mut().enumerate() {
            *byte = u8::from_str_radix(&text[2 * index..2 * index + 2], 16)
                .with_context(|| format!("NCCL unique id: bad hex at byte {index}"))?;
        }
        Ok(Self(bytes))
    }
}

/// How a rank joins the collective.
#[derive(Debug, Clone)]
pub struct NcclConfig {
    pub rank: usize,
    pub world_size: usize,
    /// Upper bound of one all-reduce's buffer (PyTorch DDP's default bucket is 25 MiB).
    pub bucket_bytes: usize,
}

impl NcclConfig {
    pub fn new(rank: usize, world_size: usize) -> Self {
        Self {
            rank,
            world_size,
            bucket_bytes: 25 << 20,
        }
    }
}

/// One rank's NCCL communicator.
pub struct NcclCollective {
    comm: nccl::ncclComm_t,
    rank: usize,
    world_size: usize,
    bucket_bytes: usize,
    device: Device,
}

// The communicator is used by one thread at a time (the trainer's); NCCL allows moving it.
unsafe impl Send for NcclCollective {}

impl NcclCollective {
    /// Joins the communicator of `id` as `config.rank` on `device` (a CUDA device). Blocks
    /// until every rank has joined.
    pub fn init(id: &NcclUniqueId, config: &NcclConfig, device: Device) -> anyhow::Result<Self> {
        let Device::Cuda(index) = device else {
            bail!("NCCL needs a CUDA device, got {device:?} (CPU workers use the TCP collective)");
        };
        ensure!(
            config.rank < config.world_size,
            "rank {} is outside world size {}",
            config.rank,
            config.world_size
        );
        ensure!(
            config.bucket_bytes > 0,
            "nccl bucket_bytes must be positive"
        );
        ensure_nccl_loadable()?;
        // NCCL binds the communicator to the current device: make it tch's device. A tiny
        // tensor on it makes libtorch select and initialise that device's context first.
        let _touch = Tensor::zeros([1], (Kind::Float, device));
        set_current_device(index)?;
        let mut raw = nccl::ncclUniqueId { internal: [0; 128] };
        for (value, byte) in raw.internal.iter_mut().zip(id.0.iter()) {
            *value = *byte as _;
        }
        let mut comm = std::ptr::null_mut();
        // SAFETY: `comm` is a valid out-pointer; the id came from ncclGetUniqueId on rank 0.
        unsafe {
            cudarc::nccl::result::comm_init_rank(
                &mut comm,
                config.world_size as i32,
                raw,
                config.rank as i32,
            )
        }
        .map_err(|err| anyhow::anyhow!("ncclCommInitRank (rank {}): {err:?}", config.rank))?;
        tracing::info!(
            rank = config.rank,
            world_size = config.world_size,
            cuda = index,
            "joined the NCCL communicator"
        );
        Ok(Self {
            comm,
            rank: config.rank,
            world_size: config.world_size,
            bucket_bytes: config.bucket_bytes,
            device,
        })
    }

    /// Runs `op` on every bucket of `tensors`: pack, call, unpack.
    fn for_each_bucket(
        &mut self,
        tensors: &[Tensor],
        what: &str,
        op: impl Fn(&Self, &Tensor, nccl::ncclDataType_t, usize) -> anyhow::Result<()>,
    ) -> anyhow::Result<()> {
        let _guard = tch::no_grad_guard();
        for tensor in tensors {
            ensure!(
                tensor.device() == self.device,
                "{what}: a tensor is on {:?}, the communicator on {:?}",
                tensor.device(),
                self.device
            );
        }
        let sizes: Vec<(Kind, usize)> = tensors.iter().map(|t| (t.kind(), t.numel())).collect();
        for bucket in plan_buckets(&sizes, self.bucket_bytes) {
            let members: Vec<&Tensor> = bucket.iter().map(|&i| &tensors[i]).collect();
            let kind = members[0].kind();
            // A bucket of one contiguous tensor (a flat gradient buffer) is reduced where it
            // lies: no packing copy, no unpacking.
            if let [only] = members.as_slice()
                && only.is_contiguous()
            {
                op(self, &only.view([-1]), nccl_kind(kind)?, only.numel())?;
                continue;
            }
            let flat = Tensor::cat(
                &members.iter().map(|t| t.reshape([-1])).collect::<Vec<_>>(),
                0,
            );
            op(self, &flat, nccl_kind(kind)?, flat.numel())?;
            let mut offset = 0i64;
            for tensor in members {
                let count = tensor.numel() as i64;
                let part = flat.narrow(0, offset, count).view_as(tensor);
                tensor.shallow_clone().copy_(&part);
                offset += count;
            }
        }
        Ok(())
    }
}

impl GradientSync for NcclCollective {
    fn rank(&self) -> usize {
        self.rank
    }

    fn world_size(&self) -> usize {
        self.world_size
    }

    fn all_reduce_mean(&mut self, tensors: &[Tensor]) -> anyhow::Result<()> {
        self.for_each_bucket(tensors, "all-reduce", |this, flat, dtype, count| {
            let pointer = flat.data_ptr();
            let stream = crate::cuda_graph::current_stream(this.device).cast();
            // SAFETY: `flat` is a contiguous CUDA buffer of `count` elements of `dtype` on the
            // communicator's device, alive until the call returns; in-place is allowed. The
            // stream is the one tch's kernels are queued on (module docs).
            unsafe {
                cudarc::nccl::result::all_reduce(
                    pointer as *const c_void,
                    pointer,
                    count,
                    dtype,
                    nccl::ncclRedOp_t::ncclAvg,
                    this.comm,
                    stream,
                )
            }
            .map(|_| ())
            .map_err(|err| anyhow::anyhow!("ncclAllReduce of {count} values: {err:?}"))
        })
    }

    fn broadcast_from_root(&mut self, tensors: &[Tensor]) -> anyhow::Result<()> {
        self.for_each_bucket(tensors, "broadcast", |this, flat, dtype, count| {
            let pointer = flat.data_ptr();
            let stream = crate::cuda_graph::current_stream(this.device).cast();
            // SAFETY: as in `all_reduce_mean`.
            unsafe {
                cudarc::nccl::result::broadcast(
                    pointer as *const c_void,
                    pointer,
                    count,
                    dtype,
                    0,
                    this.comm,
                    stream,
                )
            }
            .map(|_| ())
            .map_err(|err| anyhow::anyhow!("ncclBroadcast of {count} values: {err:?}"))
        })
    }
}

impl Drop for NcclCollective {
    fn drop(&mut self) {
        // SAFETY: the communicator was created by `init` and is destroyed once.
        if let Err(err) = unsafe { cudarc::nccl::result::comm_destroy(self.comm) } {
            tracing::warn!(?err, "ncclCommDestroy failed");
        }
    }
}

/// Groups tensors (by index, in order) into buckets of one dtype and at most `limit` bytes;
/// a tensor larger than `limit` gets a bucket of its own. Every rank computes the same plan
/// from the same sizes, which is what keeps their NCCL calls matched.
pub fn plan_buckets(sizes: &[(Kind, usize)], limit: usize) -> Vec<Vec<usize>> {
    let mut buckets: Vec<Vec<usize>> = Vec::new();
    let mut open: Vec<(Kind, usize, usize)> = Vec::new(); // (kind, bucket index, bytes)
    for (index, &(kind, numel)) in sizes.iter().enumerate() {
        if numel == 0 {
            continue;
        }
        let bytes = numel * kind.elt_size_in_bytes();
        match open.iter_mut().find(|(k, _, _)| *k == kind) {
            Some((_, bucket, used)) if *used + bytes <= limit => {
                buckets[*bucket].push(index);
                *used += bytes;
            }
            Some(slot) => {
                buckets.push(vec![index]);
                *slot = (kind, buckets.len() - 1, bytes);
            }
            None => {
                buckets.push(vec![index]);
                open.push((kind, buckets.len() - 1, bytes));
            }
        }
    }
    buckets
}

fn nccl_kind(kind: Kind) -> anyhow::Result<nccl::ncclDataType_t> {
    Ok(match kind {
        Kind::Float => nccl::ncclDataType_t::ncclFloat32,
        Kind::BFloat16 => nccl::ncclDataType_t::ncclBfloat16,
        Kind::Half => nccl::ncclDataType_t::ncclFloat16,
        Kind::Double => nccl::ncclDataType_t::ncclFloat64,
        other => bail!("NCCL all-reduce of {other:?} tensors is not supported"),
    })
}

/// Fails with an actionable message when cudarc cannot open `libnccl.so`.
fn ensure_nccl_loadable() -> anyhow::Result<()> {
    // SAFETY: only tries to dlopen the candidate names.
    if unsafe { nccl::is_culib_present() } {
        return Ok(());
    }
    bail!(
        "the NCCL library (libnccl.so) is not on LD_LIBRARY_PATH; the torch wheel ships it as \
         nvidia/nccl/lib/libnccl.so.2 and scripts/setup.sh links it as .venv/nccl/libnccl.so"
    )
}

/// Makes CUDA device `index` current for this thread, through the driver API.
fn set_current_device(index: usize) -> anyhow::Result<()> {
    use cudarc::driver::result as driver;
    driver::init().map_err(|err| anyhow::anyhow!("cuInit: {err:?}"))?;
    let device =
        driver::device::get(index as i32).map_err(|err| anyhow::anyhow!("cuDeviceGet: {err:?}"))?;
    // SAFETY: retains the primary context libtorch also uses and makes it current.
    unsafe {
        let context = driver::primary_ctx::retain(device)
            .map_err(|err| anyhow::anyhow!("cuDevicePrimaryCtxRetain: {err:?}"))?;
        driver::ctx::set_current(context)
            .map_err(|err| anyhow::anyhow!("cuCtxSetCurrent: {err:?}"))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_keep_order_split_by_dtype_and_respect_the_limit() {
        let f = Kind::Float;
        let b = Kind::BFloat16;
        // 4-byte floats: 10 values = 40 bytes; limit 100 bytes.
        let sizes = [
            (f, 10),
            (f, 10),
            (b, 10),
            (f, 10),
            (f, 30),
            (b, 0),
            (b, 60),
            (f, 1),
        ];
        let plan = plan_buckets(&sizes, 100);
        assert_eq!(
            plan,
            vec![vec![0, 1], vec![2], vec![3], vec![4], vec![6], vec![7]]
        );
        // Every non-empty tensor lands in exactly one bucket, each bucket has one dtype.
        let mut seen: Vec<usize> = plan.iter().flatten().copied().collect();
        seen.sort_unstable();
        assert_eq!(seen, vec![0, 1, 2, 3, 4, 6, 7]);
        for bucket in &plan {
            assert!(bucket.iter().all(|&i| sizes[i].0 == sizes[bucket[0]].0));
        }
    }

    #[test]
    fn unique_ids_round_trip_through_hex_and_bad_hex_is_named() {
        let mut bytes = [0u8; 128];
        for (i, b) in bytes.iter_mut().enumerate() {
            *b = (i * 37 % 256) as u8;
        }
        let id = NcclUniqueId(bytes);
        assert_eq!(NcclUniqueId::from_hex(&id.to_hex()).unwrap(), id);
        assert!(
            NcclUniqueId::from_hex("abc")
                .unwrap_err()
                .to_string()
                .contains("256 hex digits")
        );
        let mut bad = id.to_hex();
        bad.replace_range(10..12, "zz");
        assert!(
            NcclUniqueId::from_hex(&bad)
                .unwrap_err()
                .to_string()
                .contains("byte 5")
        );
    }

    #[test]
    fn a_cpu_device_is_refused_with_a_reason() {
        let id = NcclUniqueId([0; 128]);
        let err = NcclCollective::init(&id, &NcclConfig::new(0, 1), Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("CUDA device"), "{err}");
    }
}
