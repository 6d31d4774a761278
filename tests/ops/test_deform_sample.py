"""deform_sample: parity with the grid_sample reference (values and gradients), every channel-count
code path, borders / outside samples, dtypes, non-contiguous inputs, gradcheck, opcheck, compile,
determinism, CUDA graphs, bad input."""
import pytest
import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R

from conftest import CUDA, DEVICES, FLOAT_DTYPES
from op_suite import DifferentiableOpSuite

deform_sample = fourdrvo_ops.deform_sample

SHAPES_2 = [(6, 4), (3, 2)]
SHAPES_3 = [(5, 7), (3, 4), (1, 2)]


def levels(shapes, device="cpu"):
    ss = torch.tensor(shapes, dtype=torch.int64, device=device)
    sizes = ss[:, 0] * ss[:, 1]
    return ss, torch.cumsum(sizes, 0) - sizes, int(sizes.sum())


def make_inputs(B, Q, H, D, shapes, P, dtype=torch.float32, device="cpu", seed=0, outside=True, value_scale=1.0):
    """Random inputs whose pixel coordinates keep >= 0.1 px from integers, where the bilinear map
    has kinks (so finite differences and the reference's rounding agree on the corner choice).
    With outside=True the coordinates range from 2.5 px before to 1.5 px past the map: samples
    fully outside, partly outside (one corner row/column in) and inside all occur."""
    g = torch.Generator().manual_seed(seed)
    ss, starts, S = levels(shapes)
    L = len(shapes)
    value = torch.randn(B, S, H, D, generator=g, dtype=torch.float64) * value_scale
    sizes = ss.to(torch.float64).flip(-1)  # (W, H) per level, matching loc's (x, y)
    lo, hi = (-2.5, 1.5) if outside else (0.0, -1.0)
    span = sizes[None, None, None, :, None, :] + (hi - lo)
    u = torch.rand(B, Q, H, L, P, 2, generator=g, dtype=torch.float64)
    pix = lo + u * span
    frac = pix - torch.floor(pix)
    pix = torch.floor(pix) + 0.1 + 0.8 * frac
    loc = (pix + 0.5) / sizes[None, None, None, :, None, :]
    weight = torch.rand(B, Q, H, L, P, generator=g, dtype=torch.float64)
    cast = lambda t: t.to(dtype).to(device)  # noqa: E731
    return cast(value), ss.to(device), starts.to(device), cast(loc), cast(weight)


def grads(fn, value, ss, st, loc, weight, grad_out):
    v, l, w = (t.detach().clone().requires_grad_() for t in (value, loc, weight))
    out = fn(v, ss, st, l, w)
    gv, gl, gw = torch.autograd.grad(out, (v, l, w), grad_out)
    return out.detach(), gv, gl, gw


def ref_grads(value, ss, st, loc, weight, grad_out):
    cpu = [t.cpu() for t in (value, ss, st, loc, weight, grad_out)]
    return grads(R.deform_sample, *cpu[:5], cpu[5])


TOL = {torch.float64: dict(rtol=1e-9, atol=1e-9), torch.float32: dict(rtol=1e-4, atol=1e-4),
       torch.float16: dict(rtol=1e-2, atol=1e-2), torch.bfloat16: dict(rtol=4e-2, atol=4e-2)}


def assert_close_scaled(a, b, dtype, what):
    """assert_close with the absolute tolerance scaled by the magnitude of the expected tensor."""
    a, b = a.detach().cpu().double(), b.detach().cpu().double()
    scale = max(1.0, float(b.abs().max())) if b.numel() else 1.0
    tol = TOL[dtype]
    torch.testing.assert_close(a, b, rtol=tol["rtol"], atol=tol["atol"] * scale, msg=lambda m: f"{what}: {m}")


def _bad(mutate):
    """Arguments of a small valid call, changed by ``mutate(v, ss, st, loc, w)`` into a bad one."""
    return lambda: mutate(*make_inputs(2, 3, 2, 4, SHAPES_2, 2, seed=16))


