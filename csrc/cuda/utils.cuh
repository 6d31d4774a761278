// Small CUDA helpers shared by the kernels: error checks, the device guard and current stream of
// the stable ABI, device attributes (cached, no host sync) and launch configuration. Kept lean on
// includes so each .cu compiles fast and without cuBLAS headers.
#pragma once

#include <cuda_runtime.h>
#include <torch/csrc/inductor/aoti_torch/c/shim.h>
#include <torch/csrc/stable/accelerator.h>

#include <cstdint>
#include <stdexcept>
#include <string>

#include "common/stable.h"

// A CUDA runtime call that must succeed (a std::runtime_error naming the call otherwise).
#define FDR_CUDA_CHECK(expr)                                                                             \
  do {                                                                                                   \
    const cudaError_t fdr_err_ = (expr);                                                                 \
    if (fdr_err_ != cudaSuccess) [[unlikely]]                                                            \
      throw std::runtime_error(::fourdrvo::str_cat("CUDA error: ", cudaGetErrorString(fdr_err_), " (", #expr, \
                                                   ") at ", __FILE__, ":", __LINE__));                   \
  } while (0)

// After a kernel launch: a bad launch configuration surfaces here, not at a later sync.
#define FDR_CUDA_KERNEL_LAUNCH_CHECK() FDR_CUDA_CHECK(cudaGetLastError())

namespace fourdrvo {
namespace cuda {

// Makes t's device current for the scope (what c10::cuda::CUDAGuard did), so kernels launch there
// and cudaDeviceGetAttribute / allocations refer to it.
class DeviceGuard {
 public:
  explicit DeviceGuard(const Tensor& t) : guard_(t.get_device_index()) {}

 private:
  torch::stable::accelerator::DeviceGuard guard_;
};

// torch's current CUDA stream on t's device (c10::cuda::getCurrentCUDAStream under the guard): the
// kernels launch there so they order with torch's own work and CUDA graph capture.
inline cudaStream_t current_stream(const Tensor& t) {
  void* stream = nullptr;
  STABLE_TORCH_ERROR_CODE_CHECK(aoti_torch_get_current_cuda_stream(t.get_device_index(), &stream));
  return static_cast<cudaStream_t>(stream);
}

// Cached per-device attribute lookup. cudaDeviceGetAttribute does not synchronise; the cache avoids
// even its small cost on the hot path of radar-sized launches.
inline int device_attribute(cudaDeviceAttr attr, int device) {
  constexpr int kMaxDevices = 64;
  constexpr int kAttrs = 3;
  static int cache[kMaxDevices][kAttrs] = {};
  int slot = attr == cudaDevAttrMultiProcessorCount ? 0 : attr == cudaDevAttrComputeCapabilityMajor ? 1 : 2;
  if (device < 0 || device >= kMaxDevices) {
    int v = 0;
    FDR_CUDA_CHECK(cudaDeviceGetAttribute(&v, attr, device));
    return v;
  }
  int& c = cache[device][slot];
  if (c == 0) FDR_CUDA_CHECK(cudaDeviceGetAttribute(&c, attr, device));
  return c;
}

inline int sm_count(int device) { return device_attribute(cudaDevAttrMultiProcessorCount, device); }
inline int cc_major(int device) { return device_attribute(cudaDevAttrComputeCapabilityMajor, device); }

inline int pow2_at_least(int64_t x, int lo, int hi) {
  int p = lo;
  while (p < x && p < hi) p <<= 1;
  return p;
}

template <typename T>
__host__ __device__ inline T ceil_div(T a, T b) {
  return (a + b - 1) / b;
}

}  // namespace cuda
}  // namespace fourdrvo
