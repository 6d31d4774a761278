// cost_volume_first_layer: the whole first layer of a cost MLP, from raw per-point features.
//
// Contract (fourdrvo_ops.cost_volume_first_layer has the user-facing docstring):
//   feat1 [B, N, C1], feat2 [B, M, C2], xyz1 [B, N, 3], xyz2 [B, M, 3], idx int64 [B, N, K],
//   weight1 [P, C1], weight2 [P, C2], geo_weight [C, 10], bias [C] with P <= C
//   -> out [B, N, K, C] = cost_volume_preact(pad(feat1 @ weight1.T), pad(feat2 @ weight2.T),
//                                            xyz1, xyz2, idx, geo_weight, bias)
//   where pad appends C - P zero channels. With P = C and [weight1 | weight2 | geo_weight] the weight
//   of a Linear(C1 + C2 + 10, C), this is Linear(concat(f1_i, f2_k, geo(p_i, q_k))); P < C is the
//   PWCLO-Net layer whose last C - P channels see only the geometric code (4DRVO-Net's score MLP).
//
// Why one op for what is two matmuls and cost_volume_preact: at radar scale (B=8, N=256, K=16) the
// layer is a few microseconds of GPU work and the Python composition (weight split, two F.linear,
// the op) is bound by host time, the backward above all: ~12 autograd nodes (views, transposes,
// mm, the split's cat) where this is one C++ node that runs the preact backward and four matmuls.
// The kernels are the existing ones (at::matmul and cost_volume_preact's CPU / CUDA kernels), so
// the same implementation serves both devices; it is registered for the CPU and CUDA keys and
// torch.compile sees the op through its fake kernel (fourdrvo_ops/cost_volume.py).
#include <ATen/ATen.h>
#include <ATen/Context.h>
#include <c10/core/impl/LocalDispatchKeySet.h>
#include <torch/autograd.h>
#include <torch/library.h>

#include "common/checks.h"
#include "common/cost_volume_dispatch.h"

#include <utility>

