"""knn: parity with the reference, ties, padding, gradients, dtypes, compile, determinism, bad input."""
import pytest
import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R

from conftest import CUDA, DEVICES
from helpers import expected_error, non_contiguous, random_points
from op_suite import DifferentiableOpSuite

knn = fourdrvo_ops.knn


class TestKnn(DifferentiableOpSuite):
    """The shared op checks (tests/ops/op_suite.py) with KNN inputs; indices and distances agree bit
    for bit with the reference and across devices."""

    op = torch.ops.fourdrvo.knn.default
    fn = staticmethod(knn)
    ref = staticmethod(R.knn)
    CASES = {"test_matches_reference": ["k1", "k3", "k16", "k40"],
             "test_cuda_equals_cpu": ["k3", "k16", "k32", "k50"]}
    # the neighbour choice of a float16 / bfloat16 input may differ from its float64 copy's (ties)
    GRAD_DTYPES = [torch.float64, torch.float32]
    BAD_INPUTS = {
        "query_rank": (lambda: (torch.randn(5, 3), torch.randn(1, 5, 3), 2), ValueError, "query"),
        "ref_rank": (lambda: (torch.randn(1, 5, 3), torch.randn(5, 3), 2), ValueError, "ref"),
        "dimension_mismatch": (lambda: (torch.randn(1, 5, 3), torch.randn(1, 5, 2), 2), ValueError, "ref"),
        "batch_mismatch": (lambda: (torch.randn(2, 5, 3), torch.randn(1, 5, 3), 2), ValueError, "batch"),
        "k_not_positive": (lambda: (torch.randn(1, 5, 3), torch.randn(1, 5, 3), 0), ValueError, "k"),
        "integer_coordinates": (lambda: (torch.randint(0, 3, (1, 5, 3)), torch.randint(0, 3, (1, 5, 3)), 2),
                                TypeError, "query"),
        "dtype_mismatch": (lambda: (torch.randn(1, 5, 3), torch.randn(1, 5, 3, dtype=torch.float64), 2), TypeError,
                           "ref"),
        "ref_lengths_above_n": (lambda: (torch.randn(1, 5, 3), torch.randn(1, 5, 3), 2, None, torch.tensor([6])),
                                ValueError, "ref_lengths"),
        "query_lengths_int32": (lambda: (torch.randn(1, 5, 3), torch.randn(1, 5, 3), 2,
                                         torch.tensor([2], dtype=torch.int32)), TypeError, "query_lengths"),
    }

    def reference_inputs(self, device, dtype, case):
        k = int(case[1:])
        q = random_points(3, 37, dtype=dtype, device=device, seed=1)
        r = random_points(3, 70, dtype=dtype, device=device, seed=2)
        return q, r, k, torch.tensor([37, 20, 0], device=device), torch.tensor([70, 5, 9], device=device)

    def check_output(self, out, args, case):
        d, i = out
        k = args[2]
        assert d.dtype == args[0].dtype and i.dtype == torch.int64 and d.shape == (3, 37, k)
        # padding rules: k beyond the valid refs, padded queries
        assert (i[1, :20, 5:] == -1).all() and torch.isinf(d[1, :20, 5:]).all()
        assert (i[1, 20:] == -1).all() and (i[2] == -1).all()
        # ascending distances on valid slots
        valid = i[0] >= 0
        dd = d[0].float().masked_fill(~valid, float("inf"))
        assert (dd[:, 1:] >= dd[:, :-1]).all()

    def loss_output(self, out):
        d = out[0]
        return torch.where(torch.isinf(d), 0, d)  # padded slots (+inf) carry no gradient

    def grad_inputs(self, device, dtype, case):
        q = random_points(2, 12, device=device, dtype=dtype, seed=7)
        r = random_points(2, 20, device=device, dtype=dtype, seed=8)
        return (q, r, 5, None, torch.tensor([20, 3], device=device)), (0, 1)

    def gradcheck_case(self, device, case):
        q = random_points(2, 6, device=device, dtype=torch.float64, seed=9).requires_grad_()
        r = random_points(2, 9, device=device, dtype=torch.float64, seed=10).requires_grad_()
        return (lambda a, b: knn(a, b, 4)[0]), (q, r)

    def backward_case(self, device):
        q = random_points(4, 300, device=device, seed=17)
        r = random_points(4, 40, device=device, seed=18)  # many queries share refs
        return (q, r, 16), (0, 1)

    def opcheck_inputs(self, device, requires_grad, case):
        q = random_points(2, 7, device=device, seed=11).requires_grad_(requires_grad)
        r = random_points(2, 12, device=device, seed=12).requires_grad_(requires_grad)
        return [(q, r, 4, None, torch.tensor([12, 6], device=device))]

    def compile_case(self, device, case):
        def f(a, b):
            d, i = knn(a, b, 4)
            return d.sqrt().sum(-1), i

        return f, (random_points(2, 16, device=device, seed=13), random_points(2, 32, device=device, seed=14))

    def export_case(self):
        return (lambda a, b: knn(a, b, 3)), (random_points(1, 8, seed=1), random_points(1, 12, seed=2))

    def cuda_inputs(self, dtype, case):
        return random_points(4, 600, dtype=dtype, seed=15), random_points(4, 700, dtype=dtype, seed=16), int(case[1:])


