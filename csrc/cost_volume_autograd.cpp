// Autograd of cost_volume_preact and softmax_aggregate in C++ (Autograd dispatch key).
//
// Why C++: at radar scale (B=8, N=256, K=16, C=64) a forward + backward of these ops is a few
// microseconds of GPU work, and the Python autograd path of torch.library.register_autograd (a
// generated autograd.Function, the Python setup_context / backward, a Python op call in the
// backward) cost more host time than the kernels. Here the forward redispatches below autograd
// and the backward calls the backward op directly through the dispatcher. The backward ops keep
// their Python autograd registration (fourdrvo_ops/cost_volume.py), which raises on double
// backward: under create_graph the backward below records them, so a second backward reaches it.
#include <ATen/Context.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/autograd.h>
#include <torch/library.h>

#include "common/cost_volume_dispatch.h"

#include <tuple>

namespace fourdrvo {
namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

at::Tensor softmax_aggregate_op(const at::Tensor& s, const at::Tensor& v, const c10::optional<at::Tensor>& idx) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("fourdrvo::softmax_aggregate", "")
                       .typed<at::Tensor(const at::Tensor&, const at::Tensor&, const c10::optional<at::Tensor>&)>();
  return op.call(s, v, idx);
}

std::tuple<at::Tensor, at::Tensor> softmax_aggregate_backward_op(const at::Tensor& g, const at::Tensor& s,
                                                                 const at::Tensor& v,
                                                                 const c10::optional<at::Tensor>& idx) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("fourdrvo::_softmax_aggregate_backward", "")
                       .typed<std::tuple<at::Tensor, at::Tensor>(const at::Tensor&, const at::Tensor&,
                                                                 const at::Tensor&, const c10::optional<at::Tensor>&)>();
  return op.call(g, s, v, idx);
}

class CostVolumePreactFn : public torch::autograd::Function<CostVolumePreactFn> {
 public:
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& f1, const at::Tensor& f2, const at::Tensor& x1,
                            const at::Tensor& x2, const at::Tensor& idx, const at::Tensor& w, const at::Tensor& b) {
    at::AutoDispatchBelowADInplaceOrView guard;
    at::Tensor out = cv_preact_op(f1, f2, x1, x2, idx, w, b);
    ctx->save_for_backward({f1, f2, x1, x2, idx, w});
    return out;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const bool any = ctx->needs_input_grad(0) || ctx->needs_input_grad(1) || ctx->needs_input_grad(2) ||
                     ctx->needs_input_grad(3) || ctx->needs_input_grad(5) || ctx->needs_input_grad(6);
    if (!any) return variable_list(7);
    auto r = cv_preact_backward_op(grads[0], saved[0], saved[1], saved[2], saved[3], saved[4], saved[5],
                                   at::globalContext().deterministicAlgorithms());
    auto keep = [&](int i, at::Tensor t) { return ctx->needs_input_grad(i) ? std::move(t) : at::Tensor(); };
    return {keep(0, std::get<0>(r)), keep(1, std::get<1>(r)), keep(2, std::get<2>(r)), keep(3, std::get<3>(r)),
            at::Tensor(),            keep(5, std::get<4>(r)), keep(6, std::get<5>(r))};
  }
};

class SoftmaxAggregateFn : public torch::autograd::Function<SoftmaxAggregateFn> {
 public:
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& s, const at::Tensor& v,
                            const c10::optional<at::Tensor>& idx) {
    at::AutoDispatchBelowADInplaceOrView guard;
    at::Tensor out = softmax_aggregate_op(s, v, idx);
    ctx->save_for_backward({s, v, idx.has_value() ? *idx : at::Tensor()});
    return out;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    if (!(ctx->needs_input_grad(0) || ctx->needs_input_grad(1))) return variable_list(3);
    const auto saved = ctx->get_saved_variables();
    const c10::optional<at::Tensor> idx = saved[2].defined() ? c10::optional<at::Tensor>(saved[2]) : c10::nullopt;
    auto r = softmax_aggregate_backward_op(grads[0], saved[0], saved[1], idx);
    return {ctx->needs_input_grad(0) ? std::get<0>(r) : at::Tensor(),
            ctx->needs_input_grad(1) ? std::get<1>(r) : at::Tensor(), at::Tensor()};
  }
};

at::Tensor cost_volume_preact_autograd(const at::Tensor& f1, const at::Tensor& f2, const at::Tensor& x1,
                                       const at::Tensor& x2, const at::Tensor& idx, const at::Tensor& w,
                                       const at::Tensor& b) {
  return CostVolumePreactFn::apply(f1, f2, x1, x2, idx, w, b);
}

at::Tensor softmax_aggregate_autograd(const at::Tensor& s, const at::Tensor& v, const c10::optional<at::Tensor>& idx) {
  return SoftmaxAggregateFn::apply(s, v, idx);
}

}  // namespace

TORCH_LIBRARY_IMPL(fourdrvo, Autograd, m) {
  m.impl("cost_volume_preact", &cost_volume_preact_autograd);
  m.impl("softmax_aggregate", &softmax_aggregate_autograd);
}

}  // namespace fourdrvo
