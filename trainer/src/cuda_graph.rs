#![allow(unsafe_code)] // FFI to csrc/cuda_graph.cpp; every call is wrapped in a safe method here.

//! CUDA graphs (`at::cuda::CUDAGraph`, which tch does not bind): the kernels of some work
//! captured once and replayed with one launch, so a step bound by the host's per-kernel
//! launch cost runs at the GPU's pace.
//!
//! Capture records kernels and the addresses they read and write, not values: a replay reads
//! whatever its input tensors hold then, so callers copy new inputs into the tensors the
//! capture read and keep every tensor it touched alive. The captured work must not make the
//! host wait for the GPU (no reads back, no blocking copies; `PhaseTimer::counting_syncs`
//! finds them) and must have the shapes of every replay. Builds whose libtorch has no CUDA
//! have the type, and capturing fails saying so.

use std::ffi::c_void;

use tch::Device;

use crate::aten_ext::AtenError;

/// Captured GPU work, replayable.
#[derive(Debug)]
pub struct CudaGraph {
    handle: *mut c_void,
}

impl CudaGraph {
    /// Runs `work` once under capture on CUDA device `device` and returns the graph with
    /// `work`'s result (its tensors are the graph's outputs: each replay rewrites them).
    /// Nothing `work` queues runs during capture: replay the graph to run it.
    pub fn capture<R>(device: Device, work: impl FnOnce() -> R) -> Result<(Self, R), AtenError> {
        Self::capture_into(device, None, work)
    }

    /// [`Self::capture`] allocating from `share`'s memory pool (None: a pool of its own).
    /// Graphs that share a pool must never run at once, and whatever one of them leaves for
    /// later (its outputs) must stay allocated: the others' scratch may otherwise take it.
    pub fn capture_into<R>(
        device: Device,
        share: Option<&CudaGraph>,
        work: impl FnOnce() -> R,
    ) -> Result<(Self, R), AtenError> {
        let Device::Cuda(index) = device else {
            return Err(failure(
                "cuda_graph_capture",
                format!("{device:?} is not a CUDA device"),
            ));
        };
        let share = share.map_or(std::ptr::null_mut(), |graph| graph.handle);
        imp::capture(index, share, work)
    }

    /// Launches the captured work on the current stream.
    pub fn replay(&self) -> Result<(), AtenError> {
        imp::replay(self.handle)
    }
}

impl Drop for CudaGraph {
    fn drop(&mut self) {
        imp::free(self.handle);
    }
}

/// A marker in the current CUDA stream: [`Self::synchronize`] waits for the work queued
/// before it, and for nothing queued after (a blocking read of a tensor waits for
/// everything on the stream).
#[derive(Debug)]
pub struct CudaEvent {
    handle: *mut c_void,
}

impl CudaEvent {
    /// Records a marker on the calling thread's current stream of CUDA device `device`.
    pub fn record(device: Device) -> Result<Self, AtenError> {
        let Device::Cuda(index) = device else {
            return Err(failure(
                "cuda_event_record",
                format!("{device:?} is not a CUDA device"),
            ));
        };
        imp::event_record(index).map(|handle| Self { handle })
    }

    /// Waits until the work queued before the marker has run.
    pub fn synchronize(&self) -> Result<(), AtenError> {
        imp::event_synchronize(self.handle)
    }
}

impl Drop for CudaEvent {
    fn drop(&mut self) {
        imp::event_free(self.handle);
    }
}

// The handles are owned, and c10's events and graphs may be used from any thread.
unsafe impl Send for CudaEvent {}

/// The calling thread's current stream on `device` as a `cudaStream_t` (a capture's side
/// stream while capturing; null for the legacy default stream, a CPU device or a build
/// without CUDA), for work queued outside ATen, such as NCCL's.
pub fn current_stream(device: Device) -> *mut c_void {
    match device {
        Device::Cuda(index) => imp::current_stream(index),
        _ => std::ptr::null_mut(),
    }
}

fn failure(op: &str, message: String) -> AtenError {
    AtenError {
        op: op.into(),
        message,
    }
}

#[cfg(sgwam_cuda)]
mod imp {
    use std::ffi::{c_char, c_int, c_void};

    use super::{CudaGraph, failure};
    use crate::aten_ext::AtenError;

