"""gather: parity with the reference, index shapes, padding, gradients, dtypes, compile, determinism,
CUDA paths (vector widths, shared-memory and global-atomic backward), bad input."""
import pytest
import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R

from conftest import CUDA, DEVICES
from helpers import non_contiguous
from op_suite import DifferentiableOpSuite

gather = fourdrvo_ops.gather

IDX_SHAPES = [(3, 7), (3, 5, 4), (3,), (3, 2, 3, 2)]
TOL = {torch.float16: dict(rtol=2e-3, atol=2e-3), torch.bfloat16: dict(rtol=1.6e-2, atol=1e-2),
       torch.float32: dict(rtol=1e-5, atol=1e-5), torch.float64: dict(rtol=1e-12, atol=1e-12)}


def _feats(B, N, C, device="cpu", dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, N, C, generator=g, dtype=torch.float64).to(dtype).to(device)


def _idx(shape, N, device="cpu", seed=0, pad=True):
    g = torch.Generator().manual_seed(seed)
    i = torch.randint(-1 if pad else 0, N, shape, generator=g)
    return i.to(device)


def _grad_oracle(f, idx, w):
    """Gradient of sum(gather(f, idx) * w) from the reference in float64, cast to f's dtype."""
    f64 = f.detach().cpu().double().requires_grad_()
    (g,) = torch.autograd.grad((R.gather(f64, idx.cpu()) * w.cpu().double()).sum(), f64)
    return g.to(f.dtype)


def _label(shape):
    return "idx" + "x".join(map(str, shape))


def _shape(label):
    return tuple(int(n) for n in label[3:].split("x"))


class TestGather(DifferentiableOpSuite):
    """The shared op checks (tests/ops/op_suite.py) with gather inputs of several index shapes."""

    op = torch.ops.fourdrvo.gather.default
    fn = staticmethod(gather)
    ref = staticmethod(R.gather)
    CASES = {"test_matches_reference": [_label(s) for s in IDX_SHAPES],
             "test_gradients_match_reference": [_label((3, 9)), _label((3, 6, 5))],
             "test_cuda_equals_cpu": [f"C{c}" for c in (1, 3, 4, 8, 64, 67, 256)]}
    GRADCHECK_TOL = dict(eps=1e-6, atol=1e-8)
    ATOMIC_TOL = dict(rtol=1e-4, atol=1e-4)
    BAD_INPUTS = {
        "features_rank": (lambda: (torch.randn(5, 3), torch.zeros(5, 2, dtype=torch.long)), ValueError, "features"),
        "batch_mismatch": (lambda: (torch.randn(2, 5, 3), torch.zeros(3, 2, dtype=torch.long)), ValueError, "idx"),
        "idx_int32": (lambda: (torch.randn(1, 5, 3), torch.zeros(1, 2, dtype=torch.int32)), TypeError, "idx"),
        "idx_float": (lambda: (torch.randn(1, 5, 3), torch.zeros(1, 2)), TypeError, "idx"),
        "features_dtype": (lambda: (torch.zeros(1, 5, 3, dtype=torch.long), torch.zeros(1, 2, dtype=torch.long)),
                           TypeError, "features"),
        "idx_rank": (lambda: (torch.randn(1, 5, 3), torch.tensor(0)), ValueError, "idx"),
    }

    def grad_tol(self, dtype):
        return TOL[dtype]

    def reference_inputs(self, device, dtype, case):
        return _feats(3, 11, 6, device, dtype, seed=1), _idx(_shape(case), 11, device, seed=2)

    def check_output(self, out, args, case):
        f, i = args
        assert out.shape == _shape(case) + (6,) and out.dtype == f.dtype
        assert (out[i == -1] == 0).all()

    def grad_inputs(self, device, dtype, case):
        # 8 rows, many repeats: the scatter really accumulates
        return (_feats(3, 8, 5, device, dtype, seed=3), _idx(_shape(case), 8, device, seed=4)), (0,)

    def gradcheck_case(self, device, case):
        f = _feats(2, 6, 3, device, torch.float64, seed=8).requires_grad_()
        i = _idx((2, 4, 3), 6, device, seed=9)
        return (lambda a: gather(a, i)), (f,)

    def backward_case(self, device):
        # radar size, many sources per row: the shared-memory atomic path on CUDA
        return (_feats(8, 256, 64, device, seed=21), _idx((8, 4096), 256, device, seed=22)), (0,)

    def opcheck_inputs(self, device, requires_grad, case):
        f = _feats(2, 7, 4, device, seed=10).requires_grad_(requires_grad)
        return [(f, _idx(shape, 7, device, seed=11)) for shape in [(2, 5), (2, 3, 4)]]

    def compile_case(self, device, case):
        def fn(a, idx):
            return (gather(a, idx) * 2.0).sum(2)

        return fn, (_feats(2, 16, 8, device, seed=12).requires_grad_(), _idx((2, 6, 4), 16, device, seed=13))

    def export_case(self):
        return (lambda f, i: gather(f, i)), (_feats(2, 9, 4, seed=1), _idx((2, 5, 3), 9, seed=2))

    def cuda_inputs(self, dtype, case):
        """All vector widths (16/8/4/2-byte words) and both backward paths against the CPU kernels."""
        return _feats(3, 50, int(case[1:]), dtype=dtype, seed=16), _idx((3, 40, 5), 50, seed=17)

    def check_cuda(self, args, dtype, case):
        f, i = args
        go = torch.randn(3, 40, 5, f.shape[2], dtype=torch.float64).to(dtype)
        gc = torch.ops.fourdrvo._gather_backward(go, i, 50, False)
        for det in (False, True):
            gg = torch.ops.fourdrvo._gather_backward(go.cuda(), i.cuda(), 50, det)
            torch.testing.assert_close(gg.cpu(), gc, **TOL[dtype])


