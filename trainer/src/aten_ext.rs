#![allow(unsafe_code)] // FFI to csrc/aten_ext.cpp and csrc/delta_rule.cpp; every call is wrapped in a safe function here.

//! Safe wrappers of the ATen functions in `trainer/csrc/aten_ext.cpp` that tch 0.24 does not
//! bind: torch's fused AdamW, the `_foreach_*` operators, setting a gradient, the CUDA caching allocator's
//! counters, and c10's CUDA sync-debug mode with a counter of the syncs it reports; and the
//! one-chunk delta rule of `trainer/csrc/delta_rule.cpp`, an autograd function of our own.
//!
//! On a GPU the per-parameter path launches about a dozen kernels for each of the policy's
//! ~400 parameters every step; these launch a handful for all of them (what PyTorch's
//! `AdamW(fused=True)`, `clip_grad_norm_(foreach=True)` and foreach EMA updates run).
//! They also run on the CPU, which is how the tests compare them with the per-parameter path.

use std::ffi::{c_char, c_int};

use tch::Tensor;
use torch_sys::C_tensor;

/// A libtorch call of this module failed (the C++ exception's message).
#[derive(Debug, thiserror::Error)]
#[error("libtorch's `{op}` failed: {message}")]
pub struct AtenError {
    pub op: String,
    pub message: String,
}

