// Argument checks and the geometric-code math of cost_volume_preact / softmax_aggregate, shared by
// the CPU and CUDA entry points (the math is __host__ __device__ so both sides round alike).
#pragma once

#include <cmath>

#include "common/checks.h"
#include "common/macros.h"

namespace fourdrvo {

// The 10-channel geometric code [p (3), q (3), q - p (3), |q - p| (1)] of one (point, neighbour)
// pair, and the factor d|q-p|/d(q-p) = 1/|q-p| that the backward needs (0 where the clamp at
// 1e-20 is active, like torch's clamp(min=1e-20) backward, so zero distance gives no NaN).
template <typename T>
struct GeoCode {
  T g[10];
  T inv_dist;  // 1/|q-p| where |q-p|^2 >= 1e-20, else 0
};

template <typename T>
FDR_HD T sqrt_hd(T x) {
#if defined(__CUDA_ARCH__)
  return sqrt(x);
#else
  return std::sqrt(x);
#endif
}

template <typename T>
FDR_HD GeoCode<T> geo_code(const T* p, const T* q) {
  GeoCode<T> r;
  const T d0 = q[0] - p[0], d1 = q[1] - p[1], d2 = q[2] - p[2];
  const T dd = d0 * d0 + d1 * d1 + d2 * d2;
  const T eps = T(1e-20);
  const T dist = sqrt_hd(dd >= eps ? dd : eps);
  r.g[0] = p[0];
  r.g[1] = p[1];
  r.g[2] = p[2];
  r.g[3] = q[0];
  r.g[4] = q[1];
  r.g[5] = q[2];
  r.g[6] = d0;
  r.g[7] = d1;
  r.g[8] = d2;
  r.g[9] = dist;
  r.inv_dist = dd >= eps ? T(1) / dist : T(0);
  return r;
}

// Chain rule from d(loss)/d(geo) (10 values) to the two points: geo depends on p through
// g[0..2] = p, g[6..8] = q - p, g[9] = |q - p|, and on q through g[3..5], g[6..8], g[9].
template <typename T>
FDR_HD void geo_code_backward(const T* ggeo, const GeoCode<T>& c, T* dp, T* dq) {
  const T t = ggeo[9] * c.inv_dist;
  for (int d = 0; d < 3; ++d) {
    const T radial = t * c.g[6 + d];
    dq[d] = ggeo[3 + d] + ggeo[6 + d] + radial;
    dp[d] = ggeo[d] - ggeo[6 + d] - radial;
  }
}

// The backward only needs d(loss)/d(geo) through 7 linear combinations (the chain rule above is
// linear in ggeo): P_d = ggeo[d] - ggeo[6+d], Q_d = ggeo[3+d] + ggeo[6+d] and ggeo[9]. Folding the
// geo weight of one channel the same way, w7 = fold(w10), gives P, Q, R = grad_row . w7 directly:
// 7 dot products per row instead of 10 (and 7 reductions across lanes on the GPU).
template <typename T>
FDR_HD void geo_weight_fold(const T* w10, T* w7) {
  for (int d = 0; d < 3; ++d) {
    w7[d] = w10[d] - w10[6 + d];
    w7[3 + d] = w10[3 + d] + w10[6 + d];
  }
  w7[6] = w10[9];
}

// geo_code_backward from the folded sums g7 = [P (3), Q (3), ggeo[9]].
template <typename T>
FDR_HD void geo_code_backward_folded(const T* g7, const GeoCode<T>& c, T* dp, T* dq) {
  const T t = g7[6] * c.inv_dist;
  for (int d = 0; d < 3; ++d) {
    const T radial = t * c.g[6 + d];
    dq[d] = g7[3 + d] + radial;
    dp[d] = g7[d] - radial;
  }
}

inline void check_cost_volume_args(const Tensor& feat1, const Tensor& feat2, const Tensor& xyz1,
                                   const Tensor& xyz2, const Tensor& idx, const Tensor& geo_weight,
                                   const Tensor* bias) {
  check_dim(feat1, 3, "feat1", "[B, N, C]");
  check_dim(feat2, 3, "feat2", "[B, M, C]");
  check_dim(xyz1, 3, "xyz1", "[B, N, 3]");
  check_dim(xyz2, 3, "xyz2", "[B, M, 3]");
  check_dim(idx, 3, "idx", "[B, N, K]");
  check_dim(geo_weight, 2, "geo_weight", "[C, 10]");
  check_float(feat1, "feat1");
  check_float(feat2, "feat2");
  check_float(xyz1, "xyz1");
  check_float(xyz2, "xyz2");
  check_float(geo_weight, "geo_weight");
  check_index(idx, "idx");
  check_same_device(feat1, "feat1", feat2, "feat2");
  check_same_device(feat1, "feat1", xyz1, "xyz1");
  check_same_device(feat1, "feat1", xyz2, "xyz2");
  check_same_device(feat1, "feat1", idx, "idx");
  check_same_device(feat1, "feat1", geo_weight, "geo_weight");
  check_same_dtype(feat1, "feat1", feat2, "feat2");
  check_same_dtype(feat1, "feat1", xyz1, "xyz1");
  check_same_dtype(feat1, "feat1", xyz2, "xyz2");
  check_same_dtype(feat1, "feat1", geo_weight, "geo_weight");
  const int64_t B = feat1.size(0), N = feat1.size(1), C = feat1.size(2), M = feat2.size(1);
  FDR_CHECK_VALUE(feat2.size(0) == B && feat2.size(2) == C, "feat2: expected shape [B=", B, ", M, C=", C,
                    "], got ", describe(feat2));
  FDR_CHECK_VALUE(xyz1.size(0) == B && xyz1.size(1) == N && xyz1.size(2) == 3, "xyz1: expected shape [", B,
                    ", ", N, ", 3], got ", describe(xyz1));
  FDR_CHECK_VALUE(xyz2.size(0) == B && xyz2.size(1) == M && xyz2.size(2) == 3, "xyz2: expected shape [", B,
                    ", ", M, ", 3], got ", describe(xyz2));
  FDR_CHECK_VALUE(idx.size(0) == B && idx.size(1) == N, "idx: expected shape [B=", B, ", N=", N, ", K], got ",
                    describe(idx));
  FDR_CHECK_VALUE(geo_weight.size(0) == C && geo_weight.size(1) == 10, "geo_weight: expected shape [", C,
                    ", 10] (Linear weight for the 10-channel geometric code), got ", describe(geo_weight));
  if (bias) {
    check_dim(*bias, 1, "bias", "[C]");
    check_float(*bias, "bias");
    check_same_device(feat1, "feat1", *bias, "bias");
    check_same_dtype(feat1, "feat1", *bias, "bias");
    FDR_CHECK_VALUE(bias->size(0) == C, "bias: expected shape [", C, "], got ", describe(*bias));
  }
  check_fits_int32(M, "feat2: M");
}

inline void check_cost_volume_backward_args(const Tensor& grad, const Tensor& feat1, const Tensor& feat2,
                                            const Tensor& xyz1, const Tensor& xyz2, const Tensor& idx,
                                            const Tensor& geo_weight) {
  check_cost_volume_args(feat1, feat2, xyz1, xyz2, idx, geo_weight, nullptr);
  check_float(grad, "grad_out");
  check_same_device(feat1, "feat1", grad, "grad_out");
  check_same_dtype(feat1, "feat1", grad, "grad_out");
  FDR_CHECK_VALUE(grad.dim() == 4 && grad.size(0) == idx.size(0) && grad.size(1) == idx.size(1) &&
                        grad.size(2) == idx.size(2) && grad.size(3) == feat1.size(2),
                    "grad_out: expected shape [B, N, K, C] = [", idx.size(0), ", ", idx.size(1), ", ", idx.size(2),
                    ", ", feat1.size(2), "], got ", describe(grad));
}

inline void check_softmax_aggregate_args(const Tensor& scores, const Tensor& values,
                                         const std::optional<Tensor>& idx) {
  check_dim(scores, 4, "scores", "[B, N, K, C]");
  check_dim(values, 4, "values", "[B, N, K, C]");
  check_float(scores, "scores");
  check_float(values, "values");
  check_same_device(scores, "scores", values, "values");
  check_same_dtype(scores, "scores", values, "values");
  FDR_CHECK_VALUE(same_sizes(scores.sizes(), values.sizes()), "values: expected the shape of scores ", describe(scores),
                    ", got ", describe(values));
  if (idx.has_value()) {
    check_dim(*idx, 3, "idx", "[B, N, K]");
    check_index(*idx, "idx");
    check_same_device(scores, "scores", *idx, "idx");
    FDR_CHECK_VALUE(idx->size(0) == scores.size(0) && idx->size(1) == scores.size(1) &&
                          idx->size(2) == scores.size(2),
                      "idx: expected shape [", scores.size(0), ", ", scores.size(1), ", ", scores.size(2), "], got ",
                      describe(*idx));
  }
}

}  // namespace fourdrvo