@pytest.mark.parametrize("device", DEVICES)
def test_non_contiguous(device):
    f = _feats(2, 9, 8, device, seed=6)
    i = _idx((2, 4, 6), 9, device, seed=7)
    i_nc = i.transpose(1, 2).contiguous().transpose(1, 2)
    assert not i_nc.is_contiguous()
    f_nc = non_contiguous(f)
    out = gather(f_nc, i_nc)
    assert torch.equal(out.cpu(), R.gather(f.cpu(), i.cpu()))
    fg = f_nc.detach().requires_grad_()
    go = non_contiguous(torch.randn(2, 4, 6, 8, device=device))
    (g,) = torch.autograd.grad(gather(fg, i_nc), fg, go)
    torch.testing.assert_close(g.cpu(), _grad_oracle(f, i, go))


@pytest.mark.parametrize("device", DEVICES)
def test_empty_and_all_padding(device):
    f = _feats(2, 5, 3, device)
    assert gather(f, torch.empty(2, 0, dtype=torch.long, device=device)).shape == (2, 0, 3)
    assert gather(f[:, :, :0], _idx((2, 4), 5, device)).shape == (2, 4, 0)
    empty_cloud = torch.empty(2, 0, 3, device=device, requires_grad=True)
    pad = torch.full((2, 4), -1, dtype=torch.long, device=device)
    out = gather(empty_cloud, pad)
    assert out.shape == (2, 4, 3) and (out == 0).all()
    (g,) = torch.autograd.grad(out.sum(), empty_cloud)
    assert g.shape == (2, 0, 3)


def test_reference_empty_cloud_matches_op():
    # The reference raised for N = 0 (torch.gather of the clamped index 0), the op gives zero rows.
    e = torch.empty(2, 0, 3, requires_grad=True)
    pad = torch.full((2, 4), -1, dtype=torch.long)
    out = R.gather(e, pad)
    assert torch.equal(out, gather(e, pad)) and out.shape == (2, 4, 3)
    (g,) = torch.autograd.grad(out.sum(), e)
    assert g.shape == (2, 0, 3)


def test_cpu_backward_is_deterministic():
    f = _feats(2, 10, 16, dtype=torch.float32, seed=14).requires_grad_()
    i = _idx((2, 300, 8), 10, seed=15)
    go = torch.randn(2, 300, 8, 16)
    g1 = torch.ops.fourdrvo._gather_backward(go, i, 10, False)
    g2 = torch.ops.fourdrvo._gather_backward(go, i, 10, True)
    assert torch.equal(g1, g2)
    assert torch.equal(g1, torch.ops.fourdrvo._gather_backward(go, i, 10, False))


# ---- CUDA only ----------------------------------------------------------------------------------------

needs_cuda = pytest.mark.skipif(not CUDA, reason="needs a CUDA device")


@needs_cuda
def test_cuda_misaligned_and_strided_storage():
    base = torch.randn(2 * 30 * 16 + 1, device="cuda")
    f = base[1:].view(2, 30, 16)  # contiguous, 4-byte aligned only: the kernel must narrow its words
    i = _idx((2, 20, 3), 30, "cuda", seed=18)
    assert torch.equal(gather(f, i).cpu(), R.gather(f.cpu(), i.cpu()))
    gbase = torch.randn(2 * 20 * 3 * 16 + 1, device="cuda")
    go = gbase[1:].view(2, 20, 3, 16)
    for det in (False, True):
        g = torch.ops.fourdrvo._gather_backward(go, i, 30, det)
        torch.testing.assert_close(g.cpu(), torch.ops.fourdrvo._gather_backward(go.cpu(), i.cpu(), 30, False))


@needs_cuda
@pytest.mark.parametrize("B,N,L,C", [(8, 256, 4096, 64),   # radar size: shared-memory path
                                     (2, 4096, 65536, 64),  # large: global vector atomics
                                     (2, 20000, 300, 3),    # n too large for shared memory
                                     (1, 64, 50000, 130)])  # many sources per row, odd C
