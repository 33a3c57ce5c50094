// The gated delta rule over one chunk (a whole sequence of at most 256 tokens, zero initial
// state) as one autograd function with a backward of its own, instead of the ~40 ATen
// operators and their autograd nodes the composed form in qwen3_5/delta_rule.rs records.
//
// Per head (n), with c the cumulative log-decay, Γ_ij = exp(c_i - c_j) for j <= i:
//   P   = (q kᵀ) ⊙ Γ, lower triangle with the diagonal
//   K_Γ = (k kᵀ) ⊙ Γ, strictly lower
//   A   = diag(β) K_Γ,  T = (I + A)⁻¹ (unit lower)
//   U   = T (β ⊙ v),    o = P U
// Backward, from dO:
//   dU = Pᵀ dO,  dP = dO Uᵀ (lower),  d(βv) = Tᵀ dU,  dA = -d(βv) Uᵀ (strictly lower)
//   G_q = dP ⊙ Γ,  G_k = dA ⊙ β_i Γ,  E = dP ⊙ P + dA ⊙ A
//   dq = G_q k,  dk = G_qᵀ q + (G_k + G_kᵀ) k,  dv = β ⊙ d(βv)
//   dβ = rowsum(dA ⊙ K_Γ) + rowsum(d(βv) ⊙ v),  dc = rowsum(E) - colsum(E)
//
// The matrix products are ATen's (cuBLAS on a GPU). The two elementwise-and-triangular steps
// are kernels of our own on CUDA: `build` (P, K_Γ, and T by forward substitution in shared
// memory, one block a head) and `grads` (G_q, G_k, the row and column sums). They are
// compiled at run time by NVRTC for the device's architecture, the first time each device
// uses them. On the CPU the same two steps are written with ATen operators, which is what
// the tests compare with the composed form; a GPU where the kernels cannot be compiled runs
// those too, with a warning.
//
// Tensors cross as `at::Tensor*`, errors as a message in `err` with a nonzero return, as in
// aten_ext.cpp.

#include <ATen/ATen.h>
#include <torch/csrc/autograd/custom_function.h>

#include <cstdio>
#include <exception>
#include <limits>
#include <tuple>

#ifdef SGWAM_CUDA
#include <c10/core/DeviceGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda.h>
#include <nvrtc.h>
#include <dlfcn.h>

#include <map>
#include <mutex>
#include <set>
#include <string>
#endif

namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

// The lower triangle with the diagonal, and Γ_ij = exp(c_i - c_j) on it (zero above).
std::tuple<at::Tensor, at::Tensor> decays(const at::Tensor& cum) {
  const auto size = cum.size(-1);
  auto lower = at::ones({size, size}, cum.options().dtype(at::kBool)).tril();
  auto gamma = (cum.unsqueeze(-1) - cum.unsqueeze(-2))
                   .masked_fill(lower.logical_not(), -std::numeric_limits<double>::infinity())
                   .exp();
  return {lower, gamma};
}

// P, K_Γ and T from the products, the cumulative decay and β, in ATen operators (the CPU's
// form, and a GPU's where the kernels cannot be compiled).
std::tuple<at::Tensor, at::Tensor, at::Tensor> build_aten(const at::Tensor& skk,
                                                         const at::Tensor& sqk,
                                                         const at::Tensor& cum,
                                                         const at::Tensor& beta) {
  const auto size = cum.size(-1);
  const auto gamma = std::get<1>(decays(cum));
  auto p = sqk * gamma;
  auto kg = (skk * gamma).tril(-1);
  auto eye = at::eye(size, cum.options()).expand_as(kg);
  // The unit-triangular solve reads only A's strictly lower part.
  auto t = at::linalg_solve_triangular(kg * beta.unsqueeze(-1), eye, /*upper=*/false,
                                       /*left=*/true, /*unitriangular=*/true);
  return {p, kg, t};
}

// G_q, G_k, rowsum(dA ⊙ K_Γ) and dc from the two raw products dO Uᵀ and d(βv) Uᵀ, in ATen
// operators.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> grads_aten(
    const at::Tensor& dp_raw, const at::Tensor& da_raw, const at::Tensor& p,
    const at::Tensor& kg, const at::Tensor& cum, const at::Tensor& beta) {
  auto [lower, gamma] = decays(cum);
  auto dp = dp_raw.masked_fill(lower.logical_not(), 0.0);
  auto da = (-da_raw).tril(-1);
  auto b = beta.unsqueeze(-1);
  auto gq = dp * gamma;
  auto gk = da * b * gamma;
  auto e = dp * p + da * b * kg;
  auto dbeta = (da * kg).sum(-1);
  auto dc = e.sum(-1) - e.sum(-2);
  return {gq, gk, dbeta, dc};
}