class TestDeformSample(DifferentiableOpSuite):
    """The shared op checks (tests/ops/op_suite.py) with deformable-attention inputs (3 levels, samples
    inside, partly and fully outside the maps); outputs and gradients within a tolerance scaled by
    the magnitude of the expected values."""

    op = torch.ops.fourdrvo.deform_sample.default
    fn = staticmethod(deform_sample)
    ref = staticmethod(R.deform_sample)
    CASES = {"test_gradcheck_float64": [f"D{d}" for d in (4, 30, 32, 64, 71, 1025)],
             "test_cuda_equals_cpu": [f"D{d}" for d in (16, 32, 71)]}
    BAD_INPUTS = {
        "value_rank": (_bad(lambda v, ss, st, loc, w: (v[0], ss, st, loc, w)), ValueError, "value"),
        "loc_rank": (_bad(lambda v, ss, st, loc, w: (v, ss, st, loc[..., 0], w)), ValueError, "loc"),
        "weight_rank": (_bad(lambda v, ss, st, loc, w: (v, ss, st, loc, w[..., 0])), ValueError, "weight"),
        "spatial_shapes_rank": (_bad(lambda v, ss, st, loc, w: (v, ss.flatten(), st, loc, w)), ValueError,
                                "spatial_shapes"),
        "level_start_index_rank": (_bad(lambda v, ss, st, loc, w: (v, ss, st[None], loc, w)), ValueError,
                                   "level_start_index"),
        "loc_batch": (_bad(lambda v, ss, st, loc, w: (v, ss, st, loc[:1], w[:1])), ValueError, "loc"),
        "loc_heads": (_bad(lambda v, ss, st, loc, w: (v, ss, st, loc[:, :, :1], w[:, :, :1])), ValueError, "loc"),
        "loc_levels": (_bad(lambda v, ss, st, loc, w: (v, ss[:1], st[:1], loc, w)), ValueError, "loc"),
        "weight_points": (_bad(lambda v, ss, st, loc, w: (v, ss, st, loc, w[:, :, :, :, :1])), ValueError, "weight"),
        "spatial_shapes_columns": (_bad(lambda v, ss, st, loc, w: (v, torch.cat([ss, ss[:, :1]], 1), st, loc, w)),
                                   ValueError, "spatial_shapes"),
        "level_start_index_length": (_bad(lambda v, ss, st, loc, w: (v, ss, st[:1], loc, w)), ValueError,
                                     "level_start_index"),
        # 28 pixels, S = 30
        "levels_too_few_pixels": (_bad(lambda v, ss, st, loc, w: (v, torch.tensor([[6, 4], [2, 2]]), st, loc, w)),
                                  ValueError, "spatial_shapes"),
        "value_too_few_pixels": (_bad(lambda v, ss, st, loc, w: (v[:, :29], ss, st, loc, w)), ValueError,
                                 "spatial_shapes"),
        "level_of_zero_rows": (_bad(lambda v, ss, st, loc, w: (v, torch.tensor([[6, 5], [0, 2]]), st, loc, w)),
                               ValueError, "spatial_shapes"),
        "level_start_index_gap": (_bad(lambda v, ss, st, loc, w: (v, ss, torch.tensor([0, 23]), loc, w)), ValueError,
                                  "level_start_index"),
        "level_start_index_offset": (_bad(lambda v, ss, st, loc, w: (v, ss, torch.tensor([1, 24]), loc, w)),
                                     ValueError, "level_start_index"),
        "spatial_shapes_float": (_bad(lambda v, ss, st, loc, w: (v, ss.float(), st, loc, w)), TypeError,
                                 "spatial_shapes"),
        "spatial_shapes_int32": (_bad(lambda v, ss, st, loc, w: (v, ss.int(), st, loc, w)), TypeError,
                                 "spatial_shapes"),
        "level_start_index_float64": (_bad(lambda v, ss, st, loc, w: (v, ss, st.double(), loc, w)), TypeError,
                                      "level_start_index"),
        "integer_value": (_bad(lambda v, ss, st, loc, w: (v.long(), ss, st, loc.long(), w.long())), TypeError,
                          "value"),
        "loc_float64": (_bad(lambda v, ss, st, loc, w: (v, ss, st, loc.double(), w)), TypeError, "loc"),
        "weight_float16": (_bad(lambda v, ss, st, loc, w: (v, ss, st, loc, w.half())), TypeError, "weight"),
    }

    def assert_matches(self, ours, theirs, tol, dtype, what):
        assert ours.dtype == theirs.dtype and ours.shape == theirs.shape, what
        assert_close_scaled(ours, theirs, dtype, what)

    def reference_inputs(self, device, dtype, case):
        return make_inputs(3, 9, 2, 16, SHAPES_3, 3, dtype=dtype, device=device, seed=1)

    def check_output(self, out, args, case):
        assert out.dtype == args[0].dtype and out.shape == (3, 9, 32)

    def grad_inputs(self, device, dtype, case):
        return make_inputs(3, 9, 2, 16, SHAPES_3, 3, dtype=dtype, device=device, seed=1), (0, 3, 4)

    def gradcheck_case(self, device, case):
        D = int(case[1:])
        B, Q, H, P = (1, 2, 2, 2) if D < 64 else (1, 2, 1, 2)
        shapes = SHAPES_2 if D < 1025 else [(2, 3), (1, 2)]
        value, ss, st, loc, weight = make_inputs(B, Q, H, D, shapes, P, dtype=torch.float64, device=device, seed=D)
        value = (value * 0.01).requires_grad_()
        loc = loc.requires_grad_()
        weight = weight.requires_grad_()
        # Large inputs: fast mode checks random projections of the Jacobian instead of every column.
        return ((lambda v, l, w: deform_sample(v, ss, st, l, w)), (value, loc, weight),
                dict(eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=D >= 64))

    def backward_case(self, device):
        # 800 queries x 4 heads x 2 levels x 4 points on 30 pixels: heavy sharing of destinations
        return make_inputs(2, 800, 4, 32, SHAPES_2, 4, device=device, seed=13), (0, 3, 4)

    def opcheck_inputs(self, device, requires_grad, case):
        value, ss, st, loc, weight = make_inputs(2, 5, 2, 8, SHAPES_2, 2, device=device, seed=7)
        for t in (value, loc, weight):
            t.requires_grad_(requires_grad)
        return [(value, ss, st, loc, weight)]

    def compile_case(self, device, case):
        value, ss, st, loc, weight = make_inputs(2, 6, 2, 8, SHAPES_2, 2, device=device, seed=9)

        def f(v, l, w):
            return torch.tanh(deform_sample(v, ss, st, l, w)).sum()

        return f, tuple(t.clone().requires_grad_() for t in (value, loc, weight))

    def export_case(self):
        value, ss, st, loc, weight = make_inputs(2, 4, 2, 8, SHAPES_2, 2, seed=12)
        return (lambda v, l, w: deform_sample(v, ss, st, l, w)), (value, loc, weight)

    def cuda_inputs(self, dtype, case):
        return make_inputs(3, 50, 4, int(case[1:]), SHAPES_3, 4, dtype=dtype, seed=11)

    def check_cuda(self, args, dtype, case):
        go = torch.randn(3, 50, args[0].shape[2] * args[0].shape[3], dtype=torch.float64).to(dtype)
        c = grads(deform_sample, *args, go)
        g = grads(deform_sample, *[t.cuda() for t in args], go.cuda())
        for x, y, what in zip(g, c, ("out", "grad_value", "grad_loc", "grad_weight")):
            assert_close_scaled(x, y, dtype, what)


