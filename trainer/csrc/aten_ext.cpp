// ATen functions that tch 0.24 does not bind. Its generator skips operators that take lists
// of tensors to update in place (`_fused_adamw_`, `_foreach_*_`), and libtorch's allocator
// counters are not operators at all. These are the
// kernels `torch.optim.AdamW(fused=True)`, `clip_grad_norm_(foreach=True)` and
// `torch._foreach_lerp_` EMA updates run, so the Rust optimizer launches a few kernels per
// step instead of a dozen per parameter.
//
// Tensors cross as `at::Tensor*` (what tch's `Tensor::as_ptr` is). Every function catches
// C++ exceptions and writes the message into `err`, returning nonzero; Rust turns that into
// an error (see trainer/src/aten_ext.rs).

#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/_foreach_add.h>
#include <ATen/ops/_foreach_copy.h>
#include <ATen/ops/_foreach_lerp.h>
#include <ATen/ops/_foreach_mul.h>
#include <ATen/ops/_foreach_norm.h>
#include <ATen/ops/_fused_adamw.h>
#include <c10/core/CachingDeviceAllocator.h>
#include <c10/util/Exception.h>

#include <dlfcn.h>

#include <atomic>
#include <cstdio>
#include <cstring>
#include <exception>
#include <vector>

namespace {

std::vector<at::Tensor> to_list(at::Tensor* const* tensors, size_t n) {
  std::vector<at::Tensor> list;
  list.reserve(n);
  for (size_t i = 0; i < n; ++i) list.push_back(*tensors[i]);
  return list;
}

int report(const std::exception& e, char* err, size_t err_len) {
  if (err_len > 0) std::snprintf(err, err_len, "%s", e.what());
  return 1;
}

// c10's CUDA sync-debug mode lives in one object, `c10::cuda::warning_state()`'s static
// `WarningState` (a single `SyncDebugMode` enum: 0 off, 1 warn, 2 error). The accessor is
// inline in a CUDA header, but the object is a unique symbol that libc10_cuda exports, so
// it is found by name without compiling against CUDA: a CPU-only libtorch simply lacks it.
constexpr const char* kSyncDebugState = "_ZZN3c104cuda13warning_stateEvE14warning_state_";
constexpr const char* kSyncWarning = "called a synchronizing CUDA operation";

// Counts the sync warnings c10 raises in warn mode and hands every other warning to the
// handler it replaced.
class SyncCounter : public c10::WarningHandler {
 public:
  void process(const c10::Warning& warning) override {
    if (warning.msg().find(kSyncWarning) != std::string::npos) {
      count.fetch_add(1, std::memory_order_relaxed);
    } else if (previous != nullptr) {
      previous->process(warning);
    }
  }
  c10::WarningHandler* previous = nullptr;
  std::atomic<int64_t> count{0};
};

SyncCounter& sync_counter() {
  static SyncCounter counter;
  return counter;
}

}  // namespace