#ifdef SGWAM_CUDA

// One element a thread of `build`'s elementwise parts; one column a thread in the
// substitution. T's strictly lower part lives packed in shared memory (row i at i(i-1)/2),
// so 256 tokens need 130 KB, and each row's A in a buffer beside it.
constexpr const char* kKernels = R"CUDA(
extern "C" __global__ void sgwam_delta_rule_build(
    const float* __restrict__ skk, const float* __restrict__ sqk,
    const float* __restrict__ cum, const float* __restrict__ beta,
    float* __restrict__ p, float* __restrict__ kg, float* __restrict__ t, int C) {
  extern __shared__ float smem[];
  float* tri = smem;
  float* arow = smem + C * (C - 1) / 2;
  const size_t base = (size_t)blockIdx.x * C * C;
  const float* c = cum + (size_t)blockIdx.x * C;
  const float* b = beta + (size_t)blockIdx.x * C;
  for (int idx = threadIdx.x; idx < C * C; idx += blockDim.x) {
    const int i = idx / C, j = idx - i * C;
    const float g = j <= i ? expf(c[i] - c[j]) : 0.f;
    p[base + idx] = j <= i ? sqk[base + idx] * g : 0.f;
    kg[base + idx] = j < i ? skk[base + idx] * g : 0.f;
  }
  // T_ij = -A_ij - sum_{j<m<i} A_im T_mj, row after row.
  for (int i = 1; i < C; ++i) {
    const float bi = b[i], ci = c[i];
    for (int j = threadIdx.x; j < i; j += blockDim.x)
      arow[j] = bi * skk[base + (size_t)i * C + j] * expf(ci - c[j]);
    __syncthreads();
    for (int j = threadIdx.x; j < i; j += blockDim.x) {
      float even = -arow[j], odd = 0.f;
      int m = j + 1;
      int at = (j + 1) * j / 2 + j;  // tri[m][j]
      for (; m + 1 < i; m += 2) {
        even -= arow[m] * tri[at];
        odd -= arow[m + 1] * tri[at + m];
        at += 2 * m + 1;
      }
      if (m < i) even -= arow[m] * tri[at];
      tri[i * (i - 1) / 2 + j] = even + odd;
    }
    __syncthreads();
  }
  for (int idx = threadIdx.x; idx < C * C; idx += blockDim.x) {
    const int i = idx / C, j = idx - i * C;
    t[base + idx] = j < i ? tri[i * (i - 1) / 2 + j] : (i == j ? 1.f : 0.f);
  }
}

// A warp a row: row sums by shuffles, column sums by shared-memory atomics.
extern "C" __global__ void sgwam_delta_rule_grads(
    const float* __restrict__ dp_raw, const float* __restrict__ da_raw,
    const float* __restrict__ p, const float* __restrict__ kg,
    const float* __restrict__ cum, const float* __restrict__ beta,
    float* __restrict__ gq, float* __restrict__ gk, float* __restrict__ dbeta,
    float* __restrict__ dc, int C) {
  extern __shared__ float colsum[];
  const size_t base = (size_t)blockIdx.x * C * C;
  const float* c = cum + (size_t)blockIdx.x * C;
  const float* b = beta + (size_t)blockIdx.x * C;
  float* dc_n = dc + (size_t)blockIdx.x * C;
  for (int j = threadIdx.x; j < C; j += blockDim.x) colsum[j] = 0.f;
  __syncthreads();
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32, warps = blockDim.x / 32;
  for (int i = warp; i < C; i += warps) {
    const float ci = c[i], bi = b[i];
    float row_e = 0.f, row_b = 0.f;
    for (int j = lane; j < C; j += 32) {
      const size_t idx = base + (size_t)i * C + j;
      float q_grad = 0.f, k_grad = 0.f;
      if (j <= i) {
        const float g = expf(ci - c[j]);
        const float dp = dp_raw[idx];
        q_grad = dp * g;
        float e = dp * p[idx];
        if (j < i) {
          const float da = -da_raw[idx];
          const float k = kg[idx];
          k_grad = da * bi * g;
          row_b += da * k;
          e += da * bi * k;
        }
        row_e += e;
        atomicAdd(&colsum[j], e);
      }
      gq[idx] = q_grad;
      gk[idx] = k_grad;
    }
    for (int offset = 16; offset > 0; offset >>= 1) {
      row_e += __shfl_xor_sync(0xffffffffu, row_e, offset);
      row_b += __shfl_xor_sync(0xffffffffu, row_b, offset);
    }
    if (lane == 0) {
      dc_n[i] = row_e;
      dbeta[(size_t)blockIdx.x * C + i] = row_b;
    }
  }
  __syncthreads();
  for (int j = threadIdx.x; j < C; j += blockDim.x) dc_n[j] -= colsum[j];
}
)CUDA";

