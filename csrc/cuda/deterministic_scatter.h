// Deterministic scatter-add for backward passes under torch.use_deterministic_algorithms(True).
#pragma once

#include <ATen/core/Tensor.h>

namespace fourdrvo {
namespace cuda {

// out[r, :] = sum over i with dest[i] == r of src[i, :], summed in ascending i (a fixed order, so the
// result is bitwise reproducible). dest: int64 [R]; entries outside [0, num_rows) are skipped.
// src: float32/float64 [R, C] (contiguous). Returns [num_rows, C] of src's dtype. Built from a stable
// sort of dest plus one segmented-sum kernel: no atomics, no host synchronisation.
at::Tensor deterministic_scatter_add(const at::Tensor& dest, const at::Tensor& src, int64_t num_rows);

}  // namespace cuda
}  // namespace fourdrvo
