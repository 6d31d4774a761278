"""cost_volume_preact / softmax_aggregate: the shared op checks (tests/ops/op_suite.py: reference
parity of values and gradients, opcheck, gradcheck, compile, export, determinism, CPU == CUDA, bad
input) and their own cases: the exact Linear(concat) split, padding, strides, channel / K sizes,
every CUDA kernel path, graphs."""
import pytest
import torch
from torch import nn

import fourdrvo_ops
from fourdrvo_ops import reference as R

from conftest import CUDA, DEVICES
from helpers import non_contiguous
from op_suite import DifferentiableOpSuite, grads_wrt, neighbour_inputs

cvp = fourdrvo_ops.cost_volume_preact
sagg = fourdrvo_ops.softmax_aggregate

TOL = {torch.float64: dict(atol=1e-10, rtol=1e-10), torch.float32: dict(atol=2e-5, rtol=2e-5),
       torch.float16: dict(atol=3e-2, rtol=2e-2), torch.bfloat16: dict(atol=2e-1, rtol=3e-2)}


def cv_inputs(B=2, N=9, M=13, K=5, C=7, device="cpu", dtype=torch.float32, seed=0, pad=True):
    return neighbour_inputs(B, N, M, K, device, dtype, seed, pad, feat1=((B, N, C), 1.0), feat2=((B, M, C), 1.0),
                            xyz1=((B, N, 3), 2.0), xyz2=((B, M, 3), 2.0), geo_weight=((C, 10), 0.3), bias=((C,), 1.0))


FLOAT_KEYS = ["feat1", "feat2", "xyz1", "xyz2", "geo_weight", "bias"]


def call_cv(fn, a):
    return fn(a["feat1"], a["feat2"], a["xyz1"], a["xyz2"], a["idx"], a["geo_weight"], a["bias"])


def grads_of(fn, a, w):
    return grads_wrt(lambda x: call_cv(fn, x), a, FLOAT_KEYS, w)


def to_cpu(a):
    return {k: v.cpu() for k, v in a.items()}


ARG_ORDER = ["feat1", "feat2", "xyz1", "xyz2", "idx", "geo_weight", "bias"]
FLOAT_POSITIONS = tuple(i for i, k in enumerate(ARG_ORDER) if k in FLOAT_KEYS)


def cv_args(a):
    """The op's positional arguments from a cv_inputs dict."""
    return tuple(a[k] for k in ARG_ORDER)


def _bad_cv(**change):
    """cv_inputs() with the named entries replaced (each a function of the old value)."""
    def make():
        a = cv_inputs()
        for k, f in change.items():
            a[k] = f(a[k])
        return cv_args(a)
    return make


def _low(dtype):
    return dtype in (torch.float16, torch.bfloat16)