# Channel counts that hit every dispatch branch: on CUDA (vector width VEC = 16 bytes of the dtype
# when D allows, lanes per row G = pow2 <= 32, NCH vectors per lane) D=4 -> G=1 (float32) / 2
# (float64); 30 -> scalar loads, G=32 (float32) / VEC=2, G=16 (float64); 32, 64 -> vector loads,
# G = 8 / 16 / 32; 71 -> scalar, NCH=4; 128 -> NCH=2 (float64); 1025 -> several channel passes.
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("D", [4, 30, 32, 64, 71, 128, 1025])
def test_channel_counts_match_reference(device, dtype, D):
    B, Q, H = (2, 5, 2) if D < 1025 else (1, 3, 2)
    inp = make_inputs(B, Q, H, D, SHAPES_2, 2, dtype=dtype, device=device, seed=D)
    go = torch.randn(B, Q, H * D, dtype=torch.float64).to(dtype).to(device)
    out, gv, gl, gw = grads(deform_sample, *inp, go)
    rout, rgv, rgl, rgw = ref_grads(*inp, go)
    for a, b, what in ((out, rout, "out"), (gv, rgv, "grad_value"), (gl, rgl, "grad_loc"), (gw, rgw, "grad_weight")):
        assert_close_scaled(a, b, dtype, f"D={D} {what}")


