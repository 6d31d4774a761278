"""The CUDA grid search of knn (csrc/cuda/knn.cu, D = 3, k <= 32, clouds of at least kGridMinRefs =
6144 references) returns exactly what the CPU returns, bit for bit, on the inputs that break spatial
pruning (the clouds of test_knn_cpu_paths.py: clustered, lattice points on cell edges that tie,
duplicates, flat and collinear clouds), with padding, NaN/Inf points, queries far outside, huge and
tiny coordinates and half-precision input; and the CPU itself agrees with the reference there."""
import pytest
import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R

from conftest import CUDA
from helpers import random_points
from test_knn_cpu_paths import CLOUDS, clustered, lattice, lattice_with_non_finite

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not CUDA, reason="needs a CUDA device")]

knn = fourdrvo_ops.knn
N_GRID = 6500  # above the CUDA grid's switch (kGridMinRefs)


def assert_cuda_equals_cpu(q, r, k, ql=None, rl=None):
    d, i = knn(q, r, k, ql, rl)
    dev = [None if t is None else t.cuda() for t in (q, r, ql, rl)]
    dc, ic = knn(dev[0], dev[1], k, dev[2], dev[3])
    assert torch.equal(ic.cpu(), i), f"indices differ in {(ic.cpu() != i).sum().item()} slots"
    assert torch.equal(dc.cpu(), d)
    return d, i


@pytest.mark.parametrize("cloud", sorted(CLOUDS))
@pytest.mark.parametrize("k", [1, 5, 16, 32])
def test_cuda_grid_equals_cpu(cloud, k):
    r = CLOUDS[cloud](2, N_GRID, 1)
    q = torch.cat([CLOUDS[cloud](2, 400, 2), r[:, :200]], 1)  # new points and points of ref itself
    assert_cuda_equals_cpu(q, r, k)


def test_cuda_grid_equals_reference():
    r = lattice(1, N_GRID, 3)
    q = lattice(1, 300, 4)
    d, i = assert_cuda_equals_cpu(q, r, 16)
    dr, ir = R.knn(q, r, 16)
    assert torch.equal(i, ir) and torch.equal(d, dr)


def test_cuda_grid_queries_far_outside_the_references():
    r = random_points(2, N_GRID, seed=5)
    q = random_points(2, 200, seed=6) * 100 + torch.tensor([500.0, -300.0, 40.0])
    assert_cuda_equals_cpu(q, r, 16)


def test_cuda_grid_lengths_and_k_beyond_valid_refs():
    """Padded queries, a non-finite query, a cloud with fewer valid references than k and one with
    none: their rows come out as padding."""
    r = clustered(3, N_GRID, 7)
    q = random_points(3, 150, seed=8) * 5
    q[0, 3] = float("nan")
    ql = torch.tensor([150, 40, 0])
    rl = torch.tensor([N_GRID, 20, 0])  # cloud 1: fewer valid refs than k; cloud 2: none
    d, i = assert_cuda_equals_cpu(q, r, 32, ql, rl)
    assert (i[1, :40, 20:] == -1).all() and (i[1, :40, :20] >= 0).all() and (i[1, 40:] == -1).all()
    assert (i[2] == -1).all() and torch.isinf(d[2]).all() and (i[0, 3] == -1).all()


def test_cuda_grid_non_finite_points():
    q, r = lattice_with_non_finite(N_GRID, 9)
    d, i = assert_cuda_equals_cpu(q, r, 16)
    assert (i[0, 5] == -1).all() and (i[1, 6] == -1).all()


def test_cuda_grid_all_refs_identical_or_non_finite():
    r = torch.full((2, N_GRID, 3), 2.5)
    r[1] = float("nan")
    assert_cuda_equals_cpu(random_points(2, 50, seed=12), r, 8)


def test_cuda_grid_huge_and_tiny_coordinates():
    assert_cuda_equals_cpu(random_points(1, 60, seed=13) * 1e37, random_points(1, N_GRID, seed=14) * 1e37, 16)
    assert_cuda_equals_cpu(random_points(1, 60, seed=15) * 1e-20, random_points(1, N_GRID, seed=16) * 1e-20, 16)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_cuda_grid_half_precision(dtype):
    r = random_points(2, N_GRID, seed=17).to(dtype)
    q = random_points(2, 100, seed=18).to(dtype)
    assert_cuda_equals_cpu(q, r, 16)


def test_cuda_grid_and_brute_force_agree_across_the_switch():
    """The same queries against clouds just below and just above the switch (brute force, grid)."""
    r = lattice(2, 6300, 19)
    q = lattice(2, 90, 20)
    for n in (6000, 6143, 6144, 6300):
        assert_cuda_equals_cpu(q, r[:, :n].contiguous(), 12)


def test_cuda_grid_gradient_equals_cpu():
    r = random_points(1, N_GRID, seed=21)
    q = random_points(1, 64, seed=22)
    grads = []
    for dev in ("cpu", "cuda"):
        qq, rr = q.to(dev).requires_grad_(), r.to(dev).requires_grad_()
        d, _ = knn(qq, rr, 8)
        gq, gr = torch.autograd.grad(d.sum(), [qq, rr])
        grads.append((gq.cpu(), gr.cpu()))
    torch.testing.assert_close(grads[0], grads[1])


def test_cuda_grid_graph_capture_and_replay():
    q = random_points(4, 512, device="cuda", seed=23)
    r = random_points(4, N_GRID, device="cuda", seed=24)
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    g = torch.cuda.CUDAGraph()
    with torch.cuda.stream(s):
        knn(q, r, 16)  # warm-up outside the capture
        with torch.cuda.graph(g):
            d, i = knn(q, r, 16)
    torch.cuda.current_stream().wait_stream(s)
    q.copy_(random_points(4, 512, device="cuda", seed=25))
    r.copy_(random_points(4, N_GRID, device="cuda", seed=26))
    g.replay()
    torch.cuda.synchronize()
    de, ie = knn(q, r, 16)
    assert torch.equal(i, ie) and torch.equal(d, de)
