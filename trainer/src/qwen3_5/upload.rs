//! Host-to-device copies that do not make the host wait for the GPU.
//!
//! A blocking copy from host memory (`Tensor::to_device`) returns only once the device has
//! run everything queued before it. Inside a training step that stalls the host, which then
//! cannot queue the next kernels while the GPU works, and it is a sync a CUDA graph capture
//! refuses. From page-locked memory the copy is asynchronous on the current stream, ordered
//! before the kernels that read it, and the caching host allocator keeps the buffer until
//! the copy has run.

use std::sync::Mutex;

use tch::{Device, Tensor};

/// `host` on `device`, copied without waiting when `device` is a GPU (through a page-locked
/// buffer unless `host` already is one). On the CPU, or already on `device`, it is `host`.
pub fn upload(host: &Tensor, device: Device) -> Tensor {
    if host.device() == device {
        return host.shallow_clone();
    }
    if !device.is_cuda() || host.device() != Device::Cpu {
        return host.to_device(device);
    }
    pinned(host.shallow_clone(), device).to_device_(device, host.kind(), true, false)
}

/// `host` in page-locked memory when `device` is a GPU (unchanged if it already is, or if
/// the host allocator refuses, when copies from it merely wait); as it is otherwise.
pub fn pinned(host: Tensor, device: Device) -> Tensor {
    if !device.is_cuda() || host.device() != Device::Cpu {
        return host;
    }
    match crate::aten_ext::is_pinned(&host) {
        Ok(true) => host,
        _ => crate::aten_ext::pin_memory(&host).unwrap_or(host),
    }
}

/// A host constant (rotary frequencies, say) that a forward pass reads on its device: uploaded
/// on first use there and reused, so later passes copy nothing.
#[derive(Debug)]
pub struct DeviceConstant {
    host: Tensor,
    on_device: Mutex<Option<Tensor>>,
}

impl DeviceConstant {
    pub fn new(host: Tensor) -> Self {
        Self {
            host,
            on_device: Mutex::new(None),
        }
    }

    /// The constant on `device` (the last device asked for is kept).
    pub fn on(&self, device: Device) -> Tensor {
        if device == Device::Cpu {
            return self.host.shallow_clone();
        }
        let mut cached = self.on_device.lock().unwrap_or_else(|e| e.into_inner());
        match &*cached {
            Some(tensor) if tensor.device() == device => tensor.shallow_clone(),
            _ => {
                let tensor = upload(&self.host, device);
                *cached = Some(tensor.shallow_clone());
                tensor
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_upload_holds_the_host_values() {
        let host = Tensor::from_slice(&[3i64, 1, 4, 1, 5]).view([1, 5]);
        let device = if tch::Cuda::is_available() {
            Device::Cuda(0)
        } else {
            Device::Cpu
        };
        let copied = upload(&host, device);
        assert_eq!(copied.device(), device);
        assert!(copied.to_device(Device::Cpu).equal(&host));
    }
}