@pytest.mark.parametrize("device", DEVICES)
def test_gradcheck_inside_several_levels_points(device):
    value, ss, st, loc, weight = make_inputs(2, 3, 3, 5, SHAPES_3, 4, dtype=torch.float64, device=device, seed=3,
                                             outside=False)
    args = ((value * 0.01).requires_grad_(), loc.requires_grad_(), weight.requires_grad_())
    assert torch.autograd.gradcheck(lambda v, l, w: deform_sample(v, ss, st, l, w), args, eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_non_contiguous(device):
    value, ss, st, loc, weight = make_inputs(2, 7, 3, 8, SHAPES_2, 3, device=device, seed=4)
    # value as a permuted view, loc / weight as strided views of larger buffers
    v_nc = value.permute(0, 2, 1, 3).contiguous().permute(0, 2, 1, 3)
    big_loc = torch.zeros(loc.shape[:-1] + (4,), device=device)
    big_loc[..., ::2] = loc
    l_nc = big_loc[..., ::2]
    w_nc = weight.transpose(1, 2).contiguous().transpose(1, 2)
    ss_nc = torch.stack([ss[:, 0], ss[:, 1]], 0).t()  # same values, transposed layout
    go = torch.randn(2, 7, 24, device=device)
    go_nc = go.transpose(0, 1).contiguous().transpose(0, 1)
    assert not any(t.is_contiguous() for t in (v_nc, l_nc, w_nc, ss_nc, go_nc))
    a = grads(deform_sample, v_nc, ss_nc, st, l_nc, w_nc, go_nc)
    b = grads(deform_sample, value, ss, st, loc, weight, go)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y)