// NVRTC and the driver API, opened at run time, and nothing of the CUDA runtime called here
// (as in cuda_graph.cpp: c10's device-generic guard and libc10_cuda's streams): the binary
// then needs no CUDA library by name. The GPU machine's NVRTC sits in the torch wheel, which
// libcaffe2_nvrtc (beside libtorch) finds by its rpath; libcuda in the driver's folder.
struct Api {
  decltype(&nvrtcCreateProgram) create;
  decltype(&nvrtcCompileProgram) compile;
  decltype(&nvrtcGetProgramLogSize) log_size;
  decltype(&nvrtcGetProgramLog) log;
  decltype(&nvrtcGetCUBINSize) cubin_size;
  decltype(&nvrtcGetCUBIN) cubin;
  decltype(&nvrtcDestroyProgram) destroy;
  decltype(&cuCtxGetCurrent) ctx_get_current;
  decltype(&cuCtxSetCurrent) ctx_set_current;
  decltype(&cuDevicePrimaryCtxRetain) primary_ctx_retain;
  decltype(&cuDeviceGet) device_get;
  decltype(&cuDeviceGetAttribute) device_attribute;
  decltype(&cuModuleLoadData) module_load;
  decltype(&cuModuleGetFunction) module_function;
  decltype(&cuFuncSetAttribute) func_set_attribute;
  decltype(&cuLaunchKernel) launch;
  decltype(&cuGetErrorString) error_string;
};

void* open_nvrtc() {
  if (void* handle = dlopen("libnvrtc.so.13", RTLD_NOW | RTLD_LOCAL)) return handle;
  if (dlopen("libcaffe2_nvrtc.so", RTLD_NOW | RTLD_LOCAL) != nullptr) {
    if (void* handle = dlopen("libnvrtc.so.13", RTLD_NOW | RTLD_NOLOAD)) return handle;
  }
  return nullptr;
}

template <typename F>
void bind(void* library, const char* name, F& slot) {
  void* symbol = dlsym(library, name);
  TORCH_CHECK(symbol != nullptr, "delta rule kernels: ", name, " not found: ", dlerror());
  slot = reinterpret_cast<F>(symbol);
}

const Api& api() {
  static const Api loaded = [] {
    Api a{};
    void* nvrtc = open_nvrtc();
    TORCH_CHECK(nvrtc != nullptr, "delta rule kernels: NVRTC (libnvrtc.so.13) not found");
    void* driver = dlopen("libcuda.so.1", RTLD_NOW | RTLD_LOCAL);
    TORCH_CHECK(driver != nullptr, "delta rule kernels: libcuda.so.1 not found: ", dlerror());
    bind(nvrtc, "nvrtcCreateProgram", a.create);
    bind(nvrtc, "nvrtcCompileProgram", a.compile);
    bind(nvrtc, "nvrtcGetProgramLogSize", a.log_size);
    bind(nvrtc, "nvrtcGetProgramLog", a.log);
    bind(nvrtc, "nvrtcGetCUBINSize", a.cubin_size);
    bind(nvrtc, "nvrtcGetCUBIN", a.cubin);
    bind(nvrtc, "nvrtcDestroyProgram", a.destroy);
    bind(driver, "cuCtxGetCurrent", a.ctx_get_current);
    bind(driver, "cuCtxSetCurrent", a.ctx_set_current);
    bind(driver, "cuDevicePrimaryCtxRetain", a.primary_ctx_retain);
    bind(driver, "cuDeviceGet", a.device_get);
    bind(driver, "cuDeviceGetAttribute", a.device_attribute);
    bind(driver, "cuModuleLoadData", a.module_load);
    bind(driver, "cuModuleGetFunction", a.module_function);
    bind(driver, "cuFuncSetAttribute", a.func_set_attribute);
    bind(driver, "cuLaunchKernel", a.launch);
    bind(driver, "cuGetErrorString", a.error_string);
    return a;
  }();
  return loaded;
}

