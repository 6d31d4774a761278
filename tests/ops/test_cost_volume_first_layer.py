"""cost_volume_first_layer (projections + cost_volume_preact as one op): parity with the reference
(values and gradients, P = C and P < C, dtypes, strided weights), the Linear(concat) identity through
cost_volume_linear, gradcheck, opcheck, compile, deterministic mode, CUDA == CPU, CUDA graphs, bad input."""
import pytest
import torch
from torch import nn

import fourdrvo_ops
from fourdrvo_ops import reference as R

from conftest import CUDA, DEVICES
from op_suite import DifferentiableOpSuite, grads_wrt, neighbour_inputs

cvfl = fourdrvo_ops.cost_volume_first_layer

TOL = {torch.float64: dict(atol=1e-10, rtol=1e-10), torch.float32: dict(atol=5e-5, rtol=5e-5),
       torch.float16: dict(atol=6e-2, rtol=3e-2), torch.bfloat16: dict(atol=4e-1, rtol=6e-2)}
KEYS = ["feat1", "feat2", "xyz1", "xyz2", "idx", "weight1", "weight2", "geo_weight", "bias"]
FLOAT_KEYS = [k for k in KEYS if k != "idx"]


def inputs(B=2, N=9, M=13, K=5, C1=6, C2=7, P=5, C=8, device="cpu", dtype=torch.float32, seed=0, pad=True):
    return neighbour_inputs(B, N, M, K, device, dtype, seed, pad, feat1=((B, N, C1), 1.0), feat2=((B, M, C2), 1.0),
                            xyz1=((B, N, 3), 2.0), xyz2=((B, M, 3), 2.0), weight1=((P, C1), 0.4),
                            weight2=((P, C2), 0.4), geo_weight=((C, 10), 0.3), bias=((C,), 1.0))


def call(fn, a):
    return fn(*[a[k] for k in KEYS])


def grads_of(fn, a, w):
    return grads_wrt(lambda x: call(fn, x), a, FLOAT_KEYS, w)


def _ref_float64(*args):
    """The reference in float64, cast back: the op's own rounding is then the only difference."""
    wide = [a.double() if isinstance(a, torch.Tensor) and a.is_floating_point() else a for a in args]
    return R.cost_volume_first_layer(*wide).to(args[0].dtype)


def _bad(**change):
    return lambda: tuple(dict(inputs(), **change)[k] for k in KEYS)


_BAD_ERRORS = (ValueError, TypeError, RuntimeError)