@pytest.mark.parametrize("device", DEVICES)
def test_loc_at_odd_offset(device):
    """A contiguous loc view one scalar into its buffer: its (x, y) pairs are not aligned to two
    scalars, so the CUDA forward must read them one by one (it reads a pair at once otherwise)."""
    value, ss, st, loc, weight = make_inputs(2, 5, 2, 8, SHAPES_2, 3, device=device, seed=21)
    buf = torch.zeros(loc.numel() + 1, device=device, dtype=loc.dtype)
    buf[1:] = loc.flatten()
    l_odd = buf[1:].view(loc.shape)
    assert l_odd.is_contiguous() and l_odd.data_ptr() % (2 * l_odd.element_size()) != 0
    go = torch.randn(2, 5, 16, device=device)
    torch.testing.assert_close(deform_sample(value, ss, st, l_odd, weight), deform_sample(value, ss, st, loc, weight))
    back = torch.ops.fourdrvo._deform_sample_backward
    for a, b in zip(back(go, value, ss, st, l_odd, weight, False), back(go, value, ss, st, loc, weight, False)):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_borders_and_outside(device, dtype):
    ss, st, S = levels([(4, 5)], device)
    g = torch.Generator().manual_seed(5)
    value = torch.randn(1, S, 1, 3, generator=g, dtype=torch.float64).to(dtype).to(device)
    # (x, y): exact borders 0 / 1 (pixel -0.5 and W-0.5: half a pixel of zero padding), partly
    # outside, fully outside, and non-finite
    pts = [(0.0, 0.0), (1.0, 1.0), (0.0, 1.0), (1.0, 0.37), (0.43, 0.0), (-0.05, 0.5), (0.5, 1.08),
           (-0.5, 0.5), (0.5, 1.5), (1.3, -0.4), (float("nan"), 0.5), (0.5, float("inf"))]
    n = len(pts)
    loc = torch.tensor(pts, dtype=torch.float64).view(1, n, 1, 1, 1, 2).to(dtype).to(device)
    weight = torch.rand(1, n, 1, 1, 1, generator=g, dtype=torch.float64).to(dtype).to(device)
    go = torch.randn(1, n, 3, generator=g, dtype=torch.float64).to(dtype).to(device)
    out, gv, gl, gw = grads(deform_sample, value, ss, st, loc, weight, go)
    finite = 10
    rout, rgv, rgl, rgw = ref_grads(value, ss, st, loc[:, :finite], weight[:, :finite], go[:, :finite])
    assert_close_scaled(out[:, :finite], rout, dtype, "out")
    assert_close_scaled(gl[:, :finite], rgl, dtype, "grad_loc")
    assert_close_scaled(gw[:, :finite], rgw, dtype, "grad_weight")
    # fully outside (pixel < -1 or >= size) and NaN / Inf: zero output, zero gradients
    outside = slice(7, n)
    assert (out[:, outside] == 0).all()
    assert (gl[:, outside] == 0).all() and (gw[:, outside] == 0).all()
    # grad_value only from the finite samples
    _, gv_fin, _, _ = grads(deform_sample, value, ss, st, loc[:, :7], weight[:, :7], go[:, :7])
    torch.testing.assert_close(gv, gv_fin)
    assert_close_scaled(gv_fin, ref_grads(value, ss, st, loc[:, :7], weight[:, :7], go[:, :7])[1], dtype, "grad_value")
    # the exact corners (0,0) and (1,1) see a quarter of the corner pixel
    v = value.double().cpu()
    w = weight.double().cpu()
    torch.testing.assert_close(out[0, 0].double().cpu(), 0.25 * w[0, 0, 0, 0, 0] * v[0, 0, 0])
    torch.testing.assert_close(out[0, 1].double().cpu(), 0.25 * w[0, 1, 0, 0, 0] * v[0, S - 1, 0])


def test_reference_non_finite_location_contributes_zero():
    # The reference gave NaN for a NaN / Inf location (grid_sample's), and NaN for a sample outside
    # the level with an Inf weight (0 * Inf); the op's contract is 0 and zero gradients for both.
    ss, st, S = levels([(4, 5)])
    value = torch.randn(1, S, 1, 3, dtype=torch.float64)
    loc = torch.tensor([(float("nan"), 0.5), (0.5, float("inf")), (-0.5, 0.5), (0.3, 0.6)],
                       dtype=torch.float64).view(1, 4, 1, 1, 1, 2)
    weight = torch.tensor([1.0, 2.0, float("inf"), 0.5], dtype=torch.float64).view(1, 4, 1, 1, 1)
    go = torch.randn(1, 4, 3, dtype=torch.float64)
    out, gv, gl, gw = grads(deform_sample, value, ss, st, loc, weight, go)
    rout, rgv, rgl, rgw = ref_grads(value, ss, st, loc, weight, go)
    assert (rout[:, :3] == 0).all() and (rgl[:, :3] == 0).all() and (rgw[:, :3] == 0).all()
    for a, b in ((out, rout), (gv, rgv), (gl, rgl), (gw, rgw)):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("device", DEVICES)
def test_batch_sizes_and_empty(device):
    for B in (1, 3, 5):  # no divisibility constraint (Deformable-DETR's im2col_step)
        inp = make_inputs(B, 4, 1, 6, SHAPES_2, 2, device=device, seed=B)
        assert_close_scaled(deform_sample(*inp), R.deform_sample(*[t.cpu() for t in inp]), torch.float32, f"B={B}")
    value, ss, st, loc, weight = make_inputs(2, 0, 2, 6, SHAPES_2, 2, device=device)
    value.requires_grad_()
    out = deform_sample(value, ss, st, loc, weight)
    assert out.shape == (2, 0, 12)
    (gv,) = torch.autograd.grad(out.sum(), value)
    assert (gv == 0).all()


