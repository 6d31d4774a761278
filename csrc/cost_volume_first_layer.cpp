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
// mm, the split's cat) where this is one autograd node (registered in fourdrvo_ops/cost_volume.py)
// whose backward is one op, _cost_volume_first_layer_backward: the preact backward and four matmuls.
// The kernels are the existing ones (aten::matmul / aten::mm through the stable dispatcher, and
// cost_volume_preact's CPU / CUDA entries, common/cost_volume_kernels.h), so the same implementation
// serves both devices; it is registered for the CPU and CUDA keys and torch.compile sees the op through its
// fake kernel. Autocast: the op computes in its inputs' dtype; the Python side switches autocast off
// around it (an Autocast kernel), since a nested aten::matmul would otherwise return float16 / bfloat16.
#include "common/checks.h"
#include "common/cost_volume_kernels.h"

#include <tuple>

namespace fourdrvo {
namespace {

void check_first_layer_args(const Tensor& f1, const Tensor& f2, const Tensor& w1, const Tensor& w2,
                            const Tensor& geo_weight) {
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
  FDR_CHECK_VALUE(f2.size(0) == f1.size(0), "feat2: expected batch size ", f1.size(0), " (that of feat1), got ",
                  describe(f2));
  FDR_CHECK_VALUE(w1.size(1) == f1.size(2), "weight1: expected shape [P, C1=", f1.size(2), "], got ", describe(w1));
  FDR_CHECK_VALUE(w2.size(1) == f2.size(2), "weight2: expected shape [P, C2=", f2.size(2), "], got ", describe(w2));
  FDR_CHECK_VALUE(w2.size(0) == w1.size(0), "weight2: expected P = ", w1.size(0), " rows (those of weight1), got ",
                  describe(w2));
  FDR_CHECK_VALUE(w1.size(0) <= geo_weight.size(0), "weight1: P = ", w1.size(0),
                  " projected channels exceed the C = ", geo_weight.size(0), " output channels of geo_weight ",
                  describe(geo_weight));
}

Tensor transposed(const Tensor& w) { return torch::stable::transpose(w, 0, 1); }

Tensor preact(const Tensor& p1, const Tensor& p2, const Tensor& x1, const Tensor& x2, const Tensor& idx,
              const Tensor& geo_weight, const Tensor& bias) {
#ifdef FOURDRVO_WITH_CUDA
  if (p1.is_cuda()) return cuda::cost_volume_preact_cuda(p1, p2, x1, x2, idx, geo_weight, bias);
#endif
  return cost_volume_preact_cpu(p1, p2, x1, x2, idx, geo_weight, bias);
}

CostVolumeGrads preact_backward(
    const Tensor& g, const Tensor& p1, const Tensor& p2, const Tensor& x1, const Tensor& x2, const Tensor& idx,
    const Tensor& geo_weight, bool deterministic) {
#ifdef FOURDRVO_WITH_CUDA
  if (p1.is_cuda()) return cuda::cost_volume_preact_backward_cuda(g, p1, p2, x1, x2, idx, geo_weight, deterministic);
#endif
  return cost_volume_preact_backward_cpu(g, p1, p2, x1, x2, idx, geo_weight, deterministic);
}

// Per-point projection f @ w.T, zero-padded from P to C channels: [B, n, C] contiguous.
Tensor project(const Tensor& f, const Tensor& w, int64_t C) {
  Tensor p = torch::stable::matmul(f, transposed(w));
  if (w.size(0) < C) p = torch::stable::pad(p, {0, C - w.size(0)});
  return contig(p);
}

// The device kernel (CPU and CUDA): below autograd, so the pieces record nothing.
Tensor first_layer_kernel(Tensor f1, Tensor f2, Tensor x1, Tensor x2, Tensor idx, Tensor w1, Tensor w2,
                          Tensor geo_weight, Tensor bias) {
  check_first_layer_args(f1, f2, w1, w2, geo_weight);
  const int64_t C = geo_weight.size(0);
  return preact(project(f1, w1, C), project(f2, w2, C), x1, x2, idx, geo_weight, bias);
}

// grad of f @ w.T (w [P, Cin]) from g [B, n, P]: g_rows.T @ f_rows. flatten, not reshape(-1, C):
// it also takes the empty P = 0 or B*n = 0 cases.
Tensor grad_weight(const Tensor& g, const Tensor& f) {
  return call_op("aten::mm", "", transposed(torch::stable::flatten(g, 0, -2)), torch::stable::flatten(f, 0, -2));
}

// The backward of the layer: grads of (feat1, feat2, xyz1, xyz2, weight1, weight2, geo_weight, bias).
std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor> first_layer_backward_kernel(
    Tensor grad, Tensor f1, Tensor f2, Tensor x1, Tensor x2, Tensor idx, Tensor w1, Tensor w2, Tensor geo_weight,
    bool deterministic) {
  check_first_layer_args(f1, f2, w1, w2, geo_weight);
  const int64_t C = geo_weight.size(0), P = w1.size(0);
  // The preact backward reads its feat1 / feat2 arguments only for their shapes, dtype and device
  // (the op is linear in them), so uninitialised stand-ins of the projections' shapes serve.
  const Tensor p1 = empty({f1.size(0), f1.size(1), C}, options(f1));
  const Tensor p2 = empty({f2.size(0), f2.size(1), C}, options(f2));
  const auto [r0, r1, r2, r3, r4, r5] = preact_backward(grad, p1, p2, x1, x2, idx, geo_weight, deterministic);
  Tensor gp1 = r0, gp2 = r1;
  if (P < C) {
    gp1 = torch::stable::narrow(gp1, -1, 0, P);
    gp2 = torch::stable::narrow(gp2, -1, 0, P);
  }
  return {torch::stable::matmul(gp1, w1), torch::stable::matmul(gp2, w2), r2, r3, grad_weight(gp1, f1),
          grad_weight(gp2, f2), r4, r5};
}

}  // namespace

STABLE_TORCH_LIBRARY_IMPL(fourdrvo, CPU, m) {
  m.impl("cost_volume_first_layer", TORCH_BOX(&first_layer_kernel));
  m.impl("_cost_volume_first_layer_backward", TORCH_BOX(&first_layer_backward_kernel));
}
STABLE_TORCH_LIBRARY_IMPL(fourdrvo, CUDA, m) {
  m.impl("cost_volume_first_layer", TORCH_BOX(&first_layer_kernel));
  m.impl("_cost_volume_first_layer_backward", TORCH_BOX(&first_layer_backward_kernel));
}

}  // namespace fourdrvo
