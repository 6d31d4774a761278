// The device entries of cost_volume_preact and its backward (cpu/cost_volume.cpp, cuda/cost_volume.cu),
// for cost_volume_first_layer.cpp, which runs them on its projections. Called directly rather than
// through the dispatcher: an error raised below a stable-ABI dispatcher call reaches the caller only
// as "API call failed", without its type and message.
#pragma once

#include <tuple>

#include "common/stable.h"

namespace fourdrvo {

// The gradients of cost_volume_preact's backward: feat1, feat2, xyz1, xyz2, geo_weight, bias.
using CostVolumeGrads = std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor>;

// The backward's accumulation-dtype gradients in the inputs' dtype `st`, as both devices return them.
inline CostVolumeGrads cost_volume_grads_as(ScalarType st, const Tensor& gf1, const Tensor& gf2, const Tensor& gx1,
                                            const Tensor& gx2, const Tensor& gw, const Tensor& gb) {
  return {to_dtype(gf1, st), to_dtype(gf2, st), to_dtype(gx1, st), to_dtype(gx2, st), to_dtype(gw, st),
          to_dtype(gb, st)};
}

Tensor cost_volume_preact_cpu(const Tensor& feat1, const Tensor& feat2, const Tensor& xyz1, const Tensor& xyz2,
                              const Tensor& idx, const Tensor& geo_weight, const Tensor& bias);
CostVolumeGrads cost_volume_preact_backward_cpu(
    const Tensor& grad, const Tensor& feat1, const Tensor& feat2, const Tensor& xyz1, const Tensor& xyz2,
    const Tensor& idx, const Tensor& geo_weight, bool deterministic);

#ifdef FOURDRVO_WITH_CUDA
namespace cuda {
Tensor cost_volume_preact_cuda(const Tensor& feat1, const Tensor& feat2, const Tensor& xyz1, const Tensor& xyz2,
                               const Tensor& idx, const Tensor& geo_weight, const Tensor& bias);
CostVolumeGrads cost_volume_preact_backward_cuda(
    const Tensor& grad, const Tensor& feat1, const Tensor& feat2, const Tensor& xyz1, const Tensor& xyz2,
    const Tensor& idx, const Tensor& geo_weight, bool deterministic);
}  // namespace cuda
#endif

}  // namespace fourdrvo