@pytest.mark.parametrize("device", DEVICES)
def test_only_some_inputs_require_grad(device):
    value, ss, st, loc, weight = make_inputs(2, 4, 2, 8, SHAPES_2, 2, device=device, seed=6)
    value.requires_grad_()
    out = deform_sample(value, ss, st, loc, weight)
    (gv,) = torch.autograd.grad(out.sum(), value)
    ref = grads(deform_sample, value, ss, st, loc, weight, torch.ones_like(out))[1]
    torch.testing.assert_close(gv, ref)


@pytest.mark.parametrize("device", DEVICES)
def test_opcheck_backward_op(device):
    value, ss, st, loc, weight = make_inputs(2, 5, 2, 8, SHAPES_2, 2, device=device, seed=8)
    go = torch.randn(2, 5, 16, device=device)
    torch.library.opcheck(torch.ops.fourdrvo._deform_sample_backward.default, (go, value, ss, st, loc, weight, True))


def test_cpu_backward_is_deterministic():
    inp = make_inputs(2, 40, 2, 8, [(2, 2)], 4, seed=10)  # many queries share the 4 pixels
    go = torch.randn(2, 40, 16)
    a = grads(deform_sample, *inp, go)
    b = grads(deform_sample, *inp, go)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


# A level whose per-head value plane exceeds 256 KB is read with ld.global.cg (L1 bypass), the
# others through L1: both load paths of every vector width (float4, 8 halves, double2, scalar),
# forward and both backward paths, against the CPU kernels. Rows run head-major on the GPU.
@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("D", [30, 64])
@pytest.mark.parametrize("deterministic", [False, True])
def test_cuda_large_and_small_levels_equal_cpu(dtype, D, deterministic):
    shapes = [(40, 72), (3, 5)]  # 2880 px * 64 ch * 2..8 bytes > 256 KB for D = 64 in every dtype
    inp = make_inputs(2, 40, 3, D, shapes, 3, dtype=dtype, seed=21)
    go = torch.randn(2, 40, 3 * D, dtype=torch.float64).to(dtype)
    c = grads(deform_sample, *inp, go)
    torch.use_deterministic_algorithms(deterministic)
    try:
        g = grads(deform_sample, *[t.cuda() for t in inp], go.cuda())
    finally:
        torch.use_deterministic_algorithms(False)
    for x, y, what in zip(g, c, ("out", "grad_value", "grad_loc", "grad_weight")):
        assert_close_scaled(x, y, dtype, what)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_cuda_deterministic_backward_is_bitwise_reproducible(dtype):
    # 800 queries x 4 heads x 2 levels x 4 points on 30 pixels: heavy sharing of destinations
    inp = make_inputs(2, 800, 4, 32, SHAPES_2, 4, dtype=dtype, device="cuda", seed=12)
    go = torch.randn(2, 800, 128, device="cuda").to(dtype)
    runs = []
    torch.use_deterministic_algorithms(True)
    try:
        for _ in range(2):
            runs.append(grads(deform_sample, *inp, go))
    finally:
        torch.use_deterministic_algorithms(False)
    for x, y in zip(runs[0], runs[1]):
        assert torch.equal(x, y)
    fast = grads(deform_sample, *inp, go)  # atomic path: same values up to summation order
    for x, y, what in zip(fast, runs[0], ("out", "grad_value", "grad_loc", "grad_weight")):
        assert_close_scaled(x, y, dtype, what)
    assert_close_scaled(runs[0][1], ref_grads(*inp, go)[1], dtype, "grad_value vs reference")


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_cuda_graph_capture_and_replay():
    value, ss, st, loc, weight = make_inputs(4, 300, 4, 32, SHAPES_3, 4, device="cuda", seed=13)
    go = torch.randn(4, 300, 128, device="cuda")
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.stream(s):
        deform_sample(value, ss, st, loc, weight)
        torch.ops.fourdrvo._deform_sample_backward(go, value, ss, st, loc, weight, False)
        with torch.cuda.graph(graph):
            out = deform_sample(value, ss, st, loc, weight)
            gv, gl, gw = torch.ops.fourdrvo._deform_sample_backward(go, value, ss, st, loc, weight, False)
    torch.cuda.current_stream().wait_stream(s)
    new = make_inputs(4, 300, 4, 32, SHAPES_3, 4, device="cuda", seed=14)
    value.copy_(new[0])
    loc.copy_(new[3])
    graph.replay()
    torch.cuda.synchronize()
    rout, rgv, rgl, rgw = ref_grads(value, ss, st, loc, weight, go)
    for a, b, what in ((out, rout, "out"), (gv, rgv, "grad_value"), (gl, rgl, "grad_loc"), (gw, rgw, "grad_weight")):
        assert_close_scaled(a, b, torch.float32, what)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_cuda_inconsistent_levels_are_memory_safe():
    """Documented: CUDA does not check the level values (no host sync), but stays in bounds."""
    value, ss, st, loc, weight = make_inputs(2, 6, 2, 8, SHAPES_2, 2, device="cuda", seed=15)
    bad = [(torch.tensor([[100, 100], [3, 2]], device="cuda"), st),  # level larger than S: skipped
           (ss, torch.tensor([0, 10**12], device="cuda")),  # start past S: skipped
           (torch.tensor([[6, 4], [6, 4]], device="cuda"), st),  # second level runs past S: skipped
           (torch.tensor([[-3, 4], [0, 2]], device="cuda"), st)]
    go = torch.ones(2, 6, 16, device="cuda")
    for s_bad, st_bad in bad:
        out = deform_sample(value, s_bad, st_bad, loc, weight)
        gv, gl, gw = torch.ops.fourdrvo._deform_sample_backward(go, value, s_bad, st_bad, loc, weight, False)
        gv2, _, _ = torch.ops.fourdrvo._deform_sample_backward(go, value, s_bad, st_bad, loc, weight, True)
        torch.cuda.synchronize()
        assert torch.isfinite(out).all() and torch.isfinite(gv).all() and torch.isfinite(gl).all()
        torch.testing.assert_close(gv, gv2)
    # a level that is skipped contributes exactly nothing
    only_first = deform_sample(value, torch.tensor([[6, 4], [100, 100]], device="cuda"), st, loc, weight)
    ref = R.deform_sample(value.cpu()[:, :24], ss.cpu()[:1], st.cpu()[:1], loc.cpu()[:, :, :, :1],
                          weight.cpu()[:, :, :, :1])
    torch.testing.assert_close(only_first.cpu(), ref)