@pytest.mark.parametrize("device", DEVICES)
def test_other_dimensions_and_large_k(device):
    for D in (1, 2, 6, 11):
        q = random_points(2, 19, D=D, device=device, seed=D)
        r = random_points(2, 50, D=D, device=device, seed=D + 100)
        for k in (4, 33, 64):
            d, i = knn(q, r, k)
            dr, ir = R.knn(q.cpu(), r.cpu(), k)
            assert torch.equal(i.cpu(), ir), (D, k)
            assert torch.equal(d.cpu(), dr), (D, k)


@pytest.mark.parametrize("device", DEVICES)
def test_ties_go_to_smaller_index(device):
    r = torch.tensor([[[2.0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, 0, 1]]], device=device)
    q = torch.zeros(1, 1, 3, device=device)
    d, i = knn(q, r, 3)
    assert i.tolist() == [[[1, 2, 3]]] and d.tolist() == [[[1.0, 1.0, 1.0]]]
    # duplicates in ref
    r2 = torch.tensor([[[1.0, 0, 0], [1, 0, 0], [1, 0, 0]]], device=device)
    assert knn(q, r2, 2)[1].tolist() == [[[0, 1]]]


@pytest.mark.parametrize("device", DEVICES)
def test_non_contiguous(device):
    q = random_points(2, 17, device=device, seed=3)
    r = random_points(2, 29, device=device, seed=4)
    d, i = knn(non_contiguous(q), non_contiguous(r), 5)
    dr, ir = R.knn(q.cpu(), r.cpu(), 5)
    assert torch.equal(i.cpu(), ir) and torch.equal(d.cpu(), dr)


@pytest.mark.parametrize("device", DEVICES)
def test_non_finite_points(device):
    """Documented behaviour: NaN/Inf refs are never neighbours, NaN queries get only padding."""
    q = random_points(1, 4, device=device, seed=5)
    r = random_points(1, 10, device=device, seed=6)
    r[0, 2, 0] = float("nan")
    r[0, 7, 2] = float("-inf")
    q[0, 1, 1] = float("nan")
    d, i = knn(q, r, 10)
    dr, ir = R.knn(q.cpu(), r.cpu(), 10)
    assert torch.equal(i.cpu(), ir) and torch.equal(d.cpu(), dr)
    assert not ((i == 2) | (i == 7)).any()
    assert (i[0, 0, 8:] == -1).all() and (i[0, 1] == -1).all()


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_cuda_graph_capture_and_replay():
    q = random_points(8, 256, device="cuda", seed=19)
    r = random_points(8, 256, device="cuda", seed=20)
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    g = torch.cuda.CUDAGraph()
    with torch.cuda.stream(s):
        knn(q, r, 16)
        with torch.cuda.graph(g):
            d, i = knn(q, r, 16)
    torch.cuda.current_stream().wait_stream(s)
    q2 = random_points(8, 256, device="cuda", seed=21)
    q.copy_(q2)
    g.replay()
    torch.cuda.synchronize()
    dr, ir = R.knn(q2.cpu(), r.cpu(), 16)
    assert torch.equal(i.cpu(), ir) and torch.equal(d.cpu(), dr)