    unsafe extern "C" {
        fn sgwam_cuda_graph_begin(
            device: c_int,
            share: *mut c_void,
            err: *mut c_char,
            err_len: usize,
        ) -> *mut c_void;
        fn sgwam_cuda_graph_end(graph: *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
        fn sgwam_cuda_graph_replay(graph: *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
        fn sgwam_cuda_graph_free(graph: *mut c_void);
        fn sgwam_cuda_current_stream(device: c_int) -> *mut c_void;
        fn sgwam_cuda_event_record(device: c_int, err: *mut c_char, err_len: usize) -> *mut c_void;
        fn sgwam_cuda_event_synchronize(
            event: *mut c_void,
            err: *mut c_char,
            err_len: usize,
        ) -> c_int;
        fn sgwam_cuda_event_free(event: *mut c_void);
    }

    fn message(err: &[u8]) -> String {
        let end = err.iter().position(|&b| b == 0).unwrap_or(err.len());
        String::from_utf8_lossy(&err[..end]).into_owned()
    }

    pub fn capture<R>(
        index: usize,
        share: *mut c_void,
        work: impl FnOnce() -> R,
    ) -> Result<(CudaGraph, R), AtenError> {
        let mut err = vec![0u8; 4096];
        let handle = unsafe {
            sgwam_cuda_graph_begin(index as c_int, share, err.as_mut_ptr().cast(), err.len())
        };
        if handle.is_null() {
            return Err(failure("cuda_graph_capture", message(&err)));
        }
        // From here the graph is freed on every path, the capture ended on every path.
        let graph = CudaGraph { handle };
        let result = work();
        let status = unsafe { sgwam_cuda_graph_end(handle, err.as_mut_ptr().cast(), err.len()) };
        if status != 0 {
            return Err(failure("cuda_graph_capture", message(&err)));
        }
        Ok((graph, result))
    }

    pub fn replay(handle: *mut c_void) -> Result<(), AtenError> {
        let mut err = vec![0u8; 4096];
        let status = unsafe { sgwam_cuda_graph_replay(handle, err.as_mut_ptr().cast(), err.len()) };
        if status != 0 {
            return Err(failure("cuda_graph_replay", message(&err)));
        }
        Ok(())
    }

    pub fn free(handle: *mut c_void) {
        unsafe { sgwam_cuda_graph_free(handle) }
    }

    pub fn current_stream(index: usize) -> *mut c_void {
        unsafe { sgwam_cuda_current_stream(index as c_int) }
    }

    pub fn event_record(index: usize) -> Result<*mut c_void, AtenError> {
        let mut err = vec![0u8; 4096];
        let handle =
            unsafe { sgwam_cuda_event_record(index as c_int, err.as_mut_ptr().cast(), err.len()) };
        if handle.is_null() {
            return Err(failure("cuda_event_record", message(&err)));
        }
        Ok(handle)
    }

    pub fn event_synchronize(handle: *mut c_void) -> Result<(), AtenError> {
        let mut err = vec![0u8; 4096];
        let status =
            unsafe { sgwam_cuda_event_synchronize(handle, err.as_mut_ptr().cast(), err.len()) };
        if status != 0 {
            return Err(failure("cuda_event_synchronize", message(&err)));
        }
        Ok(())
    }

    pub fn event_free(handle: *mut c_void) {
        unsafe { sgwam_cuda_event_free(handle) }
    }
}

#[cfg(not(sgwam_cuda))]
mod imp {
    use std::ffi::c_void;

    use super::{CudaGraph, failure};
    use crate::aten_ext::AtenError;

    pub fn capture<R>(
        _: usize,
        _: *mut c_void,
        _: impl FnOnce() -> R,
    ) -> Result<(CudaGraph, R), AtenError> {
        Err(failure(
            "cuda_graph_capture",
            "this build's libtorch has no CUDA".into(),
        ))
    }

    pub fn replay(_: *mut c_void) -> Result<(), AtenError> {
        Err(failure(
            "cuda_graph_replay",
            "this build's libtorch has no CUDA".into(),
        ))
    }

    pub fn free(_: *mut c_void) {}

    pub fn current_stream(_: usize) -> *mut c_void {
        std::ptr::null_mut()
    }

    pub fn event_record(_: usize) -> Result<*mut c_void, AtenError> {
        Err(failure(
            "cuda_event_record",
            "this build's libtorch has no CUDA".into(),
        ))
    }

    pub fn event_synchronize(_: *mut c_void) -> Result<(), AtenError> {
        Ok(())
    }

    pub fn event_free(_: *mut c_void) {}
}

#[cfg(test)]
mod tests {
    use tch::{Kind, Tensor};

    use super::*;

    #[test]
    fn a_replay_recomputes_from_what_the_inputs_hold_then() {
        if !tch::Cuda::is_available() {
            let error = CudaGraph::capture(Device::Cpu, || ())
                .unwrap_err()
                .to_string();
            assert!(error.contains("not a CUDA device"), "{error}");
            assert!(CudaEvent::record(Device::Cpu).is_err());
            assert!(current_stream(Device::Cpu).is_null());
            return;
        }
        let device = Device::Cuda(0);
        let x = Tensor::ones([1024], (Kind::Float, device));
        // Warm the allocator and kernels outside the capture, as torch.cuda.graph advises.
        let _ = &x * 2.0 + 1.0;
        let (graph, y) = CudaGraph::capture(device, || &x * 2.0 + 1.0).unwrap();
        graph.replay().unwrap();
        assert_eq!(y.sum(Kind::Float).double_value(&[]), 3.0 * 1024.0);
        let _ = x.shallow_clone().fill_(5.0);
        graph.replay().unwrap();
        assert_eq!(y.sum(Kind::Float).double_value(&[]), 11.0 * 1024.0);
        // An event waits for what was queued before it.
        let z = &y + 1.0;
        let event = CudaEvent::record(device).unwrap();
        event.synchronize().unwrap();
        assert_eq!(z.sum(Kind::Float).double_value(&[]), 12.0 * 1024.0);
        // A read back inside the capture is refused, and the error says so.
        let error = CudaGraph::capture(device, || (&x * 3.0).sum(Kind::Float).f_double_value(&[]));
        assert!(error.is_err());
    }
}
