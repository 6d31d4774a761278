"""Composites: knn_interpolate and sample_and_group against the reference (values and gradients),
the zero-distance convention of the IDW weights, padding, compile, bad input."""
import pytest
import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R

from conftest import CUDA, DEVICES
from helpers import expected_error, random_points

knn_interpolate = fourdrvo_ops.knn_interpolate
sample_and_group = fourdrvo_ops.sample_and_group


def _feats(B, N, C, device="cpu", dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, N, C, generator=g, dtype=torch.float64).to(dtype).to(device)


def _grads(fn, inputs, go):
    leaves = [t.detach().clone().requires_grad_() for t in inputs]
    out = fn(*leaves)
    return out, torch.autograd.grad(out, leaves, go)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("k", [1, 3, 8])
def test_knn_interpolate_matches_reference(device, dtype, k):
    src = random_points(2, 20, device=device, dtype=dtype, seed=1)
    dst = random_points(2, 13, device=device, dtype=dtype, seed=2)
    feat = _feats(2, 20, 5, device, dtype, seed=3)
    lens = torch.tensor([20, 6], device=device)  # cloud 1 has fewer valid sources than k=8
    go = _feats(2, 13, 5, device, dtype, seed=4)
    out, grads = _grads(lambda s, f, d: knn_interpolate(s, f, d, k, lens), (src, feat, dst), go)
    rout, rgrads = _grads(lambda s, f, d: R.knn_interpolate(s, f, d, k, lens), (src, feat, dst), go)
    tol = dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out, rout, **tol)
    for g, rg, name in zip(grads, rgrads, ("src_xyz", "src_features", "dst_xyz")):
        torch.testing.assert_close(g, rg, **tol, msg=name)
        assert g.abs().sum() > 0, name  # gradient reaches the coordinates too (through the weights)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_knn_interpolate_low_precision(device, dtype):
    src = random_points(2, 30, device=device, seed=5)
    dst = random_points(2, 11, device=device, seed=6)
    feat = _feats(2, 30, 8, device, dtype, seed=7)
    out = knn_interpolate(src, feat, dst)
    assert out.dtype == dtype
    torch.testing.assert_close(out.float(), R.knn_interpolate(src, feat.float(), dst), rtol=2e-2, atol=2e-2)


@pytest.mark.parametrize("device", DEVICES)
def test_knn_interpolate_zero_distance(device):
    """Defined convention: a destination point that coincides with a source point takes (almost
    exactly) that source's features, w = 1/eps dominates; nothing is NaN, gradients are finite."""
    src = random_points(1, 10, device=device, dtype=torch.float64, seed=8)
    feat = _feats(1, 10, 4, device, torch.float64, seed=9)
    dst = torch.cat([src[:, 3:4], src[:, 7:8], random_points(1, 1, device=device, dtype=torch.float64, seed=10)], 1)
    s, f, d = (t.clone().requires_grad_() for t in (src, feat, dst))
    out = knn_interpolate(s, f, d, k=3)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[0, 0], feat[0, 3], rtol=0, atol=1e-4)
    torch.testing.assert_close(out[0, 1], feat[0, 7], rtol=0, atol=1e-4)
    gs, gf, gd = torch.autograd.grad(out.sum(), (s, f, d))
    assert all(torch.isfinite(g).all() for g in (gs, gf, gd))
    assert gf[0, 3].sum() > 0.99 * 4  # almost all of the weight of destination 0
    ref = R.knn_interpolate(src, feat, dst, k=3)
    torch.testing.assert_close(out, ref)
    # all neighbours coincide (duplicate sources): the weights are exactly equal, the output their mean
    dup = src[:, :1].expand(1, 3, 3).contiguous()
    out2 = knn_interpolate(dup, feat[:, :3], src[:, :1], k=3)
    torch.testing.assert_close(out2[0, 0], feat[0, :3].mean(0))
    rs, rf, rd = (t.clone().requires_grad_() for t in (src, feat, dst))
    rg = torch.autograd.grad(R.knn_interpolate(rs, rf, rd, k=3).sum(), (rs, rf, rd))
    for a, b in zip((gs, gf, gd), rg):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("device", DEVICES)