def test_cuda_backward_paths_match_cpu(B, N, L, C):
    i = _idx((B, L), N, seed=19)
    go = torch.randn(B, L, C)
    ref = torch.ops.fourdrvo._gather_backward(go, i, N, False)
    for dtype in (torch.float32, torch.bfloat16):
        g = torch.ops.fourdrvo._gather_backward(go.to(dtype).cuda(), i.cuda(), N, False)
        ref_d = torch.ops.fourdrvo._gather_backward(go.to(dtype), i, N, False)
        # Atomic float32 sums of ~L/N terms in another order: the error grows with sqrt(L/N)
        # (about 800 terms per row for the last case, where 1e-5 is too strict; seen on an H100).
        tol = TOL[dtype] if dtype != torch.float32 else dict(rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(g.cpu(), ref_d, **tol)
    g = torch.ops.fourdrvo._gather_backward(go.cuda(), i.cuda(), N, False)
    torch.testing.assert_close(g.cpu(), ref, rtol=1e-4, atol=1e-4)


@needs_cuda
def test_cuda_out_of_range_is_padding():
    """Documented: CUDA does not check index values (no sync); outside [0, N) is a zero row, no grad."""
    f = _feats(1, 5, 4, "cuda", seed=20).requires_grad_()
    i = torch.tensor([[0, 5, -2, 1000, 4, -1]], device="cuda")
    out = gather(f, i)
    assert (out[0, [1, 2, 3, 5]] == 0).all()
    assert torch.equal(out[0, [0, 4]], f[0, [0, 4]])
    (g,) = torch.autograd.grad(out.sum(), f)
    assert g[0, 0].eq(1).all() and g[0, 4].eq(1).all() and g[0, 1:4].eq(0).all()
    with pytest.raises(IndexError, match="idx"):
        gather(f.detach().cpu(), i.cpu())


@needs_cuda
def test_cuda_deterministic_backward_is_bitwise_reproducible_large():
    """The global vector-atomic path (the suite's determinism check runs the radar size)."""
    B, N, L = 2, 4096, 65536
    f = _feats(B, N, 64, "cuda", seed=21).requires_grad_()
    i = _idx((B, L), N, "cuda", seed=22)
    go = torch.randn(B, L, 64, device="cuda")
    grads = []
    torch.use_deterministic_algorithms(True)
    try:
        for _ in range(2):
            grads.append(torch.autograd.grad(gather(f, i), f, go)[0])
    finally:
        torch.use_deterministic_algorithms(False)
    assert torch.equal(grads[0], grads[1])
    fast = torch.autograd.grad(gather(f, i), f, go)[0]
    torch.testing.assert_close(fast, grads[0], rtol=1e-4, atol=1e-4)


@needs_cuda
def test_cuda_graph_capture_and_replay():
    f = _feats(8, 256, 64, "cuda", seed=23)
    i = _idx((8, 256, 16), 256, "cuda", seed=24)
    go = torch.randn(8, 256, 16, 64, device="cuda")
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    g = torch.cuda.CUDAGraph()
    with torch.cuda.stream(s):
        gather(f, i)
        torch.ops.fourdrvo._gather_backward(go, i, 256, False)
        with torch.cuda.graph(g):
            out = gather(f, i)
            gf = torch.ops.fourdrvo._gather_backward(go, i, 256, False)
    torch.cuda.current_stream().wait_stream(s)
    f2 = _feats(8, 256, 64, "cuda", seed=25)
    i2 = _idx((8, 256, 16), 256, "cuda", seed=26)
    f.copy_(f2)
    i.copy_(i2)
    g.replay()
    torch.cuda.synchronize()
    assert torch.equal(out.cpu(), R.gather(f2.cpu(), i2.cpu()))
    torch.testing.assert_close(gf.cpu(), torch.ops.fourdrvo._gather_backward(go.cpu(), i2.cpu(), 256, False),
                               rtol=1e-4, atol=1e-4)


# ---- bad input ----------------------------------------------------------------------------------------

class TestBadInput:
    @pytest.mark.parametrize("bad", [5, -2, 100])
    def test_index_out_of_range_cpu(self, bad):
        with pytest.raises(IndexError, match="idx"):
            gather(torch.randn(1, 5, 3), torch.tensor([[0, bad]]))
        with pytest.raises(IndexError, match="idx"):
            R.gather(torch.randn(1, 5, 3), torch.tensor([[0, bad]]))

    def test_backward_grad_shape(self):
        with pytest.raises(ValueError, match="grad_out"):
            torch.ops.fourdrvo._gather_backward(torch.randn(1, 3, 2), torch.zeros(1, 2, dtype=torch.long), 4, False)
        with pytest.raises(IndexError, match="idx"):
            torch.ops.fourdrvo._gather_backward(torch.randn(1, 2, 2), torch.tensor([[0, 4]]), 4, False)

    def test_compile_checks_in_fake_kernel(self):
        f = torch.compile(lambda a, i: gather(a, i), fullgraph=True, backend="aot_eager")
        with pytest.raises(Exception, match="idx"):
            f(torch.randn(1, 5, 3), torch.zeros(1, 2, dtype=torch.int32))

    @pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
    def test_devices_differ(self):
        with pytest.raises(ValueError, match="idx"):
            gather(torch.randn(1, 5, 3, device="cuda"), torch.zeros(1, 2, dtype=torch.long))
