"""furthest_point_sample: parity with the reference, tie rule, padding, dtypes, compile, bad input."""
import pytest
import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R

from conftest import CUDA, DEVICES
from helpers import expected_error, non_contiguous, random_points
from op_suite import OpSuite

fps = fourdrvo_ops.furthest_point_sample


class TestFps(OpSuite):
    """The shared op checks (tests/ops/op_suite.py) with FPS inputs; indices agree bit for bit."""

    op = torch.ops.fourdrvo.furthest_point_sample.default
    fn = staticmethod(fps)
    ref = staticmethod(R.furthest_point_sample)
    BAD_INPUTS = {
        "wrong_rank": (lambda: (torch.randn(10, 3), 4), ValueError, "points"),
        "integer_coordinates": (lambda: (torch.randint(0, 5, (1, 10, 3)), 4), TypeError, "points"),
        "k_not_positive": (lambda: (torch.randn(1, 10, 3), 0), ValueError, "k"),
        "lengths_above_n": (lambda: (torch.randn(2, 10, 3), 4, torch.tensor([3, 11])), ValueError, "lengths"),
        "lengths_negative": (lambda: (torch.randn(2, 10, 3), 4, torch.tensor([3, -1])), ValueError, "lengths"),
        "lengths_float": (lambda: (torch.randn(2, 10, 3), 4, torch.tensor([3.0, 4.0])), TypeError, "lengths"),
        "lengths_wrong_shape": (lambda: (torch.randn(2, 10, 3), 4, torch.tensor([3, 4, 5])), ValueError, "lengths"),
        "start_idx_out_of_range": (lambda: (torch.randn(1, 10, 3), 4, None, torch.tensor([10])), ValueError,
                                   "start_idx"),
    }

    def reference_inputs(self, device, dtype, case):
        return random_points(3, 97, dtype=dtype, device=device), 24, torch.tensor([97, 40, 5], device=device)

    def check_output(self, out, args, case):
        assert out.dtype == torch.int64 and out.shape == (3, 24)
        assert (out[2, 5:] == -1).all() and (out[2, :5] >= 0).all()

    def opcheck_inputs(self, device, requires_grad, case):
        p = random_points(2, 30, device=device)
        if requires_grad:
            return [(p.requires_grad_(), 8, None, None)]
        return [(p, 8, torch.tensor([30, 11], device=device), None)]

    def compile_case(self, device, case):
        return (lambda x: fps(x, 16)), (random_points(2, 64, device=device),)

    def export_case(self):
        return (lambda x: fps(x, 4)), (random_points(1, 16),)

    def cuda_inputs(self, dtype, case):
        return random_points(4, 1000, dtype=dtype, seed=5), 100

    @pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
    def test_lengths_on_other_device(self):
        with pytest.raises(ValueError, match="lengths"):
            fps(torch.randn(2, 10, 3, device="cuda"), 4, torch.tensor([3, 4]))


@pytest.mark.parametrize("device", DEVICES)
def test_zero_length_cloud_and_k_larger_than_points(device):
    p = random_points(2, 8, device=device)
    out = fps(p, 12, torch.tensor([0, 8], device=device))
    assert (out[0] == -1).all()
    assert sorted(out[1, :8].tolist()) == list(range(8))
    assert (out[1, 8:] == -1).all()


@pytest.mark.parametrize("device", DEVICES)
def test_ties_go_to_smallest_index(device):
    # From the origin, points 1, 2, 3 are equally far (1); after choosing 1, points 2 and 3 are both
    # at distance 1 from the chosen set (3 is 2 away from point 1): the smaller index, 2, comes first.
    p = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0]]], device=device)
    assert fps(p, 4).tolist() == [[0, 1, 2, 3]]
    # Exact duplicates: once all distinct points are taken, the smallest index among equals repeats.
    d = torch.tensor([[[0.0, 0, 0], [0, 0, 0], [5, 0, 0], [5, 0, 0]]], device=device)
    assert fps(d, 4).tolist() == R.furthest_point_sample(d.cpu(), 4).tolist() == [[0, 2, 0, 0]]


@pytest.mark.parametrize("device", DEVICES)
def test_start_idx_and_non_contiguous(device):
    p = random_points(2, 50, device=device)
    start = torch.tensor([7, 49], device=device)
    out = fps(non_contiguous(p), 10, None, start)
    assert out[:, 0].tolist() == [7, 49]
    assert torch.equal(out.cpu(), R.furthest_point_sample(p.cpu(), 10, None, start.cpu()))


