"""weighted_gather_sum: parity with the reference (values, gradients to features AND weights), scalar
and per-channel weights, padding, dtypes, compile, determinism, CUDA paths, bad input."""
import pytest
import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R

from conftest import CUDA, DEVICES
from helpers import non_contiguous
from op_suite import DifferentiableOpSuite

wgs = fourdrvo_ops.weighted_gather_sum

TOL = {torch.float16: dict(rtol=4e-3, atol=4e-3), torch.bfloat16: dict(rtol=2e-2, atol=2e-2),
       torch.float32: dict(rtol=1e-5, atol=1e-5), torch.float64: dict(rtol=1e-12, atol=1e-12)}


def _rand(*shape, device="cpu", dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, generator=g, dtype=torch.float64).to(dtype).to(device)


def _idx(B, M, K, N, device="cpu", seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(-1, N, (B, M, K), generator=g).to(device)


def _oracle(f, i, w, go):
    """Reference output and gradients in float64, cast to the input dtype."""
    f64 = f.detach().cpu().double().requires_grad_()
    w64 = w.detach().cpu().double().requires_grad_()
    out = R.weighted_gather_sum(f64, i.cpu(), w64)
    gf, gw = torch.autograd.grad(out, (f64, w64), go.cpu().double())
    return out.to(f.dtype), gf.to(f.dtype), gw.to(w.dtype)


_F, _I, _W = torch.randn(2, 5, 3), torch.zeros(2, 4, 2, dtype=torch.long), torch.ones(2, 4, 2)
WEIGHTS = ["scalar", "per_channel"]


class TestWeightedGatherSum(DifferentiableOpSuite):
    """The shared op checks (tests/ops/op_suite.py) with scalar ([B, M, K]) and per-channel
    ([B, M, K, C]) weights; gradients to features AND weights."""

    op = torch.ops.fourdrvo.weighted_gather_sum.default
    fn = staticmethod(wgs)
    ref = staticmethod(R.weighted_gather_sum)
    CASES = {"test_matches_reference": WEIGHTS, "test_gradients_match_reference": WEIGHTS,
             "test_gradcheck_float64": WEIGHTS, "test_opcheck": WEIGHTS,
             "test_cuda_equals_cpu": [f"C{c}-{w}" for c in (1, 3, 8, 64, 66, 200) for w in WEIGHTS]}
    GRADCHECK_TOL = dict(eps=1e-6, atol=1e-8)
    BAD_INPUTS = {
        "features_rank": (lambda: (torch.randn(5, 3), _I, _W), ValueError, "features"),
        "idx_rank": (lambda: (_F, torch.zeros(2, 4, dtype=torch.long), _W), ValueError, "idx"),
        "idx_int32": (lambda: (_F, _I.int(), _W), TypeError, "idx"),
        "idx_float": (lambda: (_F, _I.float(), _W), TypeError, "idx"),
        "weights_shape_k": (lambda: (_F, _I, torch.ones(2, 4, 3)), ValueError, "weights"),
        "weights_shape_c": (lambda: (_F, _I, torch.ones(2, 4, 2, 4)), ValueError, "weights"),
        "weights_float64": (lambda: (_F, _I, _W.double()), TypeError, "weights"),
        "weights_int64": (lambda: (_F, _I, _W.long()), TypeError, "weights"),
        "batch_mismatch": (lambda: (_F, torch.zeros(3, 4, 2, dtype=torch.long), torch.ones(3, 4, 2)), ValueError,
                           "idx"),
    }

    def tol(self, dtype):
        return TOL[dtype]

    def grad_tol(self, dtype):
        return TOL[dtype]

    def _inputs(self, device, dtype, per_channel, B=2, N=9, M=7, K=5, C=8):
        f = _rand(B, N, C, device=device, dtype=dtype, seed=1)
        i = _idx(B, M, K, N, device, seed=2)
        w = _rand(*((B, M, K, C) if per_channel else (B, M, K)), device=device, dtype=dtype, seed=3)
        return f, i, w

    def reference_inputs(self, device, dtype, case):
        return self._inputs(device, dtype, case == "per_channel")

    def check_output(self, out, args, case):
        f, i, w = args
        assert out.shape == (2, 7, 8) and out.dtype == f.dtype
        go = _rand(2, 7, 8, device=f.device, dtype=f.dtype, seed=4)
        torch.testing.assert_close(out.cpu(), _oracle(f, i, w, go)[0], **TOL[f.dtype])

    def grad_inputs(self, device, dtype, case):
        return self._inputs(device, dtype, case == "per_channel"), (0, 2)

    def gradcheck_case(self, device, case):
        f = _rand(2, 6, 3, device=device, dtype=torch.float64, seed=12).requires_grad_()
        i = _idx(2, 4, 3, 6, device, seed=13)
        w = _rand(*((2, 4, 3, 3) if case == "per_channel" else (2, 4, 3)), device=device, dtype=torch.float64,
                  seed=14).requires_grad_()
        return (lambda a, b: wgs(a, i, b)), (f, w)

    def backward_case(self, device):
        B, N, M, K, C = 4, 64, 2048, 16, 64  # many slots per feature row: heavy atomic contention
        return (_rand(B, N, C, device=device, seed=31), _idx(B, M, K, N, device, seed=32),
                _rand(B, M, K, device=device, seed=33)), (0, 2)

    def opcheck_inputs(self, device, requires_grad, case):
        f = _rand(2, 7, 4, device=device, seed=15).requires_grad_(requires_grad)
        w = _rand(*((2, 5, 3, 4) if case == "per_channel" else (2, 5, 3)), device=device,
                  seed=16).requires_grad_(requires_grad)
        return [(f, _idx(2, 5, 3, 7, device, seed=17), w)]

    def compile_case(self, device, case):
        def fn(a, idx, b):
            return wgs(a, idx, torch.softmax(b, -1)).relu()

        f = _rand(2, 16, 8, device=device, seed=18).requires_grad_()
        w = _rand(2, 6, 4, device=device, seed=19).requires_grad_()
        return fn, (f, _idx(2, 6, 4, 16, device, seed=20), w)

    def export_case(self):
        return (lambda f, i, w: wgs(f, i, w)), (_rand(2, 9, 4, seed=1), _idx(2, 5, 3, 9, seed=2),
                                                _rand(2, 5, 3, seed=3))

    def cuda_tol(self, dtype):
        return TOL[dtype]

    def cuda_inputs(self, dtype, case):
        C, weights = case.split("-")
        B, N, M, K, C = 3, 40, 30, 16, int(C[1:])
        return (_rand(B, N, C, dtype=dtype, seed=25), _idx(B, M, K, N, seed=26),
                _rand(*((B, M, K, C) if weights == "per_channel" else (B, M, K)), dtype=dtype, seed=27))

    def check_cuda(self, args, dtype, case):
        f, i, w = args
        go = _rand(f.shape[0], i.shape[1], f.shape[2], dtype=dtype, seed=28)
        cf, cw = torch.ops.fourdrvo._weighted_gather_sum_backward(go, f, i, w, False)
        for det in (False, True):
            gf, gw = torch.ops.fourdrvo._weighted_gather_sum_backward(go.cuda(), f.cuda(), i.cuda(), w.cuda(), det)
            torch.testing.assert_close(gf.cpu(), cf, **TOL[dtype])
            torch.testing.assert_close(gw.cpu(), cw, **TOL[dtype])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("per_channel", [False, True])
def test_padding_contributes_zero_and_gets_zero_weight_grad(device, per_channel):
    f = _rand(1, 4, 3, device=device, seed=5).requires_grad_()
    i = torch.tensor([[[0, -1, 2], [-1, -1, -1]]], device=device)
    w = _rand(*((1, 2, 3, 3) if per_channel else (1, 2, 3)), device=device, seed=6)
    w[0, :, 1] = float("inf")  # a padding slot's weight never matters, even non-finite
    w[0, 1] = float("nan")
    w.requires_grad_()
    out = wgs(f, i, w)
    assert torch.isfinite(out).all() and (out[0, 1] == 0).all()
    exp = w[0, 0, 0, None] * f[0, 0] + w[0, 0, 2, None] * f[0, 2] if not per_channel else \
        w[0, 0, 0] * f[0, 0] + w[0, 0, 2] * f[0, 2]
    torch.testing.assert_close(out[0, 0], exp)
    torch.testing.assert_close(out.cpu(), R.weighted_gather_sum(f.detach().cpu(), i.cpu(), w.detach().cpu()))
    gf, gw = torch.autograd.grad(out.sum(), (f, w))
    assert (gw[0, 0, 1] == 0).all() and (gw[0, 1] == 0).all()
    assert torch.isfinite(gf).all() and (gf[0, [1, 3]] == 0).all()


@pytest.mark.parametrize("device", DEVICES)
def test_non_contiguous(device):
    B, N, M, K, C = 2, 8, 5, 4, 6
    f = _rand(B, N, C, device=device, seed=7)
    i = _idx(B, M, K, N, device, seed=8)
    w = _rand(B, M, K, device=device, seed=9)
    wc = _rand(B, M, K, C, device=device, seed=10)
    i_nc = i.transpose(1, 2).contiguous().transpose(1, 2)
    w_nc = w.transpose(1, 2).contiguous().transpose(1, 2)
    for weights, weights_nc in ((w, w_nc), (wc, non_contiguous(wc))):
        fn = non_contiguous(f).requires_grad_()
        wn = weights_nc.detach().requires_grad_()
        out = wgs(fn, i_nc, wn)
        go = non_contiguous(_rand(B, M, C, device=device, seed=11))
        gf, gw = torch.autograd.grad(out, (fn, wn), go)
        ro, rgf, rgw = _oracle(f, i, weights, go)
        torch.testing.assert_close(out.cpu(), ro)
        torch.testing.assert_close(gf.cpu(), rgf)
        torch.testing.assert_close(gw.cpu(), rgw)


@pytest.mark.parametrize("device", DEVICES)
def test_empty_sizes(device):
    f = _rand(2, 5, 3, device=device)
    assert wgs(f, _idx(2, 0, 3, 5, device), _rand(2, 0, 3, device=device)).shape == (2, 0, 3)
    out = wgs(f, torch.empty(2, 4, 0, dtype=torch.long, device=device), _rand(2, 4, 0, device=device))
    assert out.shape == (2, 4, 3) and (out == 0).all()
    e = torch.empty(2, 0, 3, device=device, requires_grad=True)
    w = _rand(2, 4, 2, device=device).requires_grad_()
    out = wgs(e, torch.full((2, 4, 2), -1, device=device), w)
    assert (out == 0).all()
    ge, gw = torch.autograd.grad(out.sum(), (e, w))
    assert ge.shape == (2, 0, 3) and (gw == 0).all()


@pytest.mark.parametrize("per_channel", [False, True])
def test_reference_empty_cloud_matches_op(per_channel):
    # The reference raised for N = 0; the op sums nothing (zero rows).
    e = torch.empty(2, 0, 3, requires_grad=True)
    idx = torch.full((2, 4, 2), -1)
    w = torch.randn(2, 4, 2, *([3] if per_channel else []), requires_grad=True)
    out = R.weighted_gather_sum(e, idx, w)
    assert torch.equal(out, wgs(e, idx, w)) and out.shape == (2, 4, 3)
    ge, gw = torch.autograd.grad(out.sum(), (e, w))
    assert ge.shape == (2, 0, 3) and (gw == 0).all()


def test_cpu_backward_is_deterministic():
    f = _rand(2, 10, 16, seed=21)
    i = _idx(2, 200, 8, 10, seed=22)
    w = _rand(2, 200, 8, seed=23)
    go = _rand(2, 200, 16, seed=24)
    a = torch.ops.fourdrvo._weighted_gather_sum_backward(go, f, i, w, False)
    b = torch.ops.fourdrvo._weighted_gather_sum_backward(go, f, i, w, True)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


# ---- CUDA only ----------------------------------------------------------------------------------------

needs_cuda = pytest.mark.skipif(not CUDA, reason="needs a CUDA device")


@needs_cuda
def test_cuda_misaligned_storage():
    f = torch.randn(2 * 30 * 16 + 1, device="cuda")[1:].view(2, 30, 16)
    w = torch.randn(2 * 20 * 4 * 16 + 1, device="cuda")[1:].view(2, 20, 4, 16)
    go = torch.randn(2 * 20 * 16 + 1, device="cuda")[1:].view(2, 20, 16)
    i = _idx(2, 20, 4, 30, "cuda", seed=29)
    torch.testing.assert_close(wgs(f, i, w).cpu(), wgs(f.cpu(), i.cpu(), w.cpu()))
    a = torch.ops.fourdrvo._weighted_gather_sum_backward(go, f, i, w, False)
    b = torch.ops.fourdrvo._weighted_gather_sum_backward(go.cpu(), f.cpu(), i.cpu(), w.cpu(), False)
    torch.testing.assert_close(a[0].cpu(), b[0])
    torch.testing.assert_close(a[1].cpu(), b[1])


@needs_cuda
def test_cuda_out_of_range_is_padding():
    f = _rand(1, 5, 4, device="cuda", seed=30)
    i = torch.tensor([[[0, 5, -7, 4]]], device="cuda")
    w = torch.ones(1, 1, 4, device="cuda")
    torch.testing.assert_close(wgs(f, i, w)[0, 0], f[0, 0] + f[0, 4])
    gf, gw = torch.ops.fourdrvo._weighted_gather_sum_backward(torch.ones(1, 1, 4, device="cuda"), f, i, w, False)
    assert (gw[0, 0, 1:3] == 0).all() and (gf[0, 1:4] == 0).all()


@needs_cuda
@pytest.mark.parametrize("per_channel", [False, True])
def test_cuda_deterministic_backward_is_bitwise_reproducible(per_channel):
    B, N, M, K, C = 4, 64, 2048, 16, 64  # many slots per feature row: heavy atomic contention
    f = _rand(B, N, C, device="cuda", seed=31).requires_grad_()
    i = _idx(B, M, K, N, "cuda", seed=32)
    w = _rand(*((B, M, K, C) if per_channel else (B, M, K)), device="cuda", seed=33).requires_grad_()
    go = _rand(B, M, C, device="cuda", seed=34)
    grads = []
    torch.use_deterministic_algorithms(True)
    try:
        for _ in range(2):
            grads.append(torch.autograd.grad(wgs(f, i, w), (f, w), go))
    finally:
        torch.use_deterministic_algorithms(False)
    assert torch.equal(grads[0][0], grads[1][0]) and torch.equal(grads[0][1], grads[1][1])
    fast = torch.autograd.grad(wgs(f, i, w), (f, w), go)
    torch.testing.assert_close(fast[0], grads[0][0], rtol=1e-4, atol=1e-4)
    assert torch.equal(fast[1], grads[0][1])  # grad_weights never uses atomics


@needs_cuda
def test_cuda_graph_capture_and_replay():
    B, N, M, K, C = 8, 256, 256, 16, 64
    f = _rand(B, N, C, device="cuda", seed=35)
    i = _idx(B, M, K, N, "cuda", seed=36)
    w = _rand(B, M, K, device="cuda", seed=37)
    go = _rand(B, M, C, device="cuda", seed=38)
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    g = torch.cuda.CUDAGraph()
    with torch.cuda.stream(s):
        wgs(f, i, w)
        torch.ops.fourdrvo._weighted_gather_sum_backward(go, f, i, w, False)
        with torch.cuda.graph(g):
            out = wgs(f, i, w)
            gf, gw = torch.ops.fourdrvo._weighted_gather_sum_backward(go, f, i, w, False)
    torch.cuda.current_stream().wait_stream(s)
    f2 = _rand(B, N, C, device="cuda", seed=39)
    w2 = _rand(B, M, K, device="cuda", seed=40)
    f.copy_(f2)
    w.copy_(w2)
    g.replay()
    torch.cuda.synchronize()
    torch.testing.assert_close(out.cpu(), wgs(f2.cpu(), i.cpu(), w2.cpu()))
    rf, rw = torch.ops.fourdrvo._weighted_gather_sum_backward(go.cpu(), f2.cpu(), i.cpu(), w2.cpu(), False)
    torch.testing.assert_close(gf.cpu(), rf, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(gw.cpu(), rw, rtol=1e-4, atol=1e-4)


# ---- bad input ----------------------------------------------------------------------------------------

class TestBadInput:
    f = _F
    i = _I
    w = _W

    @pytest.mark.parametrize("bad", [5, -2])
    def test_index_out_of_range_cpu(self, bad):
        i = self.i.clone()
        i[1, 2, 1] = bad
        with pytest.raises(IndexError, match="idx"):
            wgs(self.f, i, self.w)
        with pytest.raises(IndexError, match="idx"):
            torch.ops.fourdrvo._weighted_gather_sum_backward(torch.ones(2, 4, 3), self.f, i, self.w, False)

    def test_backward_grad_shape(self):
        with pytest.raises(ValueError, match="grad_out"):
            torch.ops.fourdrvo._weighted_gather_sum_backward(torch.ones(2, 4, 4), self.f, self.i, self.w, False)

    def test_compile_checks_in_fake_kernel(self):
        fn = torch.compile(lambda a, i, b: wgs(a, i, b), fullgraph=True, backend="aot_eager")
        with pytest.raises(Exception, match="weights"):
            fn(self.f, self.i, torch.ones(2, 4, 3))

    @pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
    def test_devices_differ(self):
        with pytest.raises(ValueError, match="weights"):
            wgs(self.f.cuda(), self.i.cuda(), self.w)
