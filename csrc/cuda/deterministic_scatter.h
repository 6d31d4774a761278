// Deterministic scatter-add for backward passes under torch.use_deterministic_algorithms(True), and
// the sort / segment pieces it is built from (deform_sample's backward uses them directly).
#pragma once

#include <utility>

#include "common/stable.h"

namespace fourdrvo {
namespace cuda {

// out[r, :] = sum over i with dest[i] == r of src[i, :], summed in ascending i (a fixed order, so the
// result is bitwise reproducible). dest: int64 [R]; entries outside [0, num_rows) are skipped.
// src: float32/float64 [R, C] (contiguous). Returns [num_rows, C] of src's dtype. Built from a stable
// sort of dest plus one segmented-sum kernel: no atomics, no host synchronisation.
Tensor deterministic_scatter_add(const Tensor& dest, const Tensor& src, int64_t num_rows);

// (sorted keys, permutation): a stable ascending sort of the 1-D int32 / int64 `keys` (aten::sort
// through the stable dispatcher); the permutation is int64 and contiguous.
std::pair<Tensor, Tensor> stable_sort(const Tensor& keys);

// bounds[r] = the first position of sorted_keys (ascending, int32 / int64, 1-D) holding a key >= r, for
// r in [0, num_rows]: segment r is [bounds[r], bounds[r + 1]). int64 [num_rows + 1], contiguous.
Tensor segment_bounds(const Tensor& sorted_keys, int64_t num_rows);

}  // namespace cuda
}  // namespace fourdrvo