unsafe extern "C" {
    fn sgwam_fused_adamw(
        params: *const *const C_tensor,
        grads: *const *const C_tensor,
        exp_avgs: *const *const C_tensor,
        exp_avg_sqs: *const *const C_tensor,
        steps: *const *const C_tensor,
        n: usize,
        lr: f64,
        beta1: f64,
        beta2: f64,
        weight_decay: f64,
        eps: f64,
        lr_tensor: *const C_tensor,
        found_inf: *const C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    fn sgwam_foreach_add_tensor(
        tensors: *const *const C_tensor,
        n: usize,
        other: *const C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    fn sgwam_foreach_lerp_tensor(
        tensors: *const *const C_tensor,
        ends: *const *const C_tensor,
        n: usize,
        weight: *const C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    fn sgwam_foreach_add_scalar(
        tensors: *const *const C_tensor,
        n: usize,
        scalar: f64,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    fn sgwam_foreach_mul_tensor(
        tensors: *const *const C_tensor,
        n: usize,
        factor: *const C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    fn sgwam_foreach_lerp_scalar(
        tensors: *const *const C_tensor,
        ends: *const *const C_tensor,
        n: usize,
        weight: f64,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    fn sgwam_foreach_copy(
        tensors: *const *const C_tensor,
        sources: *const *const C_tensor,
        n: usize,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    fn sgwam_set_grad(
        tensor: *const C_tensor,
        grad: *const C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    fn sgwam_cuda_memory_stats(
        device: c_int,
        reset_peak: c_int,
        out: *mut i64,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    fn sgwam_foreach_norm_f32(
        tensors: *const *const C_tensor,
        n: usize,
        out: *mut *mut C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    fn sgwam_cuda_sync_debug(mode: c_int, err: *mut c_char, err_len: usize) -> c_int;
    fn sgwam_pin_memory(
        tensor: *const C_tensor,
        out: *mut *mut C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    fn sgwam_is_pinned(
        tensor: *const C_tensor,
        out: *mut c_int,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    fn sgwam_cuda_syncs_take() -> i64;
    fn sgwam_intra_op_threads_here(threads: c_int) -> c_int;
    fn sgwam_delta_rule_single_chunk(
        query: *const C_tensor,
        key: *const C_tensor,
        value: *const C_tensor,
        cum_decay: *const C_tensor,
        beta: *const C_tensor,
        out: *mut *mut C_tensor,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
}

/// The hyperparameters of one fused AdamW call (one parameter group).
#[derive(Debug, Clone, Copy)]
pub struct FusedAdamW {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub weight_decay: f64,
    pub eps: f64,
}

/// Where a fused AdamW update reads its rate and whether it counts, without the host.
#[derive(Debug, Clone, Copy)]
pub struct DeviceGate<'a> {
    /// The learning rate, a one-element float32 tensor on the parameters' device.
    pub lr: &'a Tensor,
    /// 1 where the step is to be skipped (a non-finite loss or gradient), else 0: float32,
    /// one element, on that device.
    pub found_inf: &'a Tensor,
}

/// AdamW in place over parameters of one dtype and device (`torch._fused_adamw_`, decoupled
/// weight decay). `steps` are float32 scalars on that device, already counting this step.
/// With `gate` the rate is `gate.lr` (`hyper.lr` is then unused) and the kernel leaves
/// everything as it was where `gate.found_inf` is 1.
pub fn fused_adamw_(
    params: &[&Tensor],
    grads: &[&Tensor],
    exp_avgs: &[&Tensor],
    exp_avg_sqs: &[&Tensor],
    steps: &[&Tensor],
    hyper: FusedAdamW,
    gate: Option<DeviceGate>,
) -> Result<(), AtenError> {
    let n = same_len(
        "fused_adamw",
        params.len(),
        &[grads, exp_avgs, exp_avg_sqs, steps],
    )?;
    if n == 0 {
        return Ok(());
    }
    let (p, g, m, v, s) = (
        ptrs(params),
        ptrs(grads),
        ptrs(exp_avgs),
        ptrs(exp_avg_sqs),
        ptrs(steps),
    );
    checked("fused_adamw", |err, len| unsafe {
        sgwam_fused_adamw(
            p.as_ptr(),
            g.as_ptr(),
            m.as_ptr(),
            v.as_ptr(),
            s.as_ptr(),
            n,
            hyper.lr,
            hyper.beta1,
            hyper.beta2,
            hyper.weight_decay,
            hyper.eps,
            gate.map_or(std::ptr::null(), |g| g.lr.as_ptr()),
            gate.map_or(std::ptr::null(), |g| g.found_inf.as_ptr()),
            err,
            len,
        )
    })
}

/// `tensors[i] += scalar`.
pub fn foreach_add_scalar_(tensors: &[&Tensor], scalar: f64) -> Result<(), AtenError> {
    if tensors.is_empty() {
        return Ok(());
    }
    let t = ptrs(tensors);
    checked("foreach_add", |err, len| unsafe {
        sgwam_foreach_add_scalar(t.as_ptr(), t.len(), scalar, err, len)
    })
}

/// `tensors[i] += other`, where `other` is a one-element tensor read on the device.
pub fn foreach_add_tensor_(tensors: &[&Tensor], other: &Tensor) -> Result<(), AtenError> {
    if tensors.is_empty() {
        return Ok(());
    }
    let t = ptrs(tensors);
    checked("foreach_add", |err, len| unsafe {
        sgwam_foreach_add_tensor(t.as_ptr(), t.len(), other.as_ptr(), err, len)
    })
}

/// `tensors[i] = lerp(tensors[i], ends[i], weight)`, where `weight` is a one-element tensor
/// read on the device.
pub fn foreach_lerp_tensor_(
    tensors: &[&Tensor],
    ends: &[&Tensor],
    weight: &Tensor,
) -> Result<(), AtenError> {
    let n = same_len("foreach_lerp", tensors.len(), &[ends])?;
    if n == 0 {
        return Ok(());
    }
    let (t, e) = (ptrs(tensors), ptrs(ends));
    checked("foreach_lerp", |err, len| unsafe {
        sgwam_foreach_lerp_tensor(t.as_ptr(), e.as_ptr(), n, weight.as_ptr(), err, len)
    })
}

/// `tensors[i] *= factor`, where `factor` is a one-element tensor (read on the device, so
/// clipping needs no host sync for the scale).
pub fn foreach_mul_tensor_(tensors: &[&Tensor], factor: &Tensor) -> Result<(), AtenError> {
    if tensors.is_empty() {
        return Ok(());
    }
    let t = ptrs(tensors);
    checked("foreach_mul", |err, len| unsafe {
        sgwam_foreach_mul_tensor(t.as_ptr(), t.len(), factor.as_ptr(), err, len)
    })
}

/// `tensors[i] = lerp(tensors[i], ends[i], weight)`.
pub fn foreach_lerp_scalar_(
    tensors: &[&Tensor],
    ends: &[&Tensor],
    weight: f64,
) -> Result<(), AtenError> {
    let n = same_len("foreach_lerp", tensors.len(), &[ends])?;
    if n == 0 {
        return Ok(());
    }
    let (t, e) = (ptrs(tensors), ptrs(ends));
    checked("foreach_lerp", |err, len| unsafe {
        sgwam_foreach_lerp_scalar(t.as_ptr(), e.as_ptr(), n, weight, err, len)
    })
}

/// `tensors[i].copy_(sources[i])`, converting dtypes where they differ.
pub fn foreach_copy_(tensors: &[&Tensor], sources: &[&Tensor]) -> Result<(), AtenError> {
    let n = same_len("foreach_copy", tensors.len(), &[sources])?;
    if n == 0 {
        return Ok(());
    }
    let (t, s) = (ptrs(tensors), ptrs(sources));
    checked("foreach_copy", |err, len| unsafe {
        sgwam_foreach_copy(t.as_ptr(), s.as_ptr(), n, err, len)
    })
}

/// Makes `grad` the gradient of `tensor` (`tensor.grad = grad`); it must have `tensor`'s
/// shape, kind and device, which is checked here. Backward then accumulates into `grad` in
/// place, so `grad` may be a view of a larger buffer.
pub fn set_grad(tensor: &Tensor, grad: &Tensor) -> Result<(), AtenError> {
    let (want, got) = (
        (tensor.size(), tensor.kind(), tensor.device()),
        (grad.size(), grad.kind(), grad.device()),
    );
    if want != got {
        return Err(AtenError {
            op: "set_grad".into(),
            message: format!("the gradient is {got:?}, its tensor {want:?}"),
        });
    }
    checked("set_grad", |err, len| unsafe {
        sgwam_set_grad(tensor.as_ptr(), grad.as_ptr(), err, len)
    })
}

/// The float32 L2 norm of every tensor (0-dim tensors on their devices).
pub fn foreach_norm_f32(tensors: &[&Tensor]) -> Result<Vec<Tensor>, AtenError> {
    if tensors.is_empty() {
        return Ok(Vec::new());
    }
    let t = ptrs(tensors);
    let mut out: Vec<*mut C_tensor> = vec![std::ptr::null_mut(); t.len()];
    checked("foreach_norm", |err, len| unsafe {
        sgwam_foreach_norm_f32(t.as_ptr(), t.len(), out.as_mut_ptr(), err, len)
    })?;
    // Each pointer is a fresh `at::Tensor` that the C++ side allocated for us to own.
    Ok(out
        .into_iter()
        .map(|p| unsafe { Tensor::from_ptr(p) })
        .collect())
}

/// The CUDA caching allocator's counters of one device, in bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct CudaMemoryStats {
    pub allocated: i64,
    pub peak_allocated: i64,
    pub reserved: i64,
    pub peak_reserved: i64,
}

/// The caching allocator's counters for CUDA device `index` (torch.cuda.memory_allocated
/// and friends); with `reset_peak` the cached free blocks are released afterwards and the
/// peaks restart from the current values.
pub fn cuda_memory_stats(index: usize, reset_peak: bool) -> Result<CudaMemoryStats, AtenError> {
    let mut out = [0i64; 4];
    checked("cuda_memory_stats", |err, len| unsafe {
        sgwam_cuda_memory_stats(
            index as c_int,
            reset_peak as c_int,
            out.as_mut_ptr(),
            err,
            len,
        )
    })?;
    Ok(CudaMemoryStats {
        allocated: out[0],
        peak_allocated: out[1],
        reserved: out[2],
        peak_reserved: out[3],
    })
}

/// `tensor` (on the host) in page-locked memory, so copies to a GPU need not wait: tch's
/// `pin_memory` passes a device, which torch deprecates with a warning on every call.
pub fn pin_memory(tensor: &Tensor) -> Result<Tensor, AtenError> {
    let mut out = std::ptr::null_mut();
    checked("pin_memory", |err, len| unsafe {
        sgwam_pin_memory(tensor.as_ptr(), &mut out, err, len)
    })?;
    Ok(unsafe { Tensor::from_ptr(out) })
}

/// Whether `tensor` is in page-locked host memory.
pub fn is_pinned(tensor: &Tensor) -> Result<bool, AtenError> {
    let mut out: c_int = 0;
    checked("is_pinned", |err, len| unsafe {
        sgwam_is_pinned(tensor.as_ptr(), &mut out, err, len)
    })?;
    Ok(out != 0)
}

/// c10's CUDA sync-debug modes (`torch.cuda.set_sync_debug_mode`): what an operation that
/// makes the host wait for the GPU (a device-to-host read, a copy from pageable memory, a
/// stream synchronize) does besides waiting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SyncDebug {
    Off = 0,
    /// Raise a warning, which [`cuda_syncs_take`] counts.
    Warn = 1,
    /// Fail the operation, naming it in the error.
    Error = 2,
}

/// Sets the sync-debug mode for every CUDA device. From [`SyncDebug::Warn`] on, the sync
/// warnings raised on the calling thread are counted instead of printed. Fails where
/// libtorch has no CUDA runtime.
pub fn cuda_sync_debug(mode: SyncDebug) -> Result<(), AtenError> {
    checked("cuda_sync_debug", |err, len| unsafe {
        sgwam_cuda_sync_debug(mode as c_int, err, len)
    })
}

/// The host syncs counted since the last call (in [`SyncDebug::Warn`] mode).
pub fn cuda_syncs_take() -> i64 {
    unsafe { sgwam_cuda_syncs_take() }
}

/// Runs libtorch's operators on the calling thread with `threads` threads (the rest of the
/// process keeps its count) and returns how many they had, 0 where libtorch has no OpenMP.
/// For threads that run at once, each its own piece of work: with one team of one thread a
/// core each, they contend for the cores instead of sharing them.
pub fn intra_op_threads_here(threads: usize) -> usize {
    let threads = threads.clamp(1, c_int::MAX as usize) as c_int;
    unsafe { sgwam_intra_op_threads_here(threads) }.max(0) as usize
}

/// The gated delta rule over one chunk with a zero initial state, as one autograd function
/// (`trainer/csrc/delta_rule.cpp`: the matrix products and, on CUDA, two kernels of its own
/// compiled at run time): `query`, `key` `[N, C, d_k]` (normalised and scaled), `value`
/// `[N, C, d_v]`, the cumulative log-decay `cum_decay` and `beta` `[N, C]`, all float32 on
/// one device, C at most 256. Returns `[N, C, d_v]`.
pub fn delta_rule_single_chunk(
    query: &Tensor,
    key: &Tensor,
    value: &Tensor,
    cum_decay: &Tensor,
    beta: &Tensor,
) -> Result<Tensor, AtenError> {
    let mut out = std::ptr::null_mut();
    checked("delta_rule_single_chunk", |err, len| unsafe {
        sgwam_delta_rule_single_chunk(
            query.as_ptr(),
            key.as_ptr(),
            value.as_ptr(),
            cum_decay.as_ptr(),
            beta.as_ptr(),
            &mut out,
            err,
            len,
        )
    })?;
    Ok(unsafe { Tensor::from_ptr(out) })
}

fn ptrs(tensors: &[&Tensor]) -> Vec<*const C_tensor> {
    tensors.iter().map(|t| t.as_ptr()).collect()
}

fn same_len(op: &str, n: usize, others: &[&[&Tensor]]) -> Result<usize, AtenError> {
    if others.iter().any(|list| list.len() != n) {
        return Err(AtenError {
            op: op.into(),
            message: "tensor lists of different lengths".into(),
        });
    }
    Ok(n)
}

/// Runs one shim call and turns a caught C++ exception into an error naming the operator.
/// Runs an FFI call that reports a C++ exception by writing its message into the buffer it
/// is given and returning nonzero; that becomes an [`AtenError`] naming `op`.
pub(crate) fn checked(
    op: &str,
    call: impl FnOnce(*mut c_char, usize) -> c_int,
) -> Result<(), AtenError> {
    let mut err = vec![0u8; 4096];
    let status = call(err.as_mut_ptr().cast(), err.len());
    if status == 0 {
        return Ok(());
    }
    let end = err.iter().position(|&b| b == 0).unwrap_or(err.len());
    Err(AtenError {
        op: op.into(),
        message: String::from_utf8_lossy(&err[..end]).into_owned(),
    })
}

#[cfg(test)]
mod tests {
    use tch::{Device, Kind};

    use super::*;

    #[test]
    fn a_thread_limits_its_own_intra_op_threads_only() {
        let process = tch::get_num_threads();
        let (before, after) = std::thread::spawn(|| {
            let before = intra_op_threads_here(1);
            // An operator big enough to be split, then the count it would split into.
            let _ = Tensor::ones([1 << 20], (Kind::Float, Device::Cpu)).sum(Kind::Float);
            (before, tch::get_num_threads())
        })
        .join()
        .unwrap();
        assert_eq!(before, process as usize, "libtorch here runs on OpenMP");
        assert_eq!(after, 1);
        assert_eq!(tch::get_num_threads(), process);
    }

    fn randn(shape: &[i64]) -> Tensor {
        Tensor::randn(shape, (Kind::Float, Device::Cpu))
    }

    #[test]
    fn foreach_ops_match_their_per_tensor_forms() {
        tch::manual_seed(3);
        let a = [randn(&[3, 4]), randn(&[7])];
        let b = [randn(&[3, 4]), randn(&[7])];
        fn refs(ts: &[Tensor; 2]) -> [&Tensor; 2] {
            [&ts[0], &ts[1]]
        }

        let expected: Vec<Tensor> = a.iter().zip(&b).map(|(x, y)| x.lerp(y, 0.25)).collect();
        foreach_lerp_scalar_(&refs(&a), &refs(&b), 0.25).unwrap();
        for (x, e) in a.iter().zip(&expected) {
            assert!(x.allclose(e, 0.0, 1e-7, false));
        }

        let norms = foreach_norm_f32(&refs(&a)).unwrap();
        for (x, n) in a.iter().zip(&norms) {
            assert!((n.double_value(&[]) - x.norm().double_value(&[])).abs() < 1e-5);
        }

        let before: Vec<Tensor> = a.iter().map(|x| x.copy()).collect();
        foreach_mul_tensor_(&refs(&a), &Tensor::from(0.5f32)).unwrap();
        foreach_add_scalar_(&refs(&a), 2.0).unwrap();
        for (x, x0) in a.iter().zip(&before) {
            assert!(x.allclose(&(x0 * 0.5 + 2.0), 0.0, 1e-7, false));
        }

        let bf16 = [
            Tensor::zeros([3, 4], (Kind::BFloat16, Device::Cpu)),
            Tensor::zeros([7], (Kind::BFloat16, Device::Cpu)),
        ];
        foreach_copy_(&refs(&bf16), &refs(&b)).unwrap();
        for (x, y) in bf16.iter().zip(&b) {
            assert_eq!(x.kind(), Kind::BFloat16);
            assert!(x.equal(&y.to_kind(Kind::BFloat16)));
        }
    }

    #[test]
    fn a_kernel_error_names_the_operator_instead_of_aborting() {
        let a = randn(&[3]);
        let b = randn(&[4]);
        let err = foreach_lerp_scalar_(&[&a], &[&b], 0.5)
            .unwrap_err()
            .to_string();
        assert!(err.contains("foreach_lerp"), "{err}");
        let err = foreach_copy_(&[&a], &[]).unwrap_err().to_string();
        assert!(err.contains("different lengths"), "{err}");
    }

    /// On a GPU: a device read is counted, device-only work is not. Without one the switch
    /// either works (a CUDA build of libtorch, nothing to count) or names what is missing.
    #[test]
    fn host_syncs_are_counted_in_warn_mode() {
        if !tch::Cuda::is_available() {
            if let Err(error) = cuda_sync_debug(SyncDebug::Warn) {
                assert!(error.to_string().contains("CPU-only"), "{error}");
            }
            cuda_sync_debug(SyncDebug::Off).ok();
            return;
        }
        let x = Tensor::ones([4], (Kind::Float, Device::Cuda(0)));
        cuda_sync_debug(SyncDebug::Warn).unwrap();
        cuda_syncs_take();
        let y = (&x * 2.0).sum(Kind::Float);
        assert_eq!(cuda_syncs_take(), 0);
        assert_eq!(y.double_value(&[]), 8.0);
        assert!(cuda_syncs_take() >= 1);
        cuda_sync_debug(SyncDebug::Off).unwrap();
        let _ = y.double_value(&[]);
        assert_eq!(cuda_syncs_take(), 0);
    }

    /// Host memory starts pageable; pinned (where there is a GPU to pin for) it says so.
    #[test]
    fn pinning_is_reported_by_the_tensor() {
        let host = Tensor::ones([8], (Kind::Float, Device::Cpu));
        assert!(!is_pinned(&host).unwrap());
        if tch::Cuda::is_available() {
            let pinned = pin_memory(&host).unwrap();
            assert!(is_pinned(&pinned).unwrap());
            assert!(pinned.equal(&host));
        }
    }
}
