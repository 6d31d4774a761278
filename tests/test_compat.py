"""The drop-in faces: fourdrvo_ops.compat.pytorch3d against pytorch3d's documented semantics (hand-
computed cases and a brute-force oracle written from its docstrings), fourdrvo_ops.compat.torch_cluster
against a brute-force oracle of torch_cluster's layout and, where it is installed, torch_cluster itself."""
import pytest
import torch

from fourdrvo_ops.compat import pytorch3d as p3d
from fourdrvo_ops.compat import torch_cluster as tc

from helpers import random_points

# ---- oracles written from the libraries' documented semantics ---------------------------------------


def brute_knn_points(p1, p2, l1, l2, K):
    """pytorch3d.ops.knn_points as documented: K nearest of p2[n, :l2] for p1[n, i < l1], ascending,
    ties to the smaller index; 0 (index and distance) in slots >= l2 and for padded queries."""
    N, P1, _ = p1.shape
    dists = torch.zeros(N, P1, K, dtype=torch.float64)
    idx = torch.zeros(N, P1, K, dtype=torch.int64)
    for n in range(N):
        for i in range(int(l1[n])):
            d = ((p1[n, i].double() - p2[n, :int(l2[n])].double()) ** 2).sum(-1)
            order = sorted(range(len(d)), key=lambda j: (float(d[j]), j))[:K]
            idx[n, i, :len(order)] = torch.tensor(order, dtype=torch.int64)
            dists[n, i, :len(order)] = d[order]
    return dists, idx


def brute_fps(points, n, k, start=0):
    """Farthest point sampling of points[:n] (k samples, ties to the smaller index)."""
    pts = points[:n].double()
    chosen = [start]
    best = ((pts - pts[start]) ** 2).sum(-1)
    while len(chosen) < min(k, n):
        nxt = int(torch.argmax(best))  # argmax returns the first maximum
        chosen.append(nxt)
        best = torch.minimum(best, ((pts - pts[nxt]) ** 2).sum(-1))
    return chosen


# ---- pytorch3d -----------------------------------------------------------------------------------


def test_knn_points_hand_computed():
    p2 = torch.tensor([[[0.0], [1.0], [3.0], [7.0]]])  # 1-D points keep the distances readable
    p1 = torch.tensor([[[2.9], [0.4]]])
    out = p3d.knn_points(p1, p2, K=2, return_nn=True)
    assert type(out).__name__ == "KNN" and out._fields == ("dists", "idx", "knn")
    assert out.idx.tolist() == [[[2, 1], [0, 1]]]
    assert torch.allclose(out.dists, torch.tensor([[[0.01, 3.61], [0.16, 0.36]]]))
    assert out.knn.tolist() == [[[[3.0], [1.0]], [[0.0], [1.0]]]]
    assert p3d.knn_points(p1, p2, K=2).knn is None


def test_knn_points_padding_is_pytorch3ds_zeros():
    p2 = torch.tensor([[[0.0], [1.0], [3.0], [7.0]]])
    p1 = torch.tensor([[[2.9], [0.4]]])
    out = p3d.knn_points(p1, p2, torch.tensor([1]), torch.tensor([2]), K=3, return_nn=True)
    # query 0 sees only p2[:2]: slot 2 is padding; query 1 is a padded query: all zeros
    assert out.idx.tolist() == [[[1, 0, 0], [0, 0, 0]]]
    assert torch.allclose(out.dists, torch.tensor([[[3.61, 8.41, 0.0], [0.0, 0.0, 0.0]]]))
    # knn_gather(p2, idx, lengths2): slots >= lengths2 zeroed; a padded query's slots < lengths2 read p2[0]
    assert out.knn.tolist() == [[[[1.0], [0.0], [0.0]], [[0.0], [0.0], [0.0]]]]


