// Small CUDA helpers shared by the kernels: device attributes (cached, no host sync) and launch
// configuration. Kept lean on includes so each .cu compiles fast and without cuBLAS headers.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda_runtime.h>

#include <cstdint>

namespace fourdrvo {
namespace cuda {

// Cached per-device attribute lookup. cudaDeviceGetAttribute does not synchronise; the cache avoids
// even its small cost on the hot path of radar-sized launches.
inline int device_attribute(cudaDeviceAttr attr, int device) {
  constexpr int kMaxDevices = 64;
  constexpr int kAttrs = 3;
  static int cache[kMaxDevices][kAttrs] = {};
  int slot = attr == cudaDevAttrMultiProcessorCount ? 0 : attr == cudaDevAttrComputeCapabilityMajor ? 1 : 2;
  if (device < 0 || device >= kMaxDevices) {
    int v = 0;
    C10_CUDA_CHECK(cudaDeviceGetAttribute(&v, attr, device));
    return v;
  }
  int& c = cache[device][slot];
  if (c == 0) C10_CUDA_CHECK(cudaDeviceGetAttribute(&c, attr, device));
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