class TestCostVolumeFirstLayer(DifferentiableOpSuite):
    """The shared op checks (tests/ops/op_suite.py) with first-layer inputs, P = C and P < C."""

    op = torch.ops.fourdrvo.cost_volume_first_layer.default
    fn = staticmethod(cvfl)
    ref = staticmethod(_ref_float64)
    PC = ["P8C8", "P5C8"]
    CASES = {"test_matches_reference": PC, "test_gradients_match_reference": PC,
             "test_cuda_equals_cpu": ["P64C64", "P64C128"]}
    CUDA_DTYPES = [torch.float32, torch.float64, torch.bfloat16]
    GRADCHECK_TOL = dict(eps=1e-6, atol=1e-6)
    BAD_INPUTS = {
        "weight1_c1_mismatch": (_bad(weight1=torch.zeros(5, 4)), _BAD_ERRORS, "weight1"),
        "weight2_p_mismatch": (_bad(weight2=torch.zeros(4, 7)), _BAD_ERRORS, "weight2"),
        "p_above_c": (_bad(weight1=torch.zeros(9, 6), weight2=torch.zeros(9, 7)), _BAD_ERRORS, "weight1"),
        "weight1_dtype": (_bad(weight1=torch.zeros(5, 6, dtype=torch.float64)), _BAD_ERRORS, "weight1"),
        "feat2_batch": (_bad(feat2=torch.zeros(3, 13, 7)), _BAD_ERRORS, "feat2"),
        "feat1_dim": (_bad(feat1=torch.zeros(2, 9)), _BAD_ERRORS, "feat1"),
        "xyz1_points": (_bad(xyz1=torch.zeros(2, 8, 3)), _BAD_ERRORS, "xyz1"),
        "idx_not_an_index": (_bad(idx=torch.zeros(2, 9, 5)), _BAD_ERRORS, "idx"),
        "bias_channels": (_bad(bias=torch.zeros(7)), _BAD_ERRORS, "bias"),
    }

    @staticmethod
    def _pc(case):
        p, c = case[1:].split("C")
        return int(p), int(c)

    def tol(self, dtype):
        return TOL[dtype]

    grad_tol = tol

    def reference_inputs(self, device, dtype, case):
        P, C = self._pc(case)
        return tuple(inputs(device=device, dtype=dtype, P=P, C=C)[k] for k in KEYS)

    def check_output(self, out, args, case):
        assert out.dtype == args[0].dtype and out.shape == (2, 9, 5, self._pc(case)[1])

    def grad_inputs(self, device, dtype, case):
        P, C = self._pc(case)
        a = inputs(device=device, dtype=dtype, P=P, C=C)
        return tuple(a[k] for k in KEYS), tuple(i for i, k in enumerate(KEYS) if k in FLOAT_KEYS)

    def gradcheck_case(self, device, case):
        a = inputs(B=2, N=4, M=6, K=3, C1=3, C2=4, P=3, C=5, device=device, dtype=torch.float64, seed=7)
        leaves = [a[k].detach().clone().requires_grad_() for k in FLOAT_KEYS]
        idx = a["idx"]

        def f(f1, f2, x1, x2, w1, w2, wg, b):
            return cvfl(f1, f2, x1, x2, idx, w1, w2, wg, b)

        return f, tuple(leaves)

    def backward_case(self, device):
        a = inputs(B=2, N=40, M=30, K=8, device=device, seed=10)
        return tuple(a[k] for k in KEYS), tuple(i for i, k in enumerate(KEYS) if k in FLOAT_KEYS)

    def opcheck_inputs(self, device, requires_grad, case):
        a = inputs(B=2, N=4, M=6, K=3, device=device, seed=8)
        return [tuple(a[k].requires_grad_(requires_grad) if k in FLOAT_KEYS else a[k] for k in KEYS)]

    def compile_case(self, device, case):
        def f(*args):
            return torch.relu(cvfl(*args)).sum(2)

        a = inputs(device=device, seed=9)
        return f, tuple(a[k].requires_grad_() if k in FLOAT_KEYS else a[k] for k in KEYS)

    def export_case(self):
        a = inputs(seed=15)
        return (lambda *args: cvfl(*args)), tuple(a[k] for k in KEYS)

    def cuda_tol(self, dtype):
        return TOL[dtype] if dtype != torch.float32 else dict(atol=2e-4, rtol=2e-4)

    def cuda_inputs(self, dtype, case):
        P, C = self._pc(case)
        a = inputs(B=3, N=50, M=60, K=16, C1=32, C2=48, P=P, C=C, dtype=dtype, seed=11)
        return tuple(a[k] for k in KEYS)

    def check_cuda(self, args, dtype, case):
        a = dict(zip(KEYS, args))
        w = torch.randn(3, 50, 16, self._pc(case)[1], generator=torch.Generator().manual_seed(3))
        _, g_c = grads_of(cvfl, a, w)
        _, g_g = grads_of(cvfl, {k: v.cuda() for k, v in a.items()}, w.cuda())
        for k in FLOAT_KEYS:
            torch.testing.assert_close(g_g[k].cpu(), g_c[k], **self.cuda_tol(dtype),
                                       msg=lambda m, k=k: f"grad {k}: {m}")


@pytest.mark.parametrize("device", DEVICES)
def test_padded_channels_see_only_the_geometric_code(device):
    """P < C: channels [P, C) do not depend on the features."""
    a = inputs(device=device, dtype=torch.float64, P=3, C=8)
    b = dict(a, feat1=a["feat1"] * 5 + 1, feat2=a["feat2"] - 2)
    oa, ob = call(cvfl, a), call(cvfl, b)
    torch.testing.assert_close(oa[..., 3:], ob[..., 3:])
    assert not torch.allclose(oa[..., :3], ob[..., :3])