void check(CUresult status, const char* what) {
  if (status == CUDA_SUCCESS) return;
  const char* message = nullptr;
  api().error_string(status, &message);
  TORCH_CHECK(false, "delta rule kernels: ", what, ": ", message ? message : "unknown error");
}

struct Kernels {
  CUfunction build;
  CUfunction grads;
  // The most dynamic shared memory a block of `build` may take on this device.
  size_t shared_limit;
};

// The kernels of `device`, compiled for its architecture on first use. The primary context
// is the one libtorch's runtime calls use, so the module belongs to the tensors' context.
const Kernels& kernels(c10::DeviceIndex device) {
  static std::mutex mutex;
  static std::map<c10::DeviceIndex, Kernels> compiled;
  std::lock_guard<std::mutex> lock(mutex);
  if (auto found = compiled.find(device); found != compiled.end()) return found->second;
  const Api& a = api();
  CUdevice handle;
  check(a.device_get(&handle, device), "cuDeviceGet");
  CUcontext context = nullptr;
  check(a.ctx_get_current(&context), "cuCtxGetCurrent");
  if (context == nullptr) {
    check(a.primary_ctx_retain(&context, handle), "cuDevicePrimaryCtxRetain");
    check(a.ctx_set_current(context), "cuCtxSetCurrent");
  }
  int major = 0, minor = 0;
  check(a.device_attribute(&major, CU_DEVICE_ATTRIBUTE_COMPUTE_CAPABILITY_MAJOR, handle),
        "compute capability");
  check(a.device_attribute(&minor, CU_DEVICE_ATTRIBUTE_COMPUTE_CAPABILITY_MINOR, handle),
        "compute capability");
  nvrtcProgram program;
  TORCH_CHECK(a.create(&program, kKernels, "delta_rule.cu", 0, nullptr, nullptr) == NVRTC_SUCCESS,
              "delta rule kernels: nvrtcCreateProgram failed");
  const std::string arch = "--gpu-architecture=sm_" + std::to_string(major * 10 + minor);
  const char* options[] = {arch.c_str()};
  const nvrtcResult compiled_ok = a.compile(program, 1, options);
  if (compiled_ok != NVRTC_SUCCESS) {
    size_t size = 0;
    a.log_size(program, &size);
    std::string log(size, '\0');
    a.log(program, log.data());
    a.destroy(&program);
    TORCH_CHECK(false, "delta rule kernels: NVRTC failed for ", arch, ":\n", log);
  }
  size_t size = 0;
  a.cubin_size(program, &size);
  std::string cubin(size, '\0');
  a.cubin(program, cubin.data());
  a.destroy(&program);
  CUmodule module;
  check(a.module_load(&module, cubin.data()), "cuModuleLoadData");
  Kernels k{};
  check(a.module_function(&k.build, module, "sgwam_delta_rule_build"), "build kernel");
  check(a.module_function(&k.grads, module, "sgwam_delta_rule_grads"), "grads kernel");
  // `build` keeps T's lower triangle in shared memory: past the default 48 KB from 111 tokens.
  int optin = 0;
  check(a.device_attribute(&optin, CU_DEVICE_ATTRIBUTE_MAX_SHARED_MEMORY_PER_BLOCK_OPTIN, handle),
        "shared memory limit");
  check(a.func_set_attribute(k.build, CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES, optin),
        "shared memory opt-in");
  k.shared_limit = static_cast<size_t>(optin);
  return compiled.emplace(device, k).first->second;
}

// The kernels of `device`, or null where they cannot be compiled or loaded there (no NVRTC,
// an old driver): the ATen forms run instead, and the reason is warned about once.
const Kernels* kernels_or_null(c10::DeviceIndex device) {
  static std::mutex mutex;
  static std::set<c10::DeviceIndex> failed;
  {
    std::lock_guard<std::mutex> lock(mutex);
    if (failed.count(device) != 0) return nullptr;
  }
  try {
    return &kernels(device);
  } catch (const std::exception& e) {
    std::lock_guard<std::mutex> lock(mutex);
    failed.insert(device);
    TORCH_WARN("the one-chunk delta rule runs its ATen form on CUDA device ", int(device), ": ",
               e.what());
    return nullptr;
  }
}