@pytest.mark.parametrize("device", DEVICES)
def test_other_dimensions(device):
    for D in (1, 2, 5):
        p = random_points(2, 33, D=D, device=device, seed=D)
        assert torch.equal(fps(p, 9).cpu(), R.furthest_point_sample(p.cpu(), 9))


@pytest.mark.parametrize("device", DEVICES)
def test_non_finite_points_are_skipped(device):
    """Documented behaviour: NaN/Inf points are never chosen while a finite point is left."""
    p = random_points(1, 20, device=device)
    p[0, 3, 1] = float("nan")
    p[0, 11, 0] = float("inf")
    out = fps(p, 20)
    assert torch.equal(out.cpu(), R.furthest_point_sample(p.cpu(), 20))
    first18 = set(out[0, :18].tolist())
    assert 3 not in first18 and 11 not in first18  # the 18 finite points come first


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("B,N,k", [(1, 4096, 300), (1, 20000, 128), (1, 70000, 64), (8, 16384, 64), (3, 2049, 2049)])
def test_cuda_cluster_and_large_paths_equal_cpu(B, N, k):
    """Sizes that select every CUDA plan: CTA clusters of 2..16, all points-per-thread counts."""
    p = random_points(B, N, seed=N)
    lengths = torch.full((B,), N, dtype=torch.int64)
    lengths[-1] = N - 3
    cpu = fps(p, k, lengths)
    gpu = fps(p.cuda(), k, lengths.cuda())
    assert torch.equal(cpu, gpu.cpu())


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("cluster", ["1", "2", "4", "8", "16"])
def test_cuda_every_cluster_size_equals_cpu(monkeypatch, cluster):
    """The kernel's tuning override (benchmarks/fps_cluster_sweep.py): every cluster size, with a
    short last cloud, non-finite points and a start index."""
    p = random_points(2, 8192, seed=31)
    p[0, 17, 2] = float("nan")
    p[1, 4000, 0] = float("inf")
    lengths = torch.tensor([8192, 8000])
    start = torch.tensor([5, 7000])
    monkeypatch.setenv("FOURDRVO_FPS_CLUSTER", cluster)
    gpu = fps(p.cuda(), 700, lengths.cuda(), start.cuda())
    assert torch.equal(fps(p, 700, lengths, start), gpu.cpu())


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("cluster", ["2", "4", "8", "16"])
def test_cuda_short_run_on_every_cluster_size(monkeypatch, cluster):
    """Few samples on every cluster size: short enough for compute-sanitizer's racecheck, which
    instruments every shared-memory access of the cluster's distributed reduction (the case above
    runs for minutes under it)."""
    p = random_points(1, 4096, seed=37)
    monkeypatch.setenv("FOURDRVO_FPS_CLUSTER", cluster)
    gpu = fps(p.cuda(), 12)
    assert torch.equal(fps(p, 12), gpu.cpu())


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_cuda_graph_capture_and_replay():
    p = random_points(8, 256, device="cuda")
    static_out = fps(p, 128)
    g = torch.cuda.CUDAGraph()
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        fps(p, 128)
        with torch.cuda.graph(g):
            static_out = fps(p, 128)
    torch.cuda.current_stream().wait_stream(s)
    new = random_points(8, 256, device="cuda", seed=9)
    p.copy_(new)
    g.replay()
    torch.cuda.synchronize()
    assert torch.equal(static_out.cpu(), R.furthest_point_sample(new.cpu(), 128))


@pytest.mark.parametrize("impl", ["op", "reference", "compile"])
def test_zero_point_dimension_raises(impl):
    # D = 0 crashed the kernel from k = 2 on (the distance sum reads coordinate 0).
    fn = {"op": fps, "reference": R.furthest_point_sample,
          "compile": torch.compile(fps, fullgraph=True, backend="aot_eager", dynamic=False)}[impl]
    with pytest.raises(expected_error(impl), match=r"points: expected at least one coordinate per point \(D >= 1\)"):
        fn(torch.randn(1, 4, 0), 2)


@pytest.mark.parametrize("impl", ["op", "reference"])
def test_k_too_large_names_k(impl):
    fn = {"op": fps, "reference": R.furthest_point_sample}[impl]
    with pytest.raises(expected_error(impl), match=r"k: must be < 2\^31 .*\(output shape \[2, 1099511627776\]\)"):
        fn(torch.randn(2, 4, 3), 2 ** 40)