class TestCostVolumePreact(DifferentiableOpSuite):
    """The shared op checks with cost-volume inputs (a quarter of the neighbours padded, one point
    with no neighbour at all)."""

    op = torch.ops.fourdrvo.cost_volume_preact.default
    fn = staticmethod(cvp)
    ref = staticmethod(R.cost_volume_preact)
    GRADCHECK_TOL = dict(eps=1e-6, atol=1e-6)
    BAD_INPUTS = {
        "feat2_channels": (_bad_cv(feat2=lambda t: torch.randn(2, 13, 8)), ValueError, "feat2"),
        "xyz1_shape": (_bad_cv(xyz1=lambda t: torch.randn(2, 9, 2)), ValueError, "xyz1"),
        "xyz2_shape": (_bad_cv(xyz2=lambda t: torch.randn(2, 12, 3)), ValueError, "xyz2"),
        "idx_shape": (_bad_cv(idx=lambda t: t[:, :5]), ValueError, "idx"),
        "idx_int32": (_bad_cv(idx=lambda t: t.to(torch.int32)), TypeError, "idx"),
        "idx_float32": (_bad_cv(idx=lambda t: t.to(torch.float32)), TypeError, "idx"),
        "geo_weight_columns": (_bad_cv(geo_weight=lambda t: torch.randn(7, 9)), ValueError, "geo_weight"),
        "geo_weight_rows": (_bad_cv(geo_weight=lambda t: torch.randn(6, 10)), ValueError, "geo_weight"),
        "bias_shape": (_bad_cv(bias=lambda t: torch.randn(8)), ValueError, "bias"),
        "xyz2_float64": (_bad_cv(xyz2=lambda t: t.double()), TypeError, "xyz2"),
        "integer_feat1": (_bad_cv(feat1=lambda t: torch.ones(2, 9, 7, dtype=torch.int64)), TypeError, "feat1"),
    }

    def tol(self, dtype):
        return TOL[dtype]

    def grad_tol(self, dtype):
        return dict(atol=1e-1, rtol=5e-2) if _low(dtype) else TOL[dtype]

    def reference_inputs(self, device, dtype, case):
        return cv_args(cv_inputs(device=device, dtype=dtype))

    def check_output(self, out, args, case):
        assert out.dtype == args[0].dtype and out.shape == (2, 9, 5, 7) and out.is_contiguous()
        assert (out[args[4] < 0] == 0).all()

    def grad_inputs(self, device, dtype, case):
        return cv_args(cv_inputs(device=device, dtype=dtype, seed=1)), FLOAT_POSITIONS

    def gradcheck_case(self, device, case):
        a = cv_inputs(B=2, N=4, M=6, K=3, C=5, device=device, dtype=torch.float64, seed=7)
        leaves = [a[k].detach().clone().requires_grad_() for k in FLOAT_KEYS]
        idx = a["idx"]

        def f(f1, f2, x1, x2, w, b):
            return cvp(f1, f2, x1, x2, idx, w, b)

        return f, tuple(leaves)

    def backward_case(self, device):
        # few frame-2 points shared by many neighbours: heavy scatter contention
        return cv_args(cv_inputs(B=4, N=300, M=20, K=16, C=64, device=device, seed=15)), FLOAT_POSITIONS

    def opcheck_inputs(self, device, requires_grad, case):
        a = cv_inputs(B=2, N=4, M=6, K=3, C=5, device=device, seed=8)
        return [tuple(a[k].requires_grad_(requires_grad) if k in FLOAT_KEYS else a[k] for k in ARG_ORDER)]

    def compile_case(self, device, case):
        def f(f1, f2, x1, x2, idx, w, b):
            h = cvp(f1, f2, x1, x2, idx, w, b)
            return sagg(h * 0.5, torch.relu(h), idx)

        a = cv_inputs(device=device, seed=9)
        return f, tuple(t.requires_grad_() if t.is_floating_point() else t for t in cv_args(a))

    def export_case(self):
        return (lambda *args: cvp(*args)), cv_args(cv_inputs(seed=10))

    def cuda_tol(self, dtype):
        return TOL[dtype]

    def cuda_inputs(self, dtype, case):
        return cv_args(cv_inputs(B=3, N=50, M=40, K=16, C=64, dtype=dtype, seed=13))

    def check_cuda(self, args, dtype, case):
        a = dict(zip(ARG_ORDER, args))
        w = torch.randn(3, 50, 16, 64)
        _, g_c = grads_of(cvp, a, w)
        _, g_g = grads_of(cvp, {k: v.cuda() for k, v in a.items()}, w.cuda())
        tol = dict(atol=2e-1, rtol=5e-2) if _low(dtype) else TOL[dtype]
        for k in FLOAT_KEYS:
            torch.testing.assert_close(g_g[k].cpu(), g_c[k], **({"atol": 1e-3, "rtol": 1e-4} if dtype == torch.float32
                                                                 else tol))


# ------------------------------------------------------------------------------------------ preact

@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("C,K", [(1, 1), (33, 3), (64, 16), (130, 4), (300, 2)])
def test_preact_channel_and_k_sizes(device, C, K):
    """Every CUDA backward specialisation (1/2/4/8 channels per lane) and the >256-channel slices."""
    a = cv_inputs(B=2, N=6, M=8, K=K, C=C, device=device, dtype=torch.float64, seed=C)
    w = torch.randn(2, 6, K, C, dtype=torch.float64, generator=torch.Generator().manual_seed(C)).to(device)
    out, g = grads_of(cvp, a, w)
    ref, gr = grads_of(R.cost_volume_preact, to_cpu(a), w.cpu())
    torch.testing.assert_close(out.cpu(), ref)
    for k in FLOAT_KEYS:
        torch.testing.assert_close(g[k].cpu(), gr[k], msg=lambda m, k=k: f"grad {k}: {m}")