@pytest.mark.parametrize("K", [1, 4, 9])
def test_knn_points_matches_brute_force(K):
    p1 = random_points(3, 23, seed=3)
    p2 = random_points(3, 31, seed=4)
    l1, l2 = torch.tensor([23, 10, 0]), torch.tensor([31, 6, 5])
    out = p3d.knn_points(p1, p2, l1, l2, K=K, return_nn=True)
    d_ref, i_ref = brute_knn_points(p1, p2, l1, l2, K)
    assert torch.equal(out.idx, i_ref)
    assert torch.allclose(out.dists.double(), d_ref, rtol=1e-5, atol=1e-4)
    assert torch.equal(out.knn, p3d.knn_gather(p2, out.idx, l2))


def test_knn_points_gradients_flow_to_both_clouds():
    p1 = random_points(2, 8, seed=5, dtype=torch.float64).requires_grad_()
    p2 = random_points(2, 12, seed=6, dtype=torch.float64).requires_grad_()
    out = p3d.knn_points(p1, p2, K=3)
    out.dists.sum().backward()
    nb = p2.detach()[torch.arange(2)[:, None, None], out.idx]  # [2, 8, 3, 3]
    assert torch.allclose(p1.grad, (2 * (p1.detach()[:, :, None] - nb)).sum(2))
    assert p2.grad.abs().sum() > 0


def test_knn_gather_zeroes_slots_beyond_lengths():
    x = torch.arange(12.0).reshape(2, 3, 2)
    idx = torch.tensor([[[2, 0]], [[1, 0]]])
    assert p3d.knn_gather(x, idx).tolist() == [[[[4.0, 5.0], [0.0, 1.0]]], [[[8.0, 9.0], [6.0, 7.0]]]]
    assert p3d.knn_gather(x, idx, torch.tensor([3, 1])).tolist() == [[[[4.0, 5.0], [0.0, 1.0]]],
                                                                     [[[8.0, 9.0], [0.0, 0.0]]]]


def test_sample_farthest_points_hand_computed():
    pts = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [5.0, 0.0]]])
    sel, idx = p3d.sample_farthest_points(pts, K=3)
    assert idx.tolist() == [[0, 2, 3]] and sel.tolist() == [[[0.0, 0.0], [10.0, 0.0], [5.0, 0.0]]]


def test_sample_farthest_points_per_cloud_k_and_padding():
    pts = random_points(3, 20, seed=7, dtype=torch.float64)
    lengths = torch.tensor([20, 4, 9])
    sel, idx = p3d.sample_farthest_points(pts, lengths, K=torch.tensor([6, 6, 2]))
    assert idx.shape == (3, 6) and sel.shape == (3, 6, 3) and sel.dtype == torch.float32  # pytorch3d samples in float32
    assert idx[0].tolist() == brute_fps(pts[0].float(), 20, 6)
    assert idx[1].tolist() == brute_fps(pts[1].float(), 4, 6) + [-1, -1]  # fewer points than K
    assert idx[2].tolist() == brute_fps(pts[2].float(), 9, 2) + [-1] * 4  # K[n] < max K
    assert (sel[1, 4:] == 0).all() and (sel[2, 2:] == 0).all()
    assert torch.equal(sel[0], pts[0].float()[idx[0]])
    assert p3d.sample_farthest_points(pts, lengths, K=[6, 6, 2])[1].tolist() == idx.tolist()


def test_sample_farthest_points_random_start_stays_in_the_cloud():
    pts = random_points(2, 30, seed=8)
    lengths = torch.tensor([30, 3])
    torch.manual_seed(1)
    starts = set()
    for _ in range(20):
        _, idx = p3d.sample_farthest_points(pts, lengths, K=3, random_start_point=True)
        assert sorted(idx[1].tolist()) == [0, 1, 2]  # all of a 3-point cloud, whatever the start
        assert idx[0].tolist() == brute_fps(pts[0], 30, 3, start=int(idx[0, 0]))
        starts.add(int(idx[0, 0]))
    assert len(starts) > 1


