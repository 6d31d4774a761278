// Argument checks of gather and weighted_gather_sum (and their backward ops), shared by the CPU and
// CUDA entry points. Index values are checked only on the CPU (see check_index_range): on CUDA that
// would need a device synchronisation, so the kernels treat out-of-range indices as padding.
#pragma once

#include <limits>

#include "common/checks.h"

namespace fourdrvo {

inline void check_gather_args(const Tensor& features, const Tensor& idx) {
  check_dim(features, 3, "features", "[B, N, C]");
  check_float(features, "features");
  check_index(idx, "idx");
  FDR_CHECK_VALUE(idx.dim() >= 1, "idx: expected at least 1 dims, got ", describe(idx));
  FDR_CHECK_VALUE(idx.size(0) == features.size(0), "idx: batch size ", idx.size(0), " does not match features' ",
                    features.size(0));
  check_same_device(features, "features", idx, "idx");
}

inline void check_gather_backward_args(const Tensor& grad, const Tensor& idx, int64_t n) {
  check_index(idx, "idx");
  check_float(grad, "grad_out");
  check_same_device(grad, "grad_out", idx, "idx");
  FDR_CHECK_VALUE(idx.dim() >= 1, "idx: expected at least 1 dims, got ", describe(idx));
  FDR_CHECK_VALUE(grad.dim() == idx.dim() + 1 && same_sizes(grad.sizes().slice(0, idx.dim()), idx.sizes()),
                    "grad_out: expected shape idx.shape + [C], got ", describe(grad), " for idx ", describe(idx));
  FDR_CHECK_VALUE(n >= 0, "n: must be >= 0, got ", n);
}

inline void check_wgs_args(const Tensor& features, const Tensor& idx, const Tensor& weights) {
  check_dim(features, 3, "features", "[B, N, C]");
  check_float(features, "features");
  check_dim(idx, 3, "idx", "[B, M, K]");
  check_index(idx, "idx");
  check_float(weights, "weights");
  check_same_device(features, "features", idx, "idx");
  check_same_device(features, "features", weights, "weights");
  check_same_dtype(features, "features", weights, "weights");
  const int64_t B = idx.size(0), M = idx.size(1), K = idx.size(2), C = features.size(2);
  FDR_CHECK_VALUE(B == features.size(0), "idx: batch size ", B, " does not match features' ", features.size(0));
  const bool scalar_w = weights.dim() == 3 && weights.size(0) == B && weights.size(1) == M && weights.size(2) == K;
  const bool channel_w = weights.dim() == 4 && weights.size(0) == B && weights.size(1) == M &&
                         weights.size(2) == K && weights.size(3) == C;
  FDR_CHECK_VALUE(scalar_w || channel_w, "weights: expected shape [", B, ", ", M, ", ", K, "] or [", B, ", ", M,
                    ", ", K, ", ", C, "], got ", describe(weights));
}

inline void check_wgs_backward_args(const Tensor& grad, const Tensor& features, const Tensor& idx,
                                    const Tensor& weights) {
  check_wgs_args(features, idx, weights);
  check_same_device(features, "features", grad, "grad_out");
  check_same_dtype(features, "features", grad, "grad_out");
  FDR_CHECK_VALUE(grad.dim() == 3 && grad.size(0) == idx.size(0) && grad.size(1) == idx.size(1) &&
                        grad.size(2) == features.size(2),
                    "grad_out: expected shape [", idx.size(0), ", ", idx.size(1), ", ", features.size(2), "], got ",
                    describe(grad));
}

// CPU only: every index must lie in [-1, n). Raises IndexError naming idx, with the offending range.
inline void check_index_range(const int64_t* p, int64_t count, int64_t n) {
  int64_t lo = std::numeric_limits<int64_t>::max(), hi = std::numeric_limits<int64_t>::min();
  bool bad = false;
  for (int64_t i = 0; i < count; ++i) {
    const int64_t v = p[i];
    lo = v < lo ? v : lo;
    hi = v > hi ? v : hi;
  }
  bad = count > 0 && (lo < -1 || hi >= n);
  FDR_CHECK_INDEX(!bad, "idx: values must lie in [-1, ", n, ") (N = features.shape[1]), got min ", lo, ", max ",
                    hi);
}

}  // namespace fourdrvo