extern "C" {

// AdamW over `n` parameters of one dtype and device, in place: torch's `_fused_adamw_`.
// `steps` are float32 scalars on the parameters' device, already incremented for this step.
// With `lr_tensor` and `found_inf` (one-element tensors, else null) the rate is read on the
// device and the update skips itself where `found_inf` is 1, so the host need not decide.
int sgwam_fused_adamw(at::Tensor* const* params, at::Tensor* const* grads,
                      at::Tensor* const* exp_avgs, at::Tensor* const* exp_avg_sqs,
                      at::Tensor* const* steps, size_t n, double lr, double beta1, double beta2,
                      double weight_decay, double eps, const at::Tensor* lr_tensor,
                      const at::Tensor* found_inf, char* err, size_t err_len) {
  try {
    if (lr_tensor != nullptr && found_inf != nullptr) {
      at::_fused_adamw_(to_list(params, n), to_list(grads, n), to_list(exp_avgs, n),
                        to_list(exp_avg_sqs, n), /*max_exp_avg_sqs=*/{}, to_list(steps, n),
                        *lr_tensor, beta1, beta2, weight_decay, eps, /*amsgrad=*/false,
                        /*maximize=*/false, /*grad_scale=*/std::nullopt, *found_inf);
      return 0;
    }
    at::_fused_adamw_(to_list(params, n), to_list(grads, n), to_list(exp_avgs, n),
                      to_list(exp_avg_sqs, n), /*max_exp_avg_sqs=*/{}, to_list(steps, n), lr,
                      beta1, beta2, weight_decay, eps, /*amsgrad=*/false, /*maximize=*/false);
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

// self[i] += scalar.
int sgwam_foreach_add_scalar(at::Tensor* const* self, size_t n, double scalar, char* err,
                             size_t err_len) {
  try {
    at::_foreach_add_(to_list(self, n), at::Scalar(scalar));
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

// self[i] += other (a one-element tensor, read on the device).
int sgwam_foreach_add_tensor(at::Tensor* const* self, size_t n, const at::Tensor* other,
                             char* err, size_t err_len) {
  try {
    at::_foreach_add_(to_list(self, n), *other);
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

// self[i] = lerp(self[i], ends[i], weight), the weight a one-element tensor read on the device.
int sgwam_foreach_lerp_tensor(at::Tensor* const* self, at::Tensor* const* ends, size_t n,
                              const at::Tensor* weight, char* err, size_t err_len) {
  try {
    const std::vector<at::Tensor> weights(n, *weight);
    at::_foreach_lerp_(to_list(self, n), to_list(ends, n), weights);
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

// self[i] *= factor (a one-element tensor, so no host sync is needed to read it).
int sgwam_foreach_mul_tensor(at::Tensor* const* self, size_t n, const at::Tensor* factor,
                             char* err, size_t err_len) {
  try {
    at::_foreach_mul_(to_list(self, n), *factor);
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

// self[i] = lerp(self[i], ends[i], weight).
int sgwam_foreach_lerp_scalar(at::Tensor* const* self, at::Tensor* const* ends, size_t n,
                              double weight, char* err, size_t err_len) {
  try {
    at::_foreach_lerp_(to_list(self, n), to_list(ends, n), at::Scalar(weight));
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

// self[i].copy_(src[i]), converting dtypes where they differ.
int sgwam_foreach_copy(at::Tensor* const* self, at::Tensor* const* src, size_t n, char* err,
                       size_t err_len) {
  try {
    at::_foreach_copy_(to_list(self, n), to_list(src, n));
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

// self.grad = grad, unchecked (the caller gives it self's shape, dtype and device). With a
// view of a flat buffer as the gradient, backward accumulates into the buffer in place, as
// DDP's `gradient_as_bucket_view` does.
int sgwam_set_grad(at::Tensor* self, at::Tensor* grad, char* err, size_t err_len) {
  try {
    self->mutable_grad() = *grad;
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

// out[i] = new tensor holding the float32 L2 norm of self[i]; the caller owns and frees them
// (tch's Tensor::from_ptr takes ownership).
int sgwam_foreach_norm_f32(at::Tensor* const* self, size_t n, at::Tensor** out, char* err,
                           size_t err_len) {
  try {
    auto norms = at::_foreach_norm(to_list(self, n), at::Scalar(2.0), at::ScalarType::Float);
    for (size_t i = 0; i < n; ++i) out[i] = new at::Tensor(std::move(norms[i]));
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

// The CUDA caching allocator's byte counts on `device` (what torch.cuda.memory_allocated,
// max_memory_allocated, memory_reserved and max_memory_reserved return): out[0..4] =
// allocated, peak allocated, reserved, peak reserved. With `reset_peak` the cached free
// blocks are then released and the peaks restart from the current values
// (torch.cuda.empty_cache + reset_peak_memory_stats).
int sgwam_cuda_memory_stats(int device, int reset_peak, int64_t* out, char* err,
                            size_t err_len) {
  try {
    auto* allocator = c10::getDeviceAllocator(c10::DeviceType::CUDA);
    auto index = static_cast<c10::DeviceIndex>(device);
    auto stats = allocator->getDeviceStats(index);
    const auto aggregate = static_cast<size_t>(c10::CachingAllocator::StatType::AGGREGATE);
    out[0] = stats.allocated_bytes[aggregate].current;
    out[1] = stats.allocated_bytes[aggregate].peak;
    out[2] = stats.reserved_bytes[aggregate].current;
    out[3] = stats.reserved_bytes[aggregate].peak;
    if (reset_peak) {
      allocator->emptyCache();
      allocator->resetPeakStats(index);
    }
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

// `self` in page-locked memory of the accelerator's host allocator, and whether it is: the
// overloads without a device (tch passes one, which torch 2.11 warns about on every call).
int sgwam_pin_memory(at::Tensor* self, at::Tensor** out, char* err, size_t err_len) {
  try {
    *out = new at::Tensor(self->pin_memory());
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

int sgwam_is_pinned(at::Tensor* self, int* out, char* err, size_t err_len) {
  try {
    *out = self->is_pinned() ? 1 : 0;
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

// Sets c10's CUDA sync-debug mode (0 off, 1 warn, 2 error) and, from warn on, counts the
// sync warnings raised on the calling thread (c10's warning handler is per thread).
int sgwam_cuda_sync_debug(int mode, char* err, size_t err_len) {
  auto* state = static_cast<int*>(dlsym(RTLD_DEFAULT, kSyncDebugState));
  if (state == nullptr) {
    if (err_len > 0)
      std::snprintf(err, err_len, "libc10_cuda is not loaded (no %s): a CPU-only libtorch",
                    kSyncDebugState);
    return 1;
  }
  *state = mode;
  auto& counter = sync_counter();
  if (mode != 0 && c10::WarningUtils::get_warning_handler() != &counter) {
    counter.previous = c10::WarningUtils::get_warning_handler();
    c10::WarningUtils::set_warning_handler(&counter);
  }
  return 0;
}

// The sync warnings counted since the last call.
int64_t sgwam_cuda_syncs_take() { return sync_counter().count.exchange(0); }

// Limits ATen's operators on the calling thread to `threads` threads and returns how many they
// had (0 where libtorch runs without OpenMP). OpenMP's team size is a setting of each thread,
// which ATen takes from the process-wide count at the thread's first operator; asking for it
// here runs that set-up first, so it does not undo the limit later.
int sgwam_intra_op_threads_here(int threads) {
  const int before = at::get_num_threads();
  auto set = reinterpret_cast<void (*)(int)>(dlsym(RTLD_DEFAULT, "omp_set_num_threads"));
  if (set == nullptr) return 0;
  set(threads);
  return before;
}

}  // extern "C"