class TestBadInput:
    def inputs(self):
        return make_inputs(2, 3, 2, 4, SHAPES_2, 2, seed=16)

    def test_backward_grad_out_shape(self):
        v, ss, st, loc, w = self.inputs()
        with pytest.raises(ValueError, match="grad_out"):
            torch.ops.fourdrvo._deform_sample_backward(torch.ones(2, 3, 7), v, ss, st, loc, w, True)

    def test_fake_kernel_checks(self):
        """torch.compile / export see the same errors before any kernel runs."""
        v, ss, st, loc, w = self.inputs()
        from torch._subclasses.fake_tensor import FakeTensorMode
        with FakeTensorMode() as mode:
            fv, fss, fst, floc, fw = (mode.from_tensor(t) for t in (v, ss, st, loc, w))
            assert deform_sample(fv, fss, fst, floc, fw).shape == (2, 3, 8)
            with pytest.raises(ValueError, match="weight"):
                deform_sample(fv, fss, fst, floc, fw[:, :2])

    def test_reference_checks_levels(self):
        v, ss, st, loc, w = self.inputs()
        with pytest.raises(ValueError, match="level_start_index"):
            R.deform_sample(v, ss, torch.tensor([0, 23]), loc, w)
        with pytest.raises(ValueError, match="spatial_shapes"):
            R.deform_sample(v, torch.tensor([[6, 4], [2, 2]]), st, loc, w)

    @pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
    def test_devices_differ(self):
        v, ss, st, loc, w = self.inputs()
        with pytest.raises(ValueError, match="loc"):
            deform_sample(v.cuda(), ss.cuda(), st.cuda(), loc, w.cuda())
        with pytest.raises(ValueError, match="spatial_shapes"):
            deform_sample(v.cuda(), ss, st.cuda(), loc.cuda(), w.cuda())
