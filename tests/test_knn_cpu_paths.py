"""The CPU's fast paths of knn (uniform grid) and furthest_point_sample (bucket tree) return exactly
what the brute force does: the reference's indices and distances, bit for bit, on the inputs that
break spatial pruning (clustered, duplicate, lattice points that sit on cell edges and tie, flat
and collinear clouds, queries far outside the references, padding, k beyond the valid points,
NaN/Inf points). The sizes are above the CPU's switch to those paths (csrc/cpu/knn.cpp
kKnnGridMinRefs, csrc/cpu/fps.cpp kFpsTreeMinPoints) and small enough for the reference."""
import pytest
import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R

from helpers import random_points

knn = fourdrvo_ops.knn
fps = fourdrvo_ops.furthest_point_sample

N_LARGE = 1200  # references / points per cloud: well above both switches, cheap for the reference


def clustered(B, N, seed, spread=0.01):
    """Tight clusters of very different sizes plus a few far outliers."""
    g = torch.Generator().manual_seed(seed)
    centres = torch.randn(B, 5, 3, generator=g, dtype=torch.float64) * 50
    which = torch.multinomial(torch.tensor([0.6, 0.25, 0.1, 0.04, 0.01]), B * N, replacement=True,
                              generator=g).view(B, N)
    p = centres.gather(1, which[..., None].expand(B, N, 3)) + torch.randn(B, N, 3, generator=g,
                                                                       dtype=torch.float64) * spread
    p[:, :3] = torch.tensor([[1e3, 0, 0], [0, -1e3, 0], [0, 0, 1e4]], dtype=torch.float64)
    return p.float()


def lattice(B, N, seed, step=0.5):
    """Integer-lattice points (many exactly equal distances, points exactly on cell edges)."""
    g = torch.Generator().manual_seed(seed)
    return torch.randint(-6, 7, (B, N, 3), generator=g).float() * step


def lattice_with_non_finite(N, seed):
    """Two lattice clouds with 5 % NaN coordinates and single +-inf ones, and two random query
    clouds (120 points) with a NaN query (cloud 0, row 5) and an inf one (cloud 1, row 6)."""
    r = lattice(2, N, seed)
    q = random_points(2, 120, seed=seed + 1)
    g = torch.Generator().manual_seed(seed + 2)
    r[torch.rand(r.shape, generator=g) < 0.05] = float("nan")
    r[0, 10, 1] = float("inf")
    r[1, 11, 0] = -float("inf")
    q[0, 5, 2] = float("nan")
    q[1, 6, 0] = float("inf")
    return q, r


def flat(B, N, seed):
    p = random_points(B, N, seed=seed)
    p[..., 2] = 0.0
    return p


def line(B, N, seed):
    p = random_points(B, N, seed=seed)
    p[..., 1:] = 3.0
    return p


