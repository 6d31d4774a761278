// Argument checks of furthest_point_sample, shared by the CPU and CUDA entry points.
#pragma once

#include "common/checks.h"

namespace fourdrvo {

inline void check_fps_args(const Tensor& points, int64_t k, const std::optional<Tensor>& lengths,
                           const std::optional<Tensor>& start_idx) {
  check_dim(points, 3, "points", "[B, N, D]");
  check_float(points, "points");
  check_point_dim(points, "points");
  check_positive(k, "k");
  check_fits_int32(points.size(1), "points: N");
  check_k_output(k, {points.size(0), k});
  check_lengths(lengths, "lengths", points.size(0), points.size(1), points);
  if (start_idx.has_value()) {
    const Tensor& s = *start_idx;
    check_index(s, "start_idx");
    FDR_CHECK_VALUE(s.dim() == 1 && s.size(0) == points.size(0), "start_idx: expected shape [",
                      points.size(0), "], got ", describe(s));
    check_same_device(points, "points", s, "start_idx");
  }
}

}  // namespace fourdrvo