def test_ball_query_first_k_in_index_order():
    p2 = torch.tensor([[[0.0], [5.0], [0.3], [0.1], [0.25], [0.2]]])
    p1 = torch.tensor([[[0.0], [9.0]]])
    out = p3d.ball_query(p1, p2, K=3, radius=0.26)
    # inside (d^2 < 0.26^2 = 0.0676): 0, 3, 4, 5 (not 2: 0.09) -> the first three by index: 0, 3, 4;
    # nothing lies within 0.26 of 9.0
    assert out.idx.tolist() == [[[0, 3, 4], [-1, -1, -1]]]
    assert torch.allclose(out.dists, torch.tensor([[[0.0, 0.01, 0.0625], [0.0, 0.0, 0.0]]]))
    assert torch.equal(out.knn, p2[0, [0, 3, 4, 0, 0, 0]].reshape(1, 2, 3, 1) * torch.tensor([1.0, 1, 1, 0, 0, 0]).reshape(1, 2, 3, 1))


def test_ball_query_matches_brute_force_with_padding():
    p1 = random_points(2, 15, seed=9, scale=1.0)
    p2 = random_points(2, 40, seed=10, scale=1.0)
    l1, l2 = torch.tensor([15, 7]), torch.tensor([40, 11])
    r, K = 0.9, 5
    out = p3d.ball_query(p1, p2, l1, l2, K=K, radius=r)
    for n in range(2):
        for i in range(15):
            if i >= int(l1[n]):
                assert (out.idx[n, i] == -1).all() and (out.dists[n, i] == 0).all()
                continue
            d = ((p1[n, i] - p2[n, :int(l2[n])]) ** 2).sum(-1)
            want = [j for j in range(int(l2[n])) if float(d[j]) < r * r][:K]
            assert out.idx[n, i].tolist() == want + [-1] * (K - len(want))
            assert torch.allclose(out.dists[n, i, :len(want)], d[want], atol=1e-5)


def test_pytorch3d_face_bad_input_names_the_argument():
    p = torch.zeros(2, 5, 3)
    with pytest.raises(ValueError, match="norm"):
        p3d.knn_points(p, p, norm=1)
    with pytest.raises(ValueError, match="lengths2"):
        p3d.knn_points(p, p, lengths2=torch.tensor([5]))
    with pytest.raises(ValueError, match="batch dimension"):
        p3d.knn_points(p, torch.zeros(3, 5, 3))
    with pytest.raises(ValueError, match="K"):
        p3d.sample_farthest_points(p, K=[1, 2, 3])


# ---- torch_cluster -------------------------------------------------------------------------------


def flat_batch(sizes, seed, D=3):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(sum(sizes), D, generator=g, dtype=torch.float64).float()
    batch = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes))
    return x, batch


def brute_cluster_knn(x, y, k, bx, by):
    rows, cols = [], []
    for i in range(y.shape[0]):
        cand = [j for j in range(x.shape[0]) if int(bx[j]) == int(by[i])]
        d = {j: float(((y[i].double() - x[j].double()) ** 2).sum()) for j in cand}
        for j in sorted(cand, key=lambda j: (d[j], j))[:k]:
            rows.append(i)
            cols.append(j)
    return torch.tensor([rows, cols], dtype=torch.int64).reshape(2, -1)


def test_cluster_fps_hand_computed():
    x = torch.tensor([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.1, 1.0], [0.0, 0.0], [3.0, 0.0]])
    batch = torch.tensor([0, 0, 0, 0, 1, 1])
    # example 0: start 0, farthest is 3 ((2.1, 2) away); example 1: ceil(0.5 * 2) = 1 sample, its first point
    assert tc.fps(x, batch, ratio=0.5, random_start=False).tolist() == [0, 3, 4]


@pytest.mark.parametrize("ratio", [0.25, 0.5, 1.0])
def test_cluster_fps_matches_brute_force(ratio):
    sizes = [17, 1, 30, 8]
    x, batch = flat_batch(sizes, seed=11)
    out = tc.fps(x, batch, ratio=ratio, random_start=False)
    want, off = [], 0
    for n in sizes:
        k = int(torch.ceil(torch.tensor(n * ratio)))
        want += [off + j for j in brute_fps(x[off:off + n], n, k)]
        off += n
    assert out.tolist() == want