constexpr unsigned kThreads = 256;

// Shared memory a block of `build` takes for `size` tokens: T's packed strictly lower
// triangle and a row of A.
size_t build_shared_bytes(int64_t size) {
  return sizeof(float) * (size_t(size) * (size - 1) / 2 + size);
}

void launch(CUfunction function, const at::Tensor& like, size_t shared, void** args) {
  const auto stream = c10::cuda::getCurrentCUDAStream(like.device().index()).stream();
  const auto blocks = static_cast<unsigned>(like.size(0));
  check(api().launch(function, blocks, 1, 1, kThreads, 1, 1, static_cast<unsigned>(shared),
                     reinterpret_cast<CUstream>(stream), args, nullptr),
        "cuLaunchKernel");
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> build_cuda(const Kernels& k, const at::Tensor& skk,
                                                          const at::Tensor& sqk,
                                                          const at::Tensor& cum,
                                                          const at::Tensor& beta) {
  auto p = at::empty_like(skk), kg = at::empty_like(skk), t = at::empty_like(skk);
  int size = static_cast<int>(cum.size(-1));
  const float *skk_p = skk.data_ptr<float>(), *sqk_p = sqk.data_ptr<float>(),
              *cum_p = cum.data_ptr<float>(), *beta_p = beta.data_ptr<float>();
  float *p_p = p.data_ptr<float>(), *kg_p = kg.data_ptr<float>(), *t_p = t.data_ptr<float>();
  void* args[] = {&skk_p, &sqk_p, &cum_p, &beta_p, &p_p, &kg_p, &t_p, &size};
  const size_t shared = build_shared_bytes(size);
  TORCH_CHECK(shared <= k.shared_limit, "the one-chunk delta rule of ", size, " tokens needs ",
              shared, " bytes of shared memory a block; this device allows ", k.shared_limit);
  launch(k.build, skk, shared, args);
  return {p, kg, t};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> grads_cuda(
    const Kernels& k, const at::Tensor& dp_raw, const at::Tensor& da_raw, const at::Tensor& p,
    const at::Tensor& kg, const at::Tensor& cum, const at::Tensor& beta) {
  auto gq = at::empty_like(p), gk = at::empty_like(p);
  auto dbeta = at::empty_like(cum), dc = at::empty_like(cum);
  int size = static_cast<int>(cum.size(-1));
  const float *dp_p = dp_raw.data_ptr<float>(), *da_p = da_raw.data_ptr<float>(),
              *p_p = p.data_ptr<float>(), *kg_p = kg.data_ptr<float>(),
              *cum_p = cum.data_ptr<float>(), *beta_p = beta.data_ptr<float>();
  float *gq_p = gq.data_ptr<float>(), *gk_p = gk.data_ptr<float>(),
        *dbeta_p = dbeta.data_ptr<float>(), *dc_p = dc.data_ptr<float>();
  void* args[] = {&dp_p, &da_p, &p_p, &kg_p, &cum_p, &beta_p, &gq_p, &gk_p, &dbeta_p, &dc_p,
                  &size};
  launch(k.grads, p, sizeof(float) * size, args);
  return {gq, gk, dbeta, dc};
}

#endif  // SGWAM_CUDA

std::tuple<at::Tensor, at::Tensor, at::Tensor> build(const at::Tensor& skk, const at::Tensor& sqk,
                                                     const at::Tensor& cum,
                                                     const at::Tensor& beta) {
#ifdef SGWAM_CUDA
  if (skk.is_cuda()) {
    c10::DeviceGuard guard(skk.device());
    const Kernels* k = kernels_or_null(skk.device().index());
    // `build` keeps T in shared memory: past what a block of this device holds (130 KB at
    // 256 tokens), the ATen form runs.
    if (k != nullptr && build_shared_bytes(cum.size(-1)) <= k->shared_limit) {
      return build_cuda(*k, skk, sqk, cum, beta);
    }
  }
#endif
  return build_aten(skk, sqk, cum, beta);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> grads(
    const at::Tensor& dp_raw, const at::Tensor& da_raw, const at::Tensor& p,
    const at::Tensor& kg, const at::Tensor& cum, const at::Tensor& beta) {
#ifdef SGWAM_CUDA
  if (p.is_cuda()) {
    c10::DeviceGuard guard(p.device());
    if (const Kernels* k = kernels_or_null(p.device().index())) {
      return grads_cuda(*k, dp_raw, da_raw, p, kg, cum, beta);
    }
  }
#endif
  return grads_aten(dp_raw, da_raw, p, kg, cum, beta);
}

struct SingleChunkDeltaRule : torch::autograd::Function<SingleChunkDeltaRule> {
  // q, k [N, C, d_k]; v [N, C, d_v]; cum, beta [N, C]; fp32. Returns o [N, C, d_v].
  static at::Tensor forward(AutogradContext* ctx, at::Tensor q, at::Tensor k, at::Tensor v,
                            at::Tensor cum, at::Tensor beta) {
    q = q.contiguous();
    k = k.contiguous();
    v = v.contiguous();
    cum = cum.contiguous();
    beta = beta.contiguous();
    auto k_t = k.transpose(1, 2);
    auto [p, kg, t] = build(at::bmm(k, k_t).contiguous(), at::bmm(q, k_t).contiguous(), cum, beta);
    auto u = at::bmm(t, v * beta.unsqueeze(-1));
    ctx->save_for_backward({q, k, v, cum, beta, p, kg, t, u});
    return at::bmm(p, u);
  }

  static variable_list backward(AutogradContext* ctx, variable_list grad_outputs) {
    const auto saved = ctx->get_saved_variables();
    const auto &q = saved[0], &k = saved[1], &v = saved[2], &cum = saved[3], &beta = saved[4];
    const auto &p = saved[5], &kg = saved[6], &t = saved[7], &u = saved[8];
    auto d_o = grad_outputs[0].contiguous();
    auto u_t = u.transpose(1, 2);
    auto du = at::bmm(p.transpose(1, 2), d_o);
    auto dvb = at::bmm(t.transpose(1, 2), du);
    auto [gq, gk, dbeta_a, dc] = grads(at::bmm(d_o, u_t).contiguous(),
                                       at::bmm(dvb, u_t).contiguous(), p, kg, cum, beta);
    auto dq = at::bmm(gq, k);
    auto dk = at::bmm(gq.transpose(1, 2), q) + at::bmm(gk, k) + at::bmm(gk.transpose(1, 2), k);
    auto dv = dvb * beta.unsqueeze(-1);
    auto dbeta = dbeta_a + (dvb * v).sum(-1);
    return {dq, dk, dv, dc, dbeta};
  }
};

int report(const std::exception& e, char* err, size_t err_len) {
  if (err_len > 0) std::snprintf(err, err_len, "%s", e.what());
  return 1;
}

}  // namespace

extern "C" {

// The one-chunk gated delta rule of `q`, `k` [N, C, d_k], `v` [N, C, d_v] and the cumulative
// log-decay `cum` and `beta` [N, C] (fp32, the same device), recorded for autograd.
int sgwam_delta_rule_single_chunk(const at::Tensor* q, const at::Tensor* k, const at::Tensor* v,
                                  const at::Tensor* cum, const at::Tensor* beta, at::Tensor** out,
                                  char* err, size_t err_len) {
  try {
    for (const at::Tensor* x : {q, k, v, cum, beta}) {
      TORCH_CHECK(x->scalar_type() == at::kFloat, "the one-chunk delta rule takes float32, not ",
                  x->scalar_type());
      TORCH_CHECK(x->device() == q->device(), "the one-chunk delta rule's inputs are on ",
                  q->device(), " and ", x->device());
    }
    TORCH_CHECK(q->dim() == 3 && k->sizes() == q->sizes() && v->dim() == 3 &&
                    v->size(0) == q->size(0) && v->size(1) == q->size(1) &&
                    cum->sizes() == q->sizes().slice(0, 2) && beta->sizes() == cum->sizes(),
                "the one-chunk delta rule takes q, k [N, C, d_k], v [N, C, d_v], cum and beta "
                "[N, C]");
    TORCH_CHECK(q->size(1) <= 256, "the one-chunk delta rule covers at most 256 tokens, not ",
                q->size(1));
    *out = new at::Tensor(SingleChunkDeltaRule::apply(*q, *k, *v, *cum, *beta));
    return 0;
  } catch (const std::exception& e) {
    return report(e, err, err_len);
  }
}

}  // extern "C"