@pytest.mark.parametrize("device", DEVICES)
def test_preact_non_contiguous(device):
    a = cv_inputs(device=device, seed=2)
    nc = {k: non_contiguous(v) for k, v in a.items()}
    nc["geo_weight"] = a["geo_weight"].t().contiguous().t()  # column-major, like a slice of a Linear weight
    w = torch.randn(2, 9, 5, 7).to(device)
    out, g = grads_of(cvp, nc, w)
    ref, gr = grads_of(R.cost_volume_preact, to_cpu(a), w.cpu())
    torch.testing.assert_close(out.cpu(), ref)
    for k in FLOAT_KEYS:
        torch.testing.assert_close(g[k].cpu(), gr[k], atol=5e-5, rtol=5e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_preact_padding_gives_zero_rows_and_no_gradient(device):
    a = cv_inputs(device=device, dtype=torch.float64, seed=3)
    a["idx"][:, :, 2:] = -1
    a["idx"][1] = -1  # a whole cloud padded
    w = torch.randn(2, 9, 5, 7, dtype=torch.float64).to(device)
    out, g = grads_of(cvp, a, w)
    assert (out[:, :, 2:] == 0).all() and (out[1] == 0).all()
    assert (g["feat1"][1] == 0).all() and (g["feat2"][1] == 0).all() and (g["xyz1"][1] == 0).all()
    assert (g["xyz2"][1] == 0).all()
    # the gradient only sees valid rows: weights on padded rows change nothing
    w2 = w.clone()
    w2[:, :, 2:] = 123.0
    w2[1] = -7.0
    _, g2 = grads_of(cvp, a, w2)
    for k in FLOAT_KEYS:
        # On CUDA feat2/xyz2 are atomic sums (order varies run to run): equal up to float64 rounding.
        torch.testing.assert_close(g[k], g2[k], rtol=1e-12, atol=1e-12, msg=k)


@pytest.mark.parametrize("device", DEVICES)
def test_preact_zero_distance_has_finite_gradient(device):
    a = cv_inputs(device=device, dtype=torch.float64, seed=4, pad=False)
    a["xyz2"][:, 0] = a["xyz1"][:, 0]
    a["idx"][:, 0, 0] = 0
    w = torch.randn(2, 9, 5, 7, dtype=torch.float64).to(device)
    _, g = grads_of(cvp, a, w)
    _, gr = grads_of(R.cost_volume_preact, to_cpu(a), w.cpu())
    for k in FLOAT_KEYS:
        assert torch.isfinite(g[k]).all(), k
        torch.testing.assert_close(g[k].cpu(), gr[k])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("pad", [False, True])
def test_linear_concat_split_is_exact(device, pad):
    """Linear(concat(f1_i, f2_k, geo)) == the fused form, values and gradients (inputs, weight, bias)."""
    B, N, M, K, C1, C2, C = 2, 7, 11, 4, 5, 6, 8
    g = torch.Generator().manual_seed(6)
    d = torch.float64
    lin = nn.Linear(C1 + C2 + 10, C).to(d).to(device)
    x1 = torch.randn(B, N, 3, generator=g, dtype=d).to(device).requires_grad_()
    x2 = torch.randn(B, M, 3, generator=g, dtype=d).to(device).requires_grad_()
    f1 = torch.randn(B, N, C1, generator=g, dtype=d).to(device).requires_grad_()
    f2 = torch.randn(B, M, C2, generator=g, dtype=d).to(device).requires_grad_()
    idx = torch.randint(0, M, (B, N, K), generator=g)
    if pad:
        idx[:, :, -1] = -1
    idx = idx.to(device)
    valid = (idx >= 0)[..., None]
    w = torch.randn(B, N, K, C, generator=g, dtype=d).to(device)

    fused = fourdrvo_ops.cost_volume_linear(lin, f1, f2, x1, x2, idx)
    cat = torch.cat([f1[:, :, None].expand(-1, -1, K, -1), R.gather(f2, idx), R.geometric_code(x1, x2, idx)], -1)
    unfused = torch.where(valid, lin(cat), torch.zeros((), dtype=d, device=device))
    torch.testing.assert_close(fused, unfused)
    params = [f1, f2, x1, x2, lin.weight, lin.bias]
    gf = torch.autograd.grad((fused * w).sum(), params)
    gu = torch.autograd.grad((unfused * w).sum(), params)
    for name, a, b in zip(["f1", "f2", "x1", "x2", "weight", "bias"], gf, gu):
        torch.testing.assert_close(a, b, msg=lambda m, name=name: f"grad {name}: {m}")


def test_linear_weight_gradient_is_one_cat():
    """cost_volume_linear splits the weight once: its gradient is assembled by one cat, with no
    zero-filled slice_backward buffers and adds (the radar-scale layer is bound by launches)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Names(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.names = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.names.append(func.overloadpacket.__name__)
            return func(*args, **(kwargs or {}))

    lin = nn.Linear(5 + 6 + 10, 8)
    f1, f2 = torch.randn(2, 7, 5, requires_grad=True), torch.randn(2, 9, 6, requires_grad=True)
    x1, x2 = torch.randn(2, 7, 3), torch.randn(2, 9, 3)
    idx = torch.randint(0, 9, (2, 7, 4))
    with Names() as m:
        out = fourdrvo_ops.cost_volume_linear(lin, f1, f2, x1, x2, idx)
        torch.autograd.grad(out.sum(), [f1, f2, lin.weight, lin.bias])
    assert "slice_backward" not in m.names and m.names.count("cat") == 1, m.names


def test_reference_preact_empty_frame2_matches_op():
    # The reference raised for M = 0 (every neighbour padding; its gather read index 0 of nothing).
    a = {**cv_inputs(M=1, K=3), "idx": torch.full((2, 9, 3), -1)}
    a["feat2"], a["xyz2"] = a["feat2"][:, :0], a["xyz2"][:, :0]
    out, g = grads_of(cvp, a, 1.0)
    rout, rg = grads_of(R.cost_volume_preact, a, 1.0)
    assert torch.equal(out, rout) and (out == 0).all()
    for key in FLOAT_KEYS:
        torch.testing.assert_close(g[key], rg[key], msg=key)


# ------------------------------------------------------------------------------------------ softmax

def sa_inputs(B=2, N=6, K=5, C=7, device="cpu", dtype=torch.float32, seed=0, pad=True):
    g = torch.Generator().manual_seed(seed)
    s = (torch.randn(B, N, K, C, generator=g, dtype=torch.float64) * 3).to(dtype).to(device)
    v = torch.randn(B, N, K, C, generator=g, dtype=torch.float64).to(dtype).to(device)
    idx = torch.randint(0, 10, (B, N, K), generator=g)
    if pad:
        idx[torch.rand(B, N, K, generator=g) < 0.3] = -1
        idx[1, 2] = -1  # all neighbours padded
    return s, v, idx.to(device)


def sa_grads(fn, s, v, idx, w):
    s = s.detach().clone().requires_grad_()
    v = v.detach().clone().requires_grad_()
    out = fn(s, v, idx)
    gs, gv = torch.autograd.grad((out.float() * w).sum(), (s, v))
    return out.detach(), gs, gv


IDX_CASES = ["no_idx", "idx"]


def _sa_args(case, **kw):
    s, v, idx = sa_inputs(**kw)
    return s, v, (idx if case == "idx" else None)


class TestSoftmaxAggregate(DifferentiableOpSuite):
    """The shared op checks with softmax_aggregate inputs, with and without a padding index (30 % of
    the neighbours padded, one row all padded)."""

    op = torch.ops.fourdrvo.softmax_aggregate.default
    fn = staticmethod(sagg)
    ref = staticmethod(R.softmax_aggregate)
    CASES = {"test_matches_reference": IDX_CASES, "test_gradients_match_reference": IDX_CASES,
             "test_gradcheck_float64": IDX_CASES, "test_opcheck": IDX_CASES}
    BAD_INPUTS = {
        "values_shape": (lambda: (lambda s, v, i: (s, v[:, :, :3]))(*sa_inputs()), ValueError, "values"),
        "idx_shape": (lambda: (lambda s, v, i: (s, v, i[:, :, :3]))(*sa_inputs()), ValueError, "idx"),
        "idx_int32": (lambda: (lambda s, v, i: (s, v, i.int()))(*sa_inputs()), TypeError, "idx"),
        "values_float64": (lambda: (lambda s, v, i: (s, v.double()))(*sa_inputs()), TypeError, "values"),
        "scores_rank": (lambda: (lambda s, v, i: (s[0], v[0]))(*sa_inputs()), ValueError, "scores"),
    }

    def tol(self, dtype):
        return dict(atol=5e-2, rtol=5e-2) if _low(dtype) else TOL[dtype]

    grad_tol = tol
    cuda_tol = tol

    def reference_inputs(self, device, dtype, case):
        return _sa_args(case, device=device, dtype=dtype)

    def check_output(self, out, args, case):
        s, v, idx = args
        assert out.dtype == s.dtype and out.shape == (2, 6, 7)
        if idx is not None:
            _, gs, gv = sa_grads(sagg, s, v, idx, torch.randn(2, 6, 7).to(s.device))
            assert (out[1, 2] == 0).all() and (gs[1, 2] == 0).all() and (gv[1, 2] == 0).all()
            assert (gs[idx < 0] == 0).all() and (gv[idx < 0] == 0).all()

    def grad_inputs(self, device, dtype, case):
        return _sa_args(case, device=device, dtype=dtype), (0, 1)

    def gradcheck_case(self, device, case):
        s, v, idx = _sa_args(case, B=2, N=3, K=4, C=3, device=device, dtype=torch.float64, seed=3)
        return (lambda a, b: sagg(a, b, idx)), (s.requires_grad_(), v.requires_grad_())

    def backward_case(self, device):
        return sa_inputs(B=4, N=300, K=16, C=64, device=device, seed=16), (0, 1)

    def opcheck_inputs(self, device, requires_grad, case):
        s, v, idx = _sa_args(case, B=2, N=3, K=4, C=5, device=device, seed=4)
        return [(s.requires_grad_(requires_grad), v.requires_grad_(requires_grad), idx)]

    def compile_case(self, device, case):
        s, v, idx = sa_inputs(device=device, seed=5)
        return (lambda a, b, i: sagg(torch.tanh(a), b, i)), (s.requires_grad_(), v.requires_grad_(), idx)

    def export_case(self):
        return (lambda s, v, i: sagg(s, v, i)), sa_inputs(seed=6)

    def cuda_inputs(self, dtype, case):
        return sa_inputs(B=3, N=50, K=16, C=64, dtype=dtype, seed=14)

    def check_cuda(self, args, dtype, case):
        s, v, idx = args
        wc = torch.randn(3, 50, 64)
        rc = sa_grads(sagg, s, v, idx, wc)
        rg = sa_grads(sagg, s.cuda(), v.cuda(), idx.cuda(), wc.cuda())
        for x, y in zip(rg, rc):
            torch.testing.assert_close(x.cpu(), y, **self.tol(dtype))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("C", [16, 33, 64])
def test_softmax_aggregate_channel_blocks_match_reference(device, dtype, C):
    # The CPU float path runs 16-channel vector blocks, then the remaining channels one at a time
    # (C = 7 above never reaches the blocks): padded neighbours, an all-padded row and a channel
    # whose scores are all -inf in both parts.
    s, v, idx = sa_inputs(N=9, K=11, C=C, device=device, dtype=dtype, seed=3)
    s[0, 0, :, 0] = float("-inf")
    s[0, 0, :, C - 1] = float("-inf")
    w = torch.randn(2, 9, C).to(device)
    out, gs, gv = sa_grads(sagg, s, v, idx, w)
    ref, gsr, gvr = sa_grads(R.softmax_aggregate, s.cpu().double(), v.cpu().double(), idx.cpu(), w.cpu())
    tol = TOL[torch.float32] if dtype == torch.float32 else dict(atol=5e-2, rtol=5e-2)
    torch.testing.assert_close(out.cpu().double(), ref, **tol)
    torch.testing.assert_close(gv.cpu().double(), gvr, **tol)
    # an all -inf channel: score gradient 0 in both (the reference's was NaN, softmax of -inf)
    assert (gs[0, 0, :, 0] == 0).all() and (gs[0, 0, :, C - 1] == 0).all()
    torch.testing.assert_close(gs.cpu().double(), gsr, **tol)
    assert (out[1, 2] == 0).all() and (out[0, 0, 0] == 0) and (out[0, 0, C - 1] == 0)
    assert (gs[idx < 0] == 0).all() and (gv[idx < 0] == 0).all()


@pytest.mark.parametrize("device", DEVICES)
def test_softmax_aggregate_stable_and_minus_inf(device):
    s, v, idx = sa_inputs(device=device, dtype=torch.float32, seed=1, pad=False)
    s = s + 1e4  # exp would overflow without the max subtraction
    s[0, 0, :, 0] = float("-inf")  # a channel with every score -inf: output 0, gradient 0
    s[0, 1, 0, :] = float("-inf")  # one neighbour ignored
    out, gs, gv = sa_grads(sagg, s, v, idx, torch.ones(2, 6, 7, device=device))
    ref, gsr, gvr = sa_grads(R.softmax_aggregate, s.cpu(), v.cpu(), idx.cpu(), torch.ones(2, 6, 7))
    assert torch.isfinite(out).all() and out[0, 0, 0] == 0
    torch.testing.assert_close(out.cpu(), ref)
    torch.testing.assert_close(gv.cpu(), gvr)
    assert torch.isfinite(gs).all() and (gs[0, 0, :, 0] == 0).all()
    torch.testing.assert_close(gs.cpu(), gsr)  # the reference's was NaN in the -inf channel


@pytest.mark.parametrize("device", DEVICES)
def test_softmax_aggregate_non_contiguous(device):
    s, v, idx = sa_inputs(device=device, seed=2)
    out = sagg(non_contiguous(s), non_contiguous(v), non_contiguous(idx))
    torch.testing.assert_close(out.cpu(), R.softmax_aggregate(s.cpu(), v.cpu(), idx.cpu()))


# ------------------------------------------------------------------------------------------ CUDA only

# Every CUDA kernel variant of cost_volume_preact against the float64 CPU result. Forward: float4
# rows where C % 4 == 0 and the pointers are 16-byte aligned, scalar otherwise. Backward (float):
# float4 with 16 lanes per row (C <= 64), 32 lanes (C <= 128), 32 lanes x 2 vectors (C <= 256, and
# 256-channel slices beyond), scalar with 1 / 2 / 4 channels per lane (C not a multiple of 4, C <=
# 32, misaligned grad) and 32 / 64 / 128-channel slices beyond. K = 21: two 16-row chunks, an odd
# tail for the 2-rows-per-warp layout. Atomic and deterministic backward.
@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("C", [7, 30, 32, 64, 128, 130, 256, 300])
@pytest.mark.parametrize("K", [16, 21])
@pytest.mark.parametrize("deterministic", [False, True])
@pytest.mark.parametrize("misaligned", [False, True])
def test_cuda_kernel_paths_equal_cpu(C, K, deterministic, misaligned):
    a = cv_inputs(B=2, N=37, M=23, K=K, C=C, dtype=torch.float64, seed=C + K)
    w = torch.randn(2, 37, K, C, dtype=torch.float64)
    out_c, g_c = grads_of(cvp, a, w)
    ag = {k: (v.float() if v.is_floating_point() else v).cuda() for k, v in a.items()}
    wg = w.float().cuda()
    if misaligned:  # storage offset of one element: the kernels must take their scalar paths
        for k in ("feat1", "feat2"):
            t = torch.empty(ag[k].numel() + 1, device="cuda")[1:].view_as(ag[k])
            ag[k] = t.copy_(ag[k])
        wg = torch.empty(wg.numel() + 1, device="cuda")[1:].view_as(wg).copy_(wg)
    torch.use_deterministic_algorithms(deterministic)
    try:
        leaves = {k: ag[k].detach().clone().requires_grad_() for k in FLOAT_KEYS}
        if misaligned:
            for k in ("feat1", "feat2"):
                leaves[k] = ag[k].detach().requires_grad_()
        out_g = call_cv(cvp, {**ag, **leaves})
        # a misaligned grad_out reaches the backward as is (it is contiguous)
        g_g = dict(zip(FLOAT_KEYS, torch.autograd.grad(out_g, [leaves[k] for k in FLOAT_KEYS], wg)))
    finally:
        torch.use_deterministic_algorithms(False)
    torch.testing.assert_close(out_g.double().cpu(), out_c, atol=2e-5, rtol=2e-5)
    for k in FLOAT_KEYS:
        torch.testing.assert_close(g_g[k].double().cpu(), g_c[k], atol=2e-3, rtol=2e-4, msg=k)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("C", [64, 300])
def test_cuda_deterministic_backward_is_bitwise_reproducible(C):
    # few frame-2 points shared by many neighbours: heavy scatter contention
    a = cv_inputs(B=4, N=300, M=20, K=16, C=C, device="cuda", seed=15)
    w = torch.randn(4, 300, 16, C, device="cuda")
    runs = []
    torch.use_deterministic_algorithms(True)
    try:
        for _ in range(2):
            runs.append(grads_of(cvp, a, w)[1])
    finally:
        torch.use_deterministic_algorithms(False)
    for k in FLOAT_KEYS:
        assert torch.equal(runs[0][k], runs[1][k]), k
    fast = grads_of(cvp, a, w)[1]
    for k in FLOAT_KEYS:
        torch.testing.assert_close(fast[k], runs[0][k], atol=1e-3, rtol=1e-4)
    # grad_geo_weight / grad_bias are reduced in a fixed order on the atomic path too
    fast2 = grads_of(cvp, a, w)[1]
    assert torch.equal(fast["geo_weight"], fast2["geo_weight"]) and torch.equal(fast["bias"], fast2["bias"])
    assert torch.equal(fast["feat1"], fast2["feat1"]) and torch.equal(fast["xyz1"], fast2["xyz1"])
    # softmax_aggregate has no atomics at all
    s, v, idx = sa_inputs(B=4, N=300, K=16, C=64, device="cuda", seed=16)
    wo = torch.randn(4, 300, 64, device="cuda")
    r1, r2 = sa_grads(sagg, s, v, idx, wo), sa_grads(sagg, s, v, idx, wo)
    assert all(torch.equal(x, y) for x, y in zip(r1, r2))


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_cuda_out_of_range_index_is_padding():
    a = cv_inputs(device="cuda", seed=17)
    a["idx"][0, 0, 0] = 13  # == M
    a["idx"][0, 0, 1] = -5
    out = call_cv(cvp, a)
    assert (out[0, 0, :2] == 0).all()


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_cuda_graph_capture_and_replay():
    a = cv_inputs(B=8, N=256, M=256, K=16, C=64, device="cuda", seed=18, pad=False)
    s_ = torch.cuda.Stream()
    s_.wait_stream(torch.cuda.current_stream())
    graph = torch.cuda.CUDAGraph()
    leaves = {k: a[k].detach().clone().requires_grad_() for k in FLOAT_KEYS}
    args = {**a, **leaves}
    with torch.cuda.stream(s_):
        for _ in range(2):  # warm-up outside the capture
            h = call_cv(cvp, args)
            out = sagg(h, h, a["idx"])
            torch.autograd.grad(out.sum(), [leaves[k] for k in FLOAT_KEYS])
        with torch.cuda.graph(graph):
            h = call_cv(cvp, args)
            out = sagg(h, h, a["idx"])
            gs = torch.autograd.grad(out.sum(), [leaves[k] for k in FLOAT_KEYS])
    torch.cuda.current_stream().wait_stream(s_)
    new = cv_inputs(B=8, N=256, M=256, K=16, C=64, device="cuda", seed=19, pad=True)
    for k in FLOAT_KEYS:
        leaves[k].data.copy_(new[k])
    a["idx"].copy_(new["idx"])
    graph.replay()
    torch.cuda.synchronize()
    ref_leaves = {k: new[k].detach().clone().requires_grad_() for k in FLOAT_KEYS}
    h2 = call_cv(cvp, {**new, **ref_leaves})
    out2 = sagg(h2, h2, new["idx"])
    g2 = torch.autograd.grad(out2.sum(), [ref_leaves[k] for k in FLOAT_KEYS])
    torch.testing.assert_close(out, out2)
    for x, y in zip(gs, g2):
        torch.testing.assert_close(x, y, atol=1e-3, rtol=1e-4)


# ------------------------------------------------------------------------------------------ bad input

class TestBadInput:
    def test_idx_out_of_range_cpu(self):
        a = cv_inputs()
        a["idx"][1, 3, 2] = 13
        with pytest.raises(IndexError, match="idx"):
            call_cv(cvp, a)
        with pytest.raises(IndexError, match="idx"):
            call_cv(R.cost_volume_preact, a)

    def test_fake_kernel_checks_name_the_argument(self):
        a = cv_inputs()
        a["geo_weight"] = torch.randn(7, 3)
        # dynamo wraps the fake kernel's ValueError in its own error type; the message is kept
        with pytest.raises((ValueError, RuntimeError), match="geo_weight: expected shape"):
            torch.compile(lambda a: call_cv(cvp, a), fullgraph=True, backend="aot_eager")(a)

    @pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
    def test_devices_differ(self):
        a = cv_inputs(device="cuda")
        a["xyz2"] = a["xyz2"].cpu()
        with pytest.raises(ValueError, match="xyz2"):
            call_cv(cvp, a)
        s, v, idx = sa_inputs(device="cuda")
        with pytest.raises(ValueError, match="idx"):
            sagg(s, v, idx.cpu())