def test_knn_interpolate_all_padding_rows_are_zero(device):
    src = random_points(2, 8, device=device, seed=11)
    dst = random_points(2, 5, device=device, seed=12)
    feat = _feats(2, 8, 3, device, seed=13).requires_grad_()
    out = knn_interpolate(src, feat, dst, 3, torch.tensor([8, 0], device=device))
    assert (out[1] == 0).all() and torch.isfinite(out).all()
    (g,) = torch.autograd.grad(out.sum(), feat)
    assert (g[1] == 0).all() and torch.isfinite(g).all()


@pytest.mark.parametrize("device", DEVICES)
def test_knn_interpolate_gradcheck(device):
    src = random_points(1, 8, device=device, dtype=torch.float64, seed=14).requires_grad_()
    dst = random_points(1, 4, device=device, dtype=torch.float64, seed=15).requires_grad_()
    feat = _feats(1, 8, 2, device, torch.float64, seed=16).requires_grad_()
    assert torch.autograd.gradcheck(lambda s, f, d: knn_interpolate(s, f, d, 3), (src, feat, dst), eps=1e-6,
                                    atol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_knn_interpolate_compile(device):
    src = random_points(2, 32, device=device, seed=17)
    dst = random_points(2, 16, device=device, seed=18)
    feat = _feats(2, 32, 8, device, seed=19).requires_grad_()
    fn = torch.compile(lambda s, f, d: knn_interpolate(s, f, d, 3), fullgraph=True,
                       backend="aot_eager" if device == "cpu" else "inductor")
    a, b = fn(src, feat, dst), knn_interpolate(src, feat, dst, 3)
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(torch.autograd.grad(a.sum(), feat), torch.autograd.grad(b.sum(), feat))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("with_features", [True, False])
@pytest.mark.parametrize("lengths", [None, [40, 9]])
def test_sample_and_group_matches_reference(device, with_features, lengths):
    xyz = random_points(2, 40, device=device, seed=20)
    feat = _feats(2, 40, 6, device, seed=21) if with_features else None
    lens = None if lengths is None else torch.tensor(lengths, device=device)
    npoint, k = 12, 5
    ours = sample_and_group(xyz, feat, npoint, k, lens)
    ref = R.sample_and_group(xyz, feat, npoint, k, lens)
    assert len(ours) == len(ref) == 5
    for a, b, name in zip(ours, ref, ("new_xyz", "grouped_xyz", "grouped_features", "fps_idx", "nbr_idx")):
        if b is None:
            assert a is None, name
            continue
        assert a.shape == b.shape and a.dtype == b.dtype, name
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    new_xyz, gxyz, gfeat, fps_idx, nbr = ours
    assert new_xyz.shape == (2, npoint, 3) and gxyz.shape == (2, npoint, k, 3) and nbr.shape == (2, npoint, k)
    if lens is not None:
        assert (fps_idx[1, 9:] == -1).all() and (nbr[1, 9:] == -1).all() and (gxyz[1, 9:] == 0).all()


@pytest.mark.parametrize("device", DEVICES)
def test_sample_and_group_gradients(device):
    xyz = random_points(2, 30, device=device, dtype=torch.float64, seed=22)
    feat = _feats(2, 30, 4, device, torch.float64, seed=23)
    lens = torch.tensor([30, 7], device=device)

    def loss(fn, x, f):
        new_xyz, gxyz, gfeat, _, _ = fn(x, f, 10, 4, lens)
        return (new_xyz ** 2).sum() + (gxyz * gxyz.flip(-1)).sum() + (gfeat ** 3).sum()

    x1, f1 = xyz.clone().requires_grad_(), feat.clone().requires_grad_()
    x2, f2 = xyz.clone().requires_grad_(), feat.clone().requires_grad_()
    g1 = torch.autograd.grad(loss(sample_and_group, x1, f1), (x1, f1))
    g2 = torch.autograd.grad(loss(R.sample_and_group, x2, f2), (x2, f2))
    torch.testing.assert_close(g1[0], g2[0])
    torch.testing.assert_close(g1[1], g2[1])
    assert g1[0].abs().sum() > 0 and g1[1].abs().sum() > 0


@pytest.mark.parametrize("device", DEVICES)
def test_sample_and_group_compile(device):
    xyz = random_points(2, 64, device=device, seed=24)
    feat = _feats(2, 64, 8, device, seed=25)
    fn = torch.compile(lambda x, f: sample_and_group(x, f, 16, 8), fullgraph=True,
                       backend="aot_eager" if device == "cpu" else "inductor")
    for a, b in zip(fn(xyz, feat), sample_and_group(xyz, feat, 16, 8)):
        torch.testing.assert_close(a, b)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_cuda_equals_cpu():
    src = random_points(2, 300, seed=26)
    dst = random_points(2, 200, seed=27)
    feat = _feats(2, 300, 16, seed=28)
    torch.testing.assert_close(knn_interpolate(src.cuda(), feat.cuda(), dst.cuda()).cpu(),
                               knn_interpolate(src, feat, dst))
    for a, b in zip(sample_and_group(src.cuda(), feat.cuda(), 64, 16), sample_and_group(src, feat, 64, 16)):
        torch.testing.assert_close(a.cpu(), b)


@pytest.mark.parametrize("sizes", [(2, 0, 4), (2, 5, 0), (0, 5, 4)])  # (B, N sources, M destinations)
def test_reference_knn_interpolate_empty_inputs_match_op(sizes):
    # The reference raised for N = 0 or M = 0 (its gather and knn did), the op returns zero rows.
    B, N, M = sizes
    src, f, dst = torch.randn(B, N, 3), torch.randn(B, N, 4), torch.randn(B, M, 3)
    out = knn_interpolate(src, f, dst, 3)
    torch.testing.assert_close(out, R.knn_interpolate(src, f, dst, 3))
    assert out.shape == (B, M, 4) and (out == 0).all() == (N == 0 or out.numel() == 0)


@pytest.mark.parametrize("B, N", [(2, 0), (0, 6)])
def test_reference_sample_and_group_empty_inputs_match_op(B, N):
    xyz, f = torch.randn(B, N, 3), torch.randn(B, N, 2)
    for a, b in zip(sample_and_group(xyz, f, 3, 2), R.sample_and_group(xyz, f, 3, 2)):
        assert a.shape == b.shape and torch.equal(a, b)


@pytest.mark.parametrize("impl", ["op", "reference", "compile"])
def test_zero_point_dimension_raises_naming_the_argument(impl):
    # D = 0 crashed knn and FPS underneath (the distance sum reads coordinate 0).
    ki, sg = {"op": (knn_interpolate, sample_and_group), "reference": (R.knn_interpolate, R.sample_and_group),
              "compile": (torch.compile(knn_interpolate, fullgraph=True, backend="aot_eager", dynamic=False),
                          torch.compile(sample_and_group, fullgraph=True, backend="aot_eager", dynamic=False))}[impl]
    with pytest.raises(expected_error(impl), match=r"src_xyz: expected at least one coordinate per point \(D >= 1\)"):
        ki(torch.randn(1, 4, 0), torch.randn(1, 4, 2), torch.randn(1, 3, 0))
    with pytest.raises(expected_error(impl), match=r"xyz: expected at least one coordinate per point \(D >= 1\)"):
        sg(torch.randn(1, 4, 0), None, 2, 2)


class TestBadInput:
    def test_features_shape(self):
        with pytest.raises(ValueError, match="src_features"):
            knn_interpolate(torch.randn(1, 8, 3), torch.randn(1, 7, 2), torch.randn(1, 4, 3))
        with pytest.raises(ValueError, match="features"):
            sample_and_group(torch.randn(1, 8, 3), torch.randn(1, 7, 2), 4, 2)

    def test_eps(self):
        with pytest.raises(ValueError, match="eps"):
            knn_interpolate(torch.randn(1, 8, 3), torch.randn(1, 8, 2), torch.randn(1, 4, 3), eps=0.0)

    def test_destination_shape(self):
        with pytest.raises(ValueError, match="dst_xyz"):
            knn_interpolate(torch.randn(1, 8, 3), torch.randn(1, 8, 2), torch.randn(1, 4, 2))
        with pytest.raises(ValueError, match="dst_xyz"):
            R.knn_interpolate(torch.randn(2, 8, 3), torch.randn(2, 8, 2), torch.randn(1, 4, 3))

    def test_coordinates(self):
        with pytest.raises(TypeError, match="src_xyz"):
            knn_interpolate(torch.zeros(1, 8, 3, dtype=torch.long), torch.randn(1, 8, 2), torch.randn(1, 4, 3))
        with pytest.raises(TypeError, match="dst_xyz"):
            knn_interpolate(torch.randn(1, 8, 3, dtype=torch.float64), torch.randn(1, 8, 2), torch.randn(1, 4, 3))