namespace fourdrvo {
namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

void check_first_layer_args(const at::Tensor& f1, const at::Tensor& f2, const at::Tensor& w1, const at::Tensor& w2,
                            const at::Tensor& geo_weight) {
  check_dim(f1, 3, "feat1", "[B, N, C1]");
  check_dim(f2, 3, "feat2", "[B, M, C2]");
  check_dim(w1, 2, "weight1", "[P, C1]");
  check_dim(w2, 2, "weight2", "[P, C2]");
  check_dim(geo_weight, 2, "geo_weight", "[C, 10]");
  check_float(f1, "feat1");
  check_float(f2, "feat2");
  check_float(w1, "weight1");
  check_float(w2, "weight2");
  check_same_device(f1, "feat1", f2, "feat2");
  check_same_device(f1, "feat1", w1, "weight1");
  check_same_device(f1, "feat1", w2, "weight2");
  check_same_dtype(f1, "feat1", f2, "feat2");
  check_same_dtype(f1, "feat1", w1, "weight1");
  check_same_dtype(f1, "feat1", w2, "weight2");
  TORCH_CHECK_VALUE(f2.size(0) == f1.size(0), "feat2: expected batch size ", f1.size(0), " (that of feat1), got ",
                    describe(f2));
  TORCH_CHECK_VALUE(w1.size(1) == f1.size(2), "weight1: expected shape [P, C1=", f1.size(2), "], got ", describe(w1));
  TORCH_CHECK_VALUE(w2.size(1) == f2.size(2), "weight2: expected shape [P, C2=", f2.size(2), "], got ", describe(w2));
  TORCH_CHECK_VALUE(w2.size(0) == w1.size(0), "weight2: expected P = ", w1.size(0), " rows (those of weight1), got ",
                    describe(w2));
  TORCH_CHECK_VALUE(w1.size(0) <= geo_weight.size(0), "weight1: P = ", w1.size(0),
                    " projected channels exceed the C = ", geo_weight.size(0), " output channels of geo_weight ",
                    describe(geo_weight));
}

// Per-point projections, zero-padded from P to C channels: [B, n, C] contiguous. Autocast off: the
// op computes in its inputs' dtype (one dtype throughout, like cost_volume_preact), and inside an
// autocast region a nested at::matmul would otherwise return bfloat16 / float16.
at::Tensor project(const at::Tensor& f, const at::Tensor& w, int64_t C) {
  c10::impl::ExcludeDispatchKeyGuard no_autocast(c10::autocast_dispatch_keyset);
  at::Tensor p = at::matmul(f, w.t());
  if (w.size(0) < C) p = at::constant_pad_nd(p, {0, C - w.size(0)});
  return p.contiguous();
}

// Both projections, after the argument checks (the preact op checks the rest).
std::pair<at::Tensor, at::Tensor> checked_projections(const at::Tensor& f1, const at::Tensor& f2,
                                                      const at::Tensor& w1, const at::Tensor& w2,
                                                      const at::Tensor& geo_weight) {
  check_first_layer_args(f1, f2, w1, w2, geo_weight);
  const int64_t C = geo_weight.size(0);
  return {project(f1, w1, C), project(f2, w2, C)};
}

// The device kernel (CPU and CUDA): below autograd, so the pieces record nothing.
at::Tensor first_layer_kernel(const at::Tensor& f1, const at::Tensor& f2, const at::Tensor& x1, const at::Tensor& x2,
                              const at::Tensor& idx, const at::Tensor& w1, const at::Tensor& w2,
                              const at::Tensor& geo_weight, const at::Tensor& bias) {
  const auto [p1, p2] = checked_projections(f1, f2, w1, w2, geo_weight);
  return cv_preact_op(p1, p2, x1, x2, idx, geo_weight, bias);
}

// grad of f @ w.T (w [P, Cin]) from g [B, n, P]: (g @ w, g_rows.T @ f_rows).
at::Tensor grad_input(const at::Tensor& g, const at::Tensor& w) {
  c10::impl::ExcludeDispatchKeyGuard no_autocast(c10::autocast_dispatch_keyset);
  return at::matmul(g, w);
}
at::Tensor grad_weight(const at::Tensor& g, const at::Tensor& f) {
  c10::impl::ExcludeDispatchKeyGuard no_autocast(c10::autocast_dispatch_keyset);
  // flatten, not reshape(-1, C): it also takes the empty P = 0 or B*n = 0 cases
  return at::mm(g.flatten(0, -2).t(), f.flatten(0, -2));
}

class FirstLayerFn : public torch::autograd::Function<FirstLayerFn> {
 public:
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& f1, const at::Tensor& f2, const at::Tensor& x1,
                            const at::Tensor& x2, const at::Tensor& idx, const at::Tensor& w1, const at::Tensor& w2,
                            const at::Tensor& geo_weight, const at::Tensor& bias) {
    at::AutoDispatchBelowADInplaceOrView guard;
    // The projections are saved (B*n*C each, small next to the [B, N, K, C] output): the preact
    // backward takes them for their shapes and dtype.
    const auto [p1, p2] = checked_projections(f1, f2, w1, w2, geo_weight);
    at::Tensor out = cv_preact_op(p1, p2, x1, x2, idx, geo_weight, bias);
    ctx->save_for_backward({f1, f2, x1, x2, idx, w1, w2, geo_weight, p1, p2});
    return out;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    bool any = false;
    for (int i : {0, 1, 2, 3, 5, 6, 7, 8}) any = any || ctx->needs_input_grad(i);
    if (!any) return variable_list(9);
    const auto s = ctx->get_saved_variables();
    const at::Tensor &f1 = s[0], &f2 = s[1], &w1 = s[5], &w2 = s[6];
    auto r = cv_preact_backward_op(grads[0], s[8], s[9], s[2], s[3], s[4], s[7],
                                at::globalContext().deterministicAlgorithms());
    const int64_t P = w1.size(0);
    at::Tensor gp1 = std::get<0>(r), gp2 = std::get<1>(r);
    if (P < gp1.size(-1)) {
      gp1 = gp1.narrow(-1, 0, P);
      gp2 = gp2.narrow(-1, 0, P);
    }
    variable_list out(9);
    if (ctx->needs_input_grad(0)) out[0] = grad_input(gp1, w1);
    if (ctx->needs_input_grad(1)) out[1] = grad_input(gp2, w2);
    if (ctx->needs_input_grad(2)) out[2] = std::get<2>(r);
    if (ctx->needs_input_grad(3)) out[3] = std::get<3>(r);
    if (ctx->needs_input_grad(5)) out[5] = grad_weight(gp1, f1);
    if (ctx->needs_input_grad(6)) out[6] = grad_weight(gp2, f2);
    if (ctx->needs_input_grad(7)) out[7] = std::get<4>(r);
    if (ctx->needs_input_grad(8)) out[8] = std::get<5>(r);
    return out;
  }
};

at::Tensor first_layer_autograd(const at::Tensor& f1, const at::Tensor& f2, const at::Tensor& x1,
                                const at::Tensor& x2, const at::Tensor& idx, const at::Tensor& w1,
                                const at::Tensor& w2, const at::Tensor& geo_weight, const at::Tensor& bias) {
  return FirstLayerFn::apply(f1, f2, x1, x2, idx, w1, w2, geo_weight, bias);
}

}  // namespace

TORCH_LIBRARY_IMPL(fourdrvo, CPU, m) { m.impl("cost_volume_first_layer", &first_layer_kernel); }
TORCH_LIBRARY_IMPL(fourdrvo, CUDA, m) { m.impl("cost_volume_first_layer", &first_layer_kernel); }
TORCH_LIBRARY_IMPL(fourdrvo, Autograd, m) { m.impl("cost_volume_first_layer", &first_layer_autograd); }

}  // namespace fourdrvo
