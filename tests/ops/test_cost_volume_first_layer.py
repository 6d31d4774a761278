"""cost_volume_first_layer (projections + cost_volume_preact as one op): parity with the reference
(values and gradients, P = C and P < C, dtypes, strided weights), the Linear(concat) identity through
cost_volume_linear, gradcheck, opcheck, compile, deterministic mode, CUDA == CPU, CUDA graphs, bad input."""
import pytest
import torch
from torch import nn

import fourdrvo_ops
from fourdrvo_ops import reference as R

from conftest import CUDA, DEVICES, FLOAT_DTYPES

cvfl = fourdrvo_ops.cost_volume_first_layer

TOL = {torch.float64: dict(atol=1e-10, rtol=1e-10), torch.float32: dict(atol=5e-5, rtol=5e-5),
       torch.float16: dict(atol=6e-2, rtol=3e-2), torch.bfloat16: dict(atol=4e-1, rtol=6e-2)}
KEYS = ["feat1", "feat2", "xyz1", "xyz2", "idx", "weight1", "weight2", "geo_weight", "bias"]
FLOAT_KEYS = [k for k in KEYS if k != "idx"]


def inputs(B=2, N=9, M=13, K=5, C1=6, C2=7, P=5, C=8, device="cpu", dtype=torch.float32, seed=0, pad=True):
    g = torch.Generator().manual_seed(seed)

    def r(*s, scale=1.0):
        return (torch.randn(*s, generator=g, dtype=torch.float64) * scale).to(dtype).to(device)

    idx = torch.randint(0, M, (B, N, K), generator=g)
    if pad:
        idx[torch.rand(B, N, K, generator=g) < 0.25] = -1
        idx[0, 1] = -1  # a point with no neighbour at all
    return dict(feat1=r(B, N, C1), feat2=r(B, M, C2), xyz1=r(B, N, 3, scale=2.0), xyz2=r(B, M, 3, scale=2.0),
                idx=idx.to(device), weight1=r(P, C1, scale=0.4), weight2=r(P, C2, scale=0.4),
                geo_weight=r(C, 10, scale=0.3), bias=r(C))


def call(fn, a):
    return fn(*[a[k] for k in KEYS])


def grads_of(fn, a, w):
    leaves = {k: a[k].detach().clone().requires_grad_() for k in FLOAT_KEYS}
    out = call(fn, {**a, **leaves})
    gs = torch.autograd.grad((out.float() * w).sum(), [leaves[k] for k in FLOAT_KEYS])
    return out.detach(), dict(zip(FLOAT_KEYS, gs))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("P,C", [(8, 8), (5, 8)])
def test_matches_reference_values_and_gradients(device, dtype, P, C):
    a = inputs(device=device, dtype=dtype, P=P, C=C)
    w = torch.randn(2, 9, 5, C, generator=torch.Generator().manual_seed(1)).to(device)
    out, g = grads_of(cvfl, a, w)
    # the reference in float64: the op's own rounding is then the only difference
    a64 = {k: (v.double() if v.is_floating_point() else v) for k, v in a.items()}
    ref, gr = grads_of(R.cost_volume_first_layer, a64, w.double())
    assert out.dtype == dtype and out.shape == (2, 9, 5, C)
    torch.testing.assert_close(out.double(), ref, **TOL[dtype])
    for k in FLOAT_KEYS:
        assert g[k].dtype == dtype and g[k].shape == a[k].shape, k
        torch.testing.assert_close(g[k].double(), gr[k], **TOL[dtype], msg=lambda m, k=k: f"grad {k}: {m}")
        assert g[k].abs().sum() > 0, f"grad {k} is all zero: the test would not see a wrong formula"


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
    assert "FirstLayerFn" in node.name(), node.name()
    nexts = {type(fn).__name__ for fn, _ in node.next_functions if fn is not None}
    assert nexts <= {"AccumulateGrad", "SplitWithSizesBackward0"}, nexts


@pytest.mark.parametrize("device", DEVICES)
def test_gradcheck_float64(device):
    a = inputs(B=2, N=4, M=6, K=3, C1=3, C2=4, P=3, C=5, device=device, dtype=torch.float64, seed=7)
    leaves = [a[k].detach().clone().requires_grad_() for k in FLOAT_KEYS]
    idx = a["idx"]

    def f(f1, f2, x1, x2, w1, w2, wg, b):
        return cvfl(f1, f2, x1, x2, idx, w1, w2, wg, b)

    assert torch.autograd.gradcheck(f, leaves, eps=1e-6, atol=1e-6)