@pytest.mark.parametrize("B, M, N", [(0, 3, 4), (2, 0, 4), (2, 3, 0), (0, 0, 0)])
def test_reference_empty_inputs_match_op(B, M, N):
    # The reference raised on every empty size (torch.gather into N = 0, reshape(B, -1) of 0 elements).
    q, r = torch.randn(B, M, 3, requires_grad=True), torch.randn(B, N, 3, requires_grad=True)
    d, i = knn(q, r, 2)
    dr, ir = R.knn(q, r, 2)
    assert torch.equal(i, ir) and torch.equal(d, dr)
    g = torch.autograd.grad(dr.sum(), (q, r), allow_unused=True)
    assert all(x is None or x.shape == y.shape for x, y in zip(g, (q, r)))


def test_reference_nan_query_gets_zero_gradient():
    # "padded slots get no gradient": a non-finite query is all padding, so its gradient is 0 (the
    # reference's recomputed distance was NaN there, and 0 * NaN leaked into the gradient).
    q = torch.randn(1, 3, 3)
    q[0, 1, 2] = float("nan")
    r = torch.randn(1, 5, 3)
    grads = []
    for fn in (knn, R.knn):
        qq, rr = q.clone().requires_grad_(), r.clone().requires_grad_()
        d, _ = fn(qq, rr, 2)
        grads.append(torch.autograd.grad(d, (qq, rr), torch.ones_like(d)))
    for a, b in zip(*grads):
        assert not b.isnan().any()
        torch.testing.assert_close(a, b)


class TestBadInput:
    @pytest.mark.parametrize("impl", ["op", "reference", "compile"])
    def test_zero_point_dimension(self, impl):
        # D = 0 crashed the kernels (the distance sum reads coordinate 0); the fake kernel let it through.
        fn = {"op": knn, "reference": R.knn,
              "compile": torch.compile(knn, fullgraph=True, backend="aot_eager", dynamic=False)}[impl]
        with pytest.raises(expected_error(impl), match=r"query: expected at least one coordinate per point \(D >= 1\)"):
            fn(torch.randn(1, 1, 0), torch.randn(1, 1, 0), 1)
        with pytest.raises(expected_error(impl), match=r"ref: expected at least one coordinate"):
            fn(torch.randn(1, 2, 3), torch.randn(1, 4, 0), 2)

    @pytest.mark.parametrize("impl", ["op", "reference", "compile"])
    def test_k_too_large_names_k_and_the_output(self, impl):
        fn = {"op": knn, "reference": R.knn,
              "compile": torch.compile(knn, fullgraph=True, backend="aot_eager", dynamic=False)}[impl]
        # k past the kernels' int32 slot counter (this was an allocator error naming nothing)
        with pytest.raises(expected_error(impl), match=r"k: must be < 2\^31 .*got 1099511627776 \(output shape \[1, 1, "):
            fn(torch.randn(1, 1, 3), torch.randn(1, 1, 3), 2 ** 40)
        # an output [B, M, k] past int64's element count (expanded inputs make B * M that large)
        q = torch.randn(1, 1, 1).expand(2 ** 40, 2 ** 20, 1)
        with pytest.raises(expected_error(impl), match=r"k: the output of shape \[1099511627776, 1048576, 2147483647\] for k"):
            fn(q, q, 2 ** 31 - 1)

    def test_k_output_that_cannot_be_allocated_names_k(self):
        # k < 2^31 but B * M * k * 12 bytes far beyond any memory: the allocator's failure, named.
        q = torch.randn(1, 3, 3).expand(2 ** 20, 3, 3)
        with pytest.raises(RuntimeError, match=r"k: cannot allocate the output of shape \[1048576, 3, 2147483647\]"):
            knn(q, q, 2 ** 31 - 1)

    @pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
    def test_devices_differ(self):
        with pytest.raises(ValueError, match="ref"):
            knn(torch.randn(1, 5, 3, device="cuda"), torch.randn(1, 5, 3), 2)

    def test_cuda_tensor_on_cpu_only_build(self, monkeypatch):
        # Any build: pretend the kernels lack CUDA and check the sentence a CUDA tensor then gets.
        from fourdrvo_ops import _loader

        monkeypatch.setattr(_loader, "_HAS_CUDA_KERNELS", False)

        class T:
            is_cuda = True

        with pytest.raises(RuntimeError, match="no CUDA kernels"):
            _loader.require_kernels(T(), "knn")
