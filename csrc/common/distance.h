// Squared Euclidean distance with a fixed rounding sequence, shared by CPU and CUDA kernels.
//
// FPS and KNN promise that CPU and CUDA return the same indices bit for bit. That only holds if
// both sides compute the same float for every distance, so the sum is formed in coordinate order,
// ((d0*d0 + d1*d1) + d2*d2) + ..., with each multiply and add rounded separately: on the device
// __fmul_rn/__fadd_rn forbid nvcc's fused multiply-add contraction, on the host the CPU sources are
// compiled with -ffp-contract=off. The pure-PyTorch reference sums in the same order.
#pragma once

#include <cmath>
#include <cstdint>

#include "common/macros.h"

namespace fourdrvo {

FDR_HD float mul_rn(float a, float b) {
#if defined(__CUDA_ARCH__)
  return __fmul_rn(a, b);
#else
  return a * b;
#endif
}
FDR_HD double mul_rn(double a, double b) {
#if defined(__CUDA_ARCH__)
  return __dmul_rn(a, b);
#else
  return a * b;
#endif
}
FDR_HD float add_rn(float a, float b) {
#if defined(__CUDA_ARCH__)
  return __fadd_rn(a, b);
#else
  return a + b;
#endif
}
FDR_HD double add_rn(double a, double b) {
#if defined(__CUDA_ARCH__)
  return __dadd_rn(a, b);
#else
  return a + b;
#endif
}

// Both forms need D >= 1 (they start from coordinate 0): the op checks reject D = 0
// (check_point_dim in common/checks.h) before any kernel runs.
//
// d = |a - b|^2 over D coordinates (D a compile-time constant: the loop unrolls into registers).
template <int D, typename T>
FDR_HD T sqdist(const T* a, const T* b) {
  T d0 = a[0] - b[0];
  T acc = mul_rn(d0, d0);
#pragma unroll
  for (int j = 1; j < D; ++j) {
    T dj = a[j] - b[j];
    acc = add_rn(acc, mul_rn(dj, dj));
  }
  return acc;
}

// Same with a run-time D (generic kernels). Strided access so it reads SoA or AoS layouts.
template <typename T>
FDR_HD T sqdist_dyn(const T* a, int64_t sa, const T* b, int64_t sb, int D) {
  T d0 = a[0] - b[0];
  T acc = mul_rn(d0, d0);
  for (int j = 1; j < D; ++j) {
    T dj = a[j * sa] - b[j * sb];
    acc = add_rn(acc, mul_rn(dj, dj));
  }
  return acc;
}

template <typename T>
FDR_HD bool is_finite_val(T x) {
#if defined(__CUDA_ARCH__)
  return isfinite(x);
#else
  return std::isfinite(x);
#endif
}

}  // namespace fourdrvo