def test_double_backward_raises():
    a = inputs(dtype=torch.float64)
    x1 = a["xyz1"].requires_grad_()
    out = call(cvfl, a)
    (g,) = torch.autograd.grad((out * out).sum(), x1, create_graph=True)
    with pytest.raises(RuntimeError, match="double backward"):
        g.sum().backward()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("requires_grad", [False, True])
def test_opcheck(device, requires_grad):
    a = inputs(B=2, N=4, M=6, K=3, device=device, seed=8)
    args = [a[k].requires_grad_(requires_grad) if k in FLOAT_KEYS else a[k] for k in KEYS]
    torch.library.opcheck(torch.ops.fourdrvo.cost_volume_first_layer.default, tuple(args))


@pytest.mark.parametrize("device", DEVICES)
def test_compile_fullgraph_equals_eager(device):
    a = inputs(device=device, seed=9)

    def f(*args):
        return torch.relu(cvfl(*args)).sum(2)

    cf = torch.compile(f, fullgraph=True, backend="aot_eager" if device == "cpu" else "inductor")
    args = [a[k] for k in KEYS]
    torch.testing.assert_close(cf(*args), f(*args))
    l1 = [t.detach().clone().requires_grad_() if t.is_floating_point() else t for t in args]
    l2 = [t.detach().clone().requires_grad_() if t.is_floating_point() else t for t in args]
    cf(*l1).sum().backward()
    f(*l2).sum().backward()
    for x, y in zip(l1, l2):
        if x.is_floating_point():
            torch.testing.assert_close(x.grad, y.grad)


@pytest.mark.parametrize("device", DEVICES)
def test_deterministic_mode_backward_is_bitwise_repeatable(device):
    a = inputs(B=2, N=40, M=30, K=8, device=device, seed=10)
    w = torch.randn(2, 40, 8, 8, generator=torch.Generator().manual_seed(2)).to(device)
    prev = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        _, g1 = grads_of(cvfl, a, w)
        _, g2 = grads_of(cvfl, a, w)
    finally:
        torch.use_deterministic_algorithms(prev)
    for k in FLOAT_KEYS:
        assert torch.equal(g1[k], g2[k]), k


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
@pytest.mark.parametrize("P,C", [(64, 64), (64, 128)])
def test_cuda_equals_cpu(dtype, P, C):
    a = inputs(B=3, N=50, M=60, K=16, C1=32, C2=48, P=P, C=C, dtype=dtype, seed=11)
    w = torch.randn(3, 50, 16, C, generator=torch.Generator().manual_seed(3))
    out_c, g_c = grads_of(cvfl, a, w)
    out_g, g_g = grads_of(cvfl, {k: v.cuda() for k, v in a.items()}, w.cuda())
    tol = TOL[dtype] if dtype != torch.float32 else dict(atol=2e-4, rtol=2e-4)
    torch.testing.assert_close(out_g.cpu(), out_c, **tol)
    for k in FLOAT_KEYS:
        torch.testing.assert_close(g_g[k].cpu(), g_c[k], **tol, msg=lambda m, k=k: f"grad {k}: {m}")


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


@pytest.mark.parametrize("change,match", [
    (dict(weight1=torch.zeros(5, 4)), "weight1"),              # C1 mismatch
    (dict(weight2=torch.zeros(4, 7)), "weight2"),              # P mismatch
    (dict(weight1=torch.zeros(9, 6), weight2=torch.zeros(9, 7)), "weight1"),  # P > C
    (dict(weight1=torch.zeros(5, 6, dtype=torch.float64)), "weight1"),        # dtype
    (dict(feat2=torch.zeros(3, 13, 7)), "feat2"),              # batch
    (dict(feat1=torch.zeros(2, 9)), "feat1"),                  # dim
    (dict(xyz1=torch.zeros(2, 8, 3)), "xyz1"),
    (dict(idx=torch.zeros(2, 9, 5)), "idx"),                   # not an index tensor
    (dict(bias=torch.zeros(7)), "bias"),
])
def test_bad_input_names_the_argument(change, match):
    a = dict(inputs(), **change)
    with pytest.raises((ValueError, TypeError, RuntimeError), match=match):
        call(cvfl, a)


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


def test_torch_export_sees_the_op():
    a = inputs(seed=15)

    class M(torch.nn.Module):
        def forward(self, *args):
            return cvfl(*args)

    ep = torch.export.export(M(), tuple(a[k] for k in KEYS))
    assert "fourdrvo.cost_volume_first_layer" in str(ep.graph)
    torch.testing.assert_close(ep.module()(*[a[k] for k in KEYS]), call(cvfl, a))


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