def duplicates(B, N, seed):
    """Every point repeated: ties that only the index can break."""
    p = random_points(B, N // 4, seed=seed)
    return p.repeat_interleave(4, dim=1)[:, :N].contiguous()


CLOUDS = {"gaussian": lambda B, N, s: random_points(B, N, seed=s), "clustered": clustered, "lattice": lattice,
          "flat": flat, "line": line, "duplicates": duplicates}


def assert_knn_equal(q, r, k, ql=None, rl=None):
    d, i = knn(q, r, k, ql, rl)
    dr, ir = R.knn(q, r, k, ql, rl)
    assert torch.equal(i, ir)
    assert torch.equal(d, dr)


@pytest.mark.parametrize("cloud", sorted(CLOUDS))
@pytest.mark.parametrize("k", [1, 16, 20])
def test_knn_grid_path_equals_reference(cloud, k):
    r = CLOUDS[cloud](2, N_LARGE, 1)
    q = torch.cat([CLOUDS[cloud](2, 300, 2), r[:, :100]], 1)  # new points and points of ref itself
    assert_knn_equal(q, r, k)


@pytest.mark.parametrize("cloud", sorted(CLOUDS))
@pytest.mark.parametrize("k", [1, 16, 20, 32])
def test_knn_brute_force_path_equals_reference(cloud, k):
    """Radar size (below the grid's switch): each query starts from the bound its predecessor's
    neighbours give, which ties (lattice, duplicates) sit exactly on; k = 20 keeps a heap, the
    others a sorted array."""
    r = CLOUDS[cloud](2, 256, 3)
    q = torch.cat([CLOUDS[cloud](2, 200, 4), r[:, :56]], 1)
    assert_knn_equal(q, r, k)
    assert_knn_equal(q, r, k, torch.tensor([256, 130]), torch.tensor([256, 40]))


def test_knn_grid_queries_far_outside_the_references():
    r = random_points(2, N_LARGE, seed=3)
    q = random_points(2, 200, seed=4) * 100 + torch.tensor([500.0, -300.0, 40.0])
    assert_knn_equal(q, r, 16)


def test_knn_grid_lengths_padding_and_k_beyond_valid_refs():
    r = clustered(3, N_LARGE, 5)
    q = random_points(3, 150, seed=6) * 5
    ql = torch.tensor([150, 40, 0])
    rl = torch.tensor([N_LARGE, 37, 0])  # cloud 1: fewer valid refs than k; cloud 2: none
    d, i = knn(q, r, 64, ql, rl)
    assert_knn_equal(q, r, 64, ql, rl)
    assert (i[1, :40, 37:] == -1).all() and (i[1, :40, :37] >= 0).all() and (i[1, 40:] == -1).all()
    assert (i[2] == -1).all() and torch.isinf(d[2]).all()


def test_knn_grid_non_finite_points():
    q, r = lattice_with_non_finite(N_LARGE, 7)
    d, i = knn(q, r, 16)
    assert_knn_equal(q, r, 16)
    bad = ~torch.isfinite(r).all(-1)
    for b in range(2):
        assert not bad[b][i[b][i[b] >= 0]].any()
    assert (i[0, 5] == -1).all() and (i[1, 6] == -1).all()


def test_knn_grid_all_refs_identical_and_all_non_finite():
    r = torch.full((2, N_LARGE, 3), 2.5)
    r[1] = float("nan")
    q = random_points(2, 50, seed=10)
    assert_knn_equal(q, r, 8)


def test_knn_grid_huge_and_tiny_coordinates():
    """Distances that overflow to inf are no neighbours, as in the brute force; tiny ones keep order."""
    big = random_points(1, N_LARGE, seed=11) * 1e37
    assert_knn_equal(random_points(1, 60, seed=12) * 1e37, big, 16)
    tiny = random_points(1, N_LARGE, seed=13) * 1e-20
    assert_knn_equal(random_points(1, 60, seed=14) * 1e-20, tiny, 16)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.bfloat16])
def test_knn_grid_other_dtypes(dtype):
    r = random_points(2, N_LARGE, seed=15).to(dtype)
    q = random_points(2, 100, seed=16).to(dtype)
    assert_knn_equal(q, r, 16)


def test_knn_grid_and_brute_force_agree_across_the_switch():
    """The same queries against a cloud just below and just above the grid's size threshold."""
    r = lattice(2, 400, 17)
    q = lattice(2, 90, 18)
    for n in (100, 191, 192, 193, 400):
        assert_knn_equal(q, r[:, :n].contiguous(), 12)


@pytest.mark.parametrize("cloud", sorted(CLOUDS))
def test_fps_tree_path_equals_reference(cloud):
    p = CLOUDS[cloud](2, N_LARGE, 20)
    assert torch.equal(fps(p, 150), R.furthest_point_sample(p, 150))


def test_fps_tree_lengths_start_and_k_beyond_points():
    p = clustered(3, N_LARGE, 21)
    lengths = torch.tensor([N_LARGE, 700, 0])
    start = torch.tensor([17, 699, 0])
    out = fps(p, 800, lengths, start)
    assert torch.equal(out, R.furthest_point_sample(p, 800, lengths, start))
    assert out[:, 0].tolist() == [17, 699, -1]
    assert (out[1, 700:] == -1).all() and (out[2] == -1).all()


def test_fps_tree_every_point_and_duplicates_repeat():
    p = duplicates(1, 600, 22)
    out = fps(p, 600)
    assert torch.equal(out, R.furthest_point_sample(p, 600))
    assert len(set(out[0].tolist())) == 150  # 150 distinct points, then the smallest index repeats


def test_fps_tree_non_finite_points_and_start():
    p = lattice(2, N_LARGE, 23)
    g = torch.Generator().manual_seed(24)
    p[torch.rand(p.shape, generator=g) < 0.03] = float("nan")
    p[0, 0, 0] = float("inf")
    p[1, 5] = float("nan")
    start = torch.tensor([0, 5])  # non-finite start points
    assert torch.equal(fps(p, 200, None, start), R.furthest_point_sample(p, 200, None, start))
    allbad = torch.full((1, 700, 3), float("nan"))
    assert torch.equal(fps(allbad, 5), R.furthest_point_sample(allbad, 5))


def test_fps_tree_huge_coordinates_and_float64():
    p = random_points(1, N_LARGE, seed=25) * 1e37
    assert torch.equal(fps(p, 100), R.furthest_point_sample(p, 100))
    p64 = random_points(2, N_LARGE, seed=26, dtype=torch.float64)
    assert torch.equal(fps(p64, 100), R.furthest_point_sample(p64, 100))
