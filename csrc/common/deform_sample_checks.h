// Argument checks of deform_sample and its backward, shared by the CPU and CUDA entry points (the
// same messages as fourdrvo_ops/_validate.py deform_args). Shapes only: the values of
// spatial_shapes / level_start_index are checked on the CPU path alone (reading them from a CUDA
// tensor would synchronise the host); the CUDA kernels stay memory-safe on inconsistent values
// (common/bilinear.h).
#pragma once

#include "common/checks.h"

namespace fourdrvo {

inline void check_deform_args(const Tensor& value, const Tensor& shapes, const Tensor& starts,
                              const Tensor& loc, const Tensor& weight) {
  check_dim(value, 4, "value", "[B, S, H, D]");
  check_float(value, "value");
  check_dim(shapes, 2, "spatial_shapes", "[L, 2]");
  check_index(shapes, "spatial_shapes");
  check_dim(starts, 1, "level_start_index", "[L]");
  check_index(starts, "level_start_index");
  check_dim(loc, 6, "loc", "[B, Q, H, L, P, 2]");
  check_float(loc, "loc");
  check_dim(weight, 5, "weight", "[B, Q, H, L, P]");
  check_float(weight, "weight");
  check_same_device(value, "value", shapes, "spatial_shapes");
  check_same_device(value, "value", starts, "level_start_index");
  check_same_device(value, "value", loc, "loc");
  check_same_device(value, "value", weight, "weight");
  check_same_dtype(value, "value", loc, "loc");
  check_same_dtype(value, "value", weight, "weight");
  const int64_t B = value.size(0), H = value.size(2), L = shapes.size(0);
  FDR_CHECK_VALUE(shapes.size(1) == 2, "spatial_shapes: expected shape [L, 2] (H, W per level), got ",
                    describe(shapes));
  FDR_CHECK_VALUE(starts.size(0) == L, "level_start_index: expected shape [", L, "] (one start per level), got ",
                    describe(starts));
  FDR_CHECK_VALUE(loc.size(0) == B && loc.size(2) == H && loc.size(3) == L && loc.size(5) == 2,
                    "loc: expected shape [B=", B, ", Q, H=", H, ", L=", L, ", P, 2], got ", describe(loc));
  const int64_t Q = loc.size(1), P = loc.size(4);
  FDR_CHECK_VALUE(weight.size(0) == B && weight.size(1) == Q && weight.size(2) == H && weight.size(3) == L &&
                        weight.size(4) == P,
                    "weight: expected shape [", B, ", ", Q, ", ", H, ", ", L, ", ", P, "], got ", describe(weight));
  // Pixel indices are int32 inside the kernels; offsets that include the batch are int64.
  check_fits_int32(value.size(1), "value: S");
}

inline void check_deform_backward_args(const Tensor& grad_out, const Tensor& value, const Tensor& shapes,
                                       const Tensor& starts, const Tensor& loc, const Tensor& weight) {
  check_deform_args(value, shapes, starts, loc, weight);
  check_same_device(value, "value", grad_out, "grad_out");
  check_float(grad_out, "grad_out");
  const int64_t B = value.size(0), H = value.size(2), D = value.size(3), Q = loc.size(1);
  FDR_CHECK_VALUE(grad_out.dim() == 3 && grad_out.size(0) == B && grad_out.size(1) == Q &&
                        grad_out.size(2) == H * D,
                    "grad_out: expected shape [", B, ", ", Q, ", ", H * D, "] (the output's), got ",
                        describe(grad_out));
}

// CPU only: the levels must tile value's S axis in order (the CUDA path does not look, see above).
inline void check_deform_levels_cpu(const Tensor& shapes_in, const Tensor& starts_in, int64_t S) {
  const Tensor shapes = contig(shapes_in);
  const Tensor starts = contig(starts_in);
  const int64_t L = shapes.size(0);
  const int64_t* sp = shapes.const_data_ptr<int64_t>();
  const int64_t* st = starts.const_data_ptr<int64_t>();
  int64_t total = 0;
  for (int64_t l = 0; l < L; ++l) {
    const int64_t h = sp[2 * l], w = sp[2 * l + 1];
    FDR_CHECK_VALUE(h >= 1 && w >= 1 && h <= S && w <= S, "spatial_shapes: every level needs 1 <= H, W <= S=", S,
                      ", level ", l, " is (", h, ", ", w, ")");
    total += h * w;  // h, w <= S < 2^31 and total <= S before the add: no overflow
    FDR_CHECK_VALUE(total <= S, "spatial_shapes: the levels hold more pixels than value has (S=", S, ")");
  }
  FDR_CHECK_VALUE(total == S, "spatial_shapes: levels hold ", total, " pixels in total but value has S=", S);
  int64_t expect = 0;
  for (int64_t l = 0; l < L; ++l) {
    FDR_CHECK_VALUE(st[l] == expect, "level_start_index: entry ", l, " must be ", expect,
                      " (the cumulative size of the levels before it), got ", st[l]);
    expect += sp[2 * l] * sp[2 * l + 1];
  }
}

}  // namespace fourdrvo
