// Calls of cost_volume_preact and its backward through the dispatcher, for C++ code that sits above
// the device kernels: the autograd of cost_volume_preact (cost_volume_autograd.cpp) and the
// cost_volume_first_layer op (cost_volume_first_layer.cpp). The typed handles are looked up once.
#pragma once

#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>

#include <tuple>

namespace fourdrvo {

inline at::Tensor cv_preact_op(const at::Tensor& f1, const at::Tensor& f2, const at::Tensor& x1, const at::Tensor& x2,
                               const at::Tensor& idx, const at::Tensor& w, const at::Tensor& b) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("fourdrvo::cost_volume_preact", "")
                       .typed<at::Tensor(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                         const at::Tensor&, const at::Tensor&, const at::Tensor&)>();
  return op.call(f1, f2, x1, x2, idx, w, b);
}

inline std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> cv_preact_backward_op(
    const at::Tensor& g, const at::Tensor& f1, const at::Tensor& f2, const at::Tensor& x1, const at::Tensor& x2,
    const at::Tensor& idx, const at::Tensor& w, bool deterministic) {
  static auto op =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("fourdrvo::_cost_volume_preact_backward", "")
          .typed<std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>(
              const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
              const at::Tensor&, const at::Tensor&, bool)>();
  return op.call(g, f1, f2, x1, x2, idx, w, deterministic);
}

}  // namespace fourdrvo