@pytest.mark.parametrize("device", DEVICES)
def test_cost_volume_linear_equals_linear_concat_with_split_weights(device):
    """cost_volume_linear passes column slices of the Linear weight (strided) to the op: the result
    and the gradients equal Linear(concat(f1_i, f2_k, geo))."""
    B, N, M, K, C1, C2, C = 2, 7, 11, 4, 5, 6, 8
    g = torch.Generator().manual_seed(6)
    d = torch.float64
    lin = nn.Linear(C1 + C2 + 10, C).to(d).to(device)
    x1 = torch.randn(B, N, 3, generator=g, dtype=d).to(device).requires_grad_()
    x2 = torch.randn(B, M, 3, generator=g, dtype=d).to(device).requires_grad_()
    f1 = torch.randn(B, N, C1, generator=g, dtype=d).to(device).requires_grad_()
    f2 = torch.randn(B, M, C2, generator=g, dtype=d).to(device).requires_grad_()
    idx = torch.randint(-1, M, (B, N, K), generator=g).to(device)
    w = torch.randn(B, N, K, C, generator=g, dtype=d).to(device)
    fused = fourdrvo_ops.cost_volume_linear(lin, f1, f2, x1, x2, idx)
    cat = torch.cat([f1[:, :, None].expand(-1, -1, K, -1), R.gather(f2, idx), R.geometric_code(x1, x2, idx)], -1)
    unfused = torch.where((idx >= 0)[..., None], lin(cat), torch.zeros((), dtype=d, device=device))
    torch.testing.assert_close(fused, unfused)
    params = [f1, f2, x1, x2, lin.weight, lin.bias]
    for name, x, y in zip(["f1", "f2", "x1", "x2", "weight", "bias"], torch.autograd.grad((fused * w).sum(), params),
                          torch.autograd.grad((unfused * w).sum(), params)):
        torch.testing.assert_close(x, y, msg=lambda m, name=name: f"grad {name}: {m}")


def test_cost_volume_linear_is_one_autograd_node():
    """The layer's backward is one node of the op plus the weight split's cat (the point of the op:
    the radar-scale layer is bound by host time)."""
    lin = nn.Linear(5 + 6 + 10, 8)
    f1, f2 = torch.randn(2, 7, 5, requires_grad=True), torch.randn(2, 9, 6, requires_grad=True)
    out = fourdrvo_ops.cost_volume_linear(lin, f1, f2, torch.randn(2, 7, 3), torch.randn(2, 9, 3),
                                          torch.randint(0, 9, (2, 7, 4)))
    node = out.grad_fn
    # one node: the op's own (fourdrvo_ops._call.register_autograd), not a composition of matmuls
    assert "fourdrvo_cost_volume_first_layer" in node.name(), node.name()
    nexts = {type(fn).__name__ for fn, _ in node.next_functions if fn is not None}
    assert nexts <= {"AccumulateGrad", "SplitWithSizesBackward0"}, nexts


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_cuda_graph_capture_and_replay():
    a = {k: v.cuda() for k, v in inputs(B=2, N=64, M=64, K=16, C1=16, C2=16, P=32, C=48, seed=12).items()}
    static = {k: v.clone() for k, v in a.items()}
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        call(cvfl, static)  # warm-up outside capture
    torch.cuda.current_stream().wait_stream(s)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = call(cvfl, static)
    new = inputs(B=2, N=64, M=64, K=16, C1=16, C2=16, P=32, C=48, seed=13)
    for k, v in new.items():
        static[k].copy_(v.cuda())
    graph.replay()
    torch.cuda.synchronize()
    torch.testing.assert_close(out, call(cvfl, static))


@pytest.mark.parametrize("device", DEVICES)
def test_autocast_does_not_change_the_dtype(device):
    """Inside a bfloat16 autocast region the op still computes in its inputs' dtype (the nested
    projections too), as cost_volume_preact does; so does the reference."""
    a = inputs(device=device, seed=14)
    plain = call(cvfl, a)
    with torch.autocast(device_type=device, dtype=torch.bfloat16):
        auto = call(cvfl, a)
        ref = call(R.cost_volume_first_layer, a)
    assert auto.dtype == ref.dtype == torch.float32
    torch.testing.assert_close(auto, plain)
    torch.testing.assert_close(ref, plain, **TOL[torch.float32])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kw", [dict(N=0, pad=False), dict(K=0), dict(P=0), dict(M=1), dict(B=0, pad=False)],
                         ids=["N0", "K0", "P0", "M1", "B0"])
def test_empty_and_degenerate_sizes(device, kw):
    """Empty point sets, no neighbours, no projected channels (P = 0: geometry only), one frame-2
    point: the right shapes, and the reference's values and gradients."""
    a = inputs(device=device, dtype=torch.float64, **kw)
    w = torch.rand(a["idx"].shape + (8,), dtype=torch.float64, device=device)
    out, g = grads_of(cvfl, a, w)
    assert out.shape == a["idx"].shape + (8,)
    for k in FLOAT_KEYS:
        assert g[k].shape == a[k].shape, k
    ref, gr = grads_of(R.cost_volume_first_layer, a, w)
    torch.testing.assert_close(out, ref)
    for k in FLOAT_KEYS:
        torch.testing.assert_close(g[k], gr[k], msg=lambda m, k=k: f"grad {k}: {m}")