def test_cluster_fps_per_example_ratio_and_random_start():
    x, batch = flat_batch([10, 20], seed=12)
    out = tc.fps(x, batch, ratio=torch.tensor([0.2, 0.5]), random_start=False)
    assert len(out) == 2 + 10 and (out[:2] < 10).all() and (out[2:] >= 10).all()
    starts = {int(tc.fps(x, batch, ratio=0.3)[0]) for _ in range(20)}
    assert len(starts) > 1 and all(s < 10 for s in starts)


@pytest.mark.parametrize("k", [1, 3, 12])
def test_cluster_knn_matches_brute_force(k):
    x, bx = flat_batch([9, 4, 15], seed=13)
    y, by = flat_batch([5, 3, 7], seed=14)
    out = tc.knn(x, y, k, bx, by)
    assert torch.equal(out, brute_cluster_knn(x, y, k, bx, by))


def test_cluster_knn_without_batch_and_cosine():
    x, _ = flat_batch([25], seed=15)
    y, _ = flat_batch([6], seed=16)
    assert torch.equal(tc.knn(x, y, 4), brute_cluster_knn(x, y, 4, torch.zeros(25), torch.zeros(6)))
    cos = tc.knn(x, y, 3, cosine=True)
    sim = torch.nn.functional.normalize(y, dim=1) @ torch.nn.functional.normalize(x, dim=1).T
    assert torch.equal(cos[1].reshape(6, 3), sim.topk(3, dim=1).indices)


def test_cluster_face_bad_input_names_the_argument():
    x = torch.zeros(4, 3)
    with pytest.raises(ValueError, match="batch_x.*sorted"):
        tc.knn(x, x, 2, torch.tensor([1, 0, 0, 0]), torch.zeros(4, dtype=torch.int64))
    with pytest.raises(ValueError, match="ratio"):
        tc.fps(x, ratio=0.0)
    with pytest.raises(ValueError, match="batch"):
        tc.fps(x, torch.zeros(3, dtype=torch.int64))
    with pytest.raises(ValueError, match="batch_size"):
        tc.fps(x, torch.tensor([0, 0, 1, 2]), batch_size=2)


def test_cluster_batch_size_and_empty_examples():
    x, bx = flat_batch([5, 0, 6], seed=19)  # example 1 has no points
    y, by = flat_batch([2, 3, 1], seed=20)
    bx = torch.tensor([0] * 5 + [2] * 6)
    out = tc.knn(x, y, 2, bx, by, batch_size=3)
    assert not (out[0][:, None] == torch.tensor([2, 3, 4])).any()  # example 1's queries: no references
    assert torch.equal(out, brute_cluster_knn(x, y, 2, bx, by))
    idx = tc.fps(x, bx, ratio=0.5, random_start=False, batch_size=3)
    assert len(idx) == 3 + 3 and (idx[:3] < 5).all() and (idx[3:] >= 5).all()


# ---- against torch_cluster itself (skipped where it is not installed) -------------------------------


def test_cluster_faces_agree_with_torch_cluster():
    torch_cluster = pytest.importorskip("torch_cluster")
    x, bx = flat_batch([40, 7, 64], seed=17)
    y, by = flat_batch([11, 3, 20], seed=18)
    for ratio in (0.1, 0.5, 0.9):
        ours = tc.fps(x, bx, ratio=ratio, random_start=False)
        theirs = torch_cluster.fps(x, bx, ratio=ratio, random_start=False)
        assert torch.equal(ours, theirs), ratio
    for k in (1, 5, 9):
        ours = tc.knn(x, y, k, bx, by)
        theirs = torch_cluster.knn(x, y, k, bx, by)
        assert ours.shape == theirs.shape and torch.equal(ours[0], theirs[0]), k
        # torch_cluster's CPU order within one query's neighbours is its search's; compare them as sets
        # (a query of an example with fewer than k points has fewer edges: key the edges by (row, col))
        key = lambda e: (e[0] * len(x) + e[1]).sort().values  # noqa: E731
        assert torch.equal(key(ours), key(theirs)), k
