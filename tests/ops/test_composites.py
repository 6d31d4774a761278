"""Composites: knn_interpolate and sample_and_group on the shared op checks (tests/ops/op_suite.py:
reference parity of values and gradients, gradcheck, compile, export, determinism, CPU == CUDA, bad
input; no opcheck, they are Python compositions of the checked ops), and their own cases: the
zero-distance convention of the IDW weights, padding, low precision, empty inputs."""
import pytest
import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R

from conftest import DEVICES
from helpers import expected_error, random_points
from op_suite import DifferentiableOpSuite

knn_interpolate = fourdrvo_ops.knn_interpolate
sample_and_group = fourdrvo_ops.sample_and_group


def _feats(B, N, C, device="cpu", dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, N, C, generator=g, dtype=torch.float64).to(dtype).to(device)


def _grads(fn, inputs, go):
    leaves = [t.detach().clone().requires_grad_() for t in inputs]
    out = fn(*leaves)
    return out, torch.autograd.grad(out, leaves, go)


def _tol(dtype):
    return {torch.float32: dict(rtol=1e-5, atol=1e-5), torch.float64: dict(rtol=1e-10, atol=1e-10),
            torch.float16: dict(rtol=2e-2, atol=2e-2), torch.bfloat16: dict(rtol=2e-2, atol=2e-2)}[dtype]


class TestKnnInterpolate(DifferentiableOpSuite):
    """knn_interpolate on the shared checks; cloud 1 has fewer valid sources than k = 8."""

    op = torch.ops.fourdrvo.knn.default  # the op its graphs must contain
    fn = staticmethod(knn_interpolate)
    ref = staticmethod(R.knn_interpolate)
    test_opcheck = None  # a composition of knn and weighted_gather_sum, both opchecked in their files
    KS = ["k1", "k3", "k8"]
    CASES = {"test_matches_reference": KS, "test_gradients_match_reference": KS}
    GRAD_DTYPES = [torch.float32, torch.float64]
    CUDA_DTYPES = [torch.float32]
    GRADCHECK_TOL = dict(eps=1e-6, atol=1e-6)
    BAD_INPUTS = {
        "src_features_shape": (lambda: (torch.randn(1, 8, 3), torch.randn(1, 7, 2), torch.randn(1, 4, 3)), ValueError,
                               "src_features"),
        "eps_zero": (lambda: (torch.randn(1, 8, 3), torch.randn(1, 8, 2), torch.randn(1, 4, 3), 3, None, 0.0),
                     ValueError, "eps"),
        "dst_xyz_dimension": (lambda: (torch.randn(1, 8, 3), torch.randn(1, 8, 2), torch.randn(1, 4, 2)), ValueError,
                              "dst_xyz"),
        "integer_src_xyz": (lambda: (torch.zeros(1, 8, 3, dtype=torch.long), torch.randn(1, 8, 2),
                                     torch.randn(1, 4, 3)), TypeError, "src_xyz"),
        "dst_xyz_dtype": (lambda: (torch.randn(1, 8, 3, dtype=torch.float64), torch.randn(1, 8, 2),
                                   torch.randn(1, 4, 3)), TypeError, "dst_xyz"),
    }

    def tol(self, dtype):
        return _tol(dtype)

    grad_tol = tol

    def _inputs(self, device, dtype, k):
        src = random_points(2, 20, device=device, dtype=dtype, seed=1)
        dst = random_points(2, 13, device=device, dtype=dtype, seed=2)
        feat = _feats(2, 20, 5, device, dtype, seed=3)
        return src, feat, dst, k, torch.tensor([20, 6], device=device)

    def reference_inputs(self, device, dtype, case):
        return self._inputs(device, dtype, int(case[1:]))

    def grad_inputs(self, device, dtype, case):
        return self._inputs(device, dtype, int(case[1:])), (0, 1, 2)

    def gradcheck_case(self, device, case):
        src = random_points(1, 8, device=device, dtype=torch.float64, seed=14).requires_grad_()
        dst = random_points(1, 4, device=device, dtype=torch.float64, seed=15).requires_grad_()
        feat = _feats(1, 8, 2, device, torch.float64, seed=16).requires_grad_()
        return (lambda s, f, d: knn_interpolate(s, f, d, 3)), (src, feat, dst)

    def backward_case(self, device):
        # 2000 destinations on 50 sources: every source row is scattered into many times
        return (random_points(2, 50, device=device, seed=30), _feats(2, 50, 32, device, seed=31),
                random_points(2, 2000, device=device, seed=32), 3), (0, 1, 2)

    def compile_case(self, device, case):
        src = random_points(2, 32, device=device, seed=17)
        dst = random_points(2, 16, device=device, seed=18)
        feat = _feats(2, 32, 8, device, seed=19).requires_grad_()
        return (lambda s, f, d: knn_interpolate(s, f, d, 3)), (src, feat, dst)

    def export_case(self):
        return (lambda s, f, d: knn_interpolate(s, f, d, 3)), (random_points(2, 12, seed=1), _feats(2, 12, 4, seed=2),
                                                              random_points(2, 7, seed=3))

    def cuda_tol(self, dtype):
        return dict(rtol=1.3e-6, atol=1e-5)

    def cuda_inputs(self, dtype, case):
        return random_points(2, 300, seed=26), _feats(2, 300, 16, seed=28), random_points(2, 200, seed=27)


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


SG_CASES = [f"{f}-{l}" for f in ("features", "no_features") for l in ("lengths", "no_lengths")]


class TestSampleAndGroup(DifferentiableOpSuite):
    """sample_and_group on the shared checks: with and without features and lengths, exact against the
    reference (the same ops underneath)."""

    op = torch.ops.fourdrvo.furthest_point_sample.default  # the op its graphs must contain
    fn = staticmethod(sample_and_group)
    ref = staticmethod(R.sample_and_group)
    test_opcheck = None  # a composition of FPS, knn and gather, all opchecked in their files
    CASES = {"test_matches_reference": SG_CASES}
    GRAD_DTYPES = [torch.float32, torch.float64]
    CUDA_DTYPES = [torch.float32]
    BAD_INPUTS = {
        "features_shape": (lambda: (torch.randn(1, 8, 3), torch.randn(1, 7, 2), 4, 2), ValueError, "features"),
    }

    def grad_tol(self, dtype):
        return _tol(dtype)

    def cuda_tol(self, dtype):
        return dict(rtol=1.3e-6, atol=1e-5)

    def reference_inputs(self, device, dtype, case):
        with_features, lengths = case.split("-")
        xyz = random_points(2, 40, device=device, dtype=dtype, seed=20)
        feat = _feats(2, 40, 6, device, dtype, seed=21) if with_features == "features" else None
        lens = torch.tensor([40, 9], device=device) if lengths == "lengths" else None
        return xyz, feat, 12, 5, lens

    def check_output(self, out, args, case):
        npoint, k, lens = args[2], args[3], args[4]
        assert len(out) == 5
        new_xyz, gxyz, gfeat, fps_idx, nbr = out
        assert new_xyz.shape == (2, npoint, 3) and gxyz.shape == (2, npoint, k, 3) and nbr.shape == (2, npoint, k)
        assert (gfeat is None) == (args[1] is None)
        if lens is not None:
            assert (fps_idx[1, 9:] == -1).all() and (nbr[1, 9:] == -1).all() and (gxyz[1, 9:] == 0).all()

    def loss_output(self, out):
        new_xyz, gxyz, gfeat, _, _ = out
        return torch.cat([new_xyz.flatten(), gxyz.flatten(), gfeat.flatten()])

    def grad_inputs(self, device, dtype, case):
        xyz = random_points(2, 30, device=device, dtype=dtype, seed=22)
        feat = _feats(2, 30, 4, device, dtype, seed=23)
        return (xyz, feat, 10, 4, torch.tensor([30, 7], device=device)), (0, 1)

    def gradcheck_case(self, device, case):
        xyz = random_points(1, 12, device=device, dtype=torch.float64, seed=24).requires_grad_()
        feat = _feats(1, 12, 3, device, torch.float64, seed=25).requires_grad_()
        return (lambda x, f: self.loss_output(sample_and_group(x, f, 4, 3))), (xyz, feat)

    def backward_case(self, device):
        return (random_points(2, 400, device=device, seed=33), _feats(2, 400, 16, device, seed=34), 64, 16), (0, 1)

    def compile_case(self, device, case):
        xyz = random_points(2, 64, device=device, seed=24)
        feat = _feats(2, 64, 8, device, seed=25)
        return (lambda x, f: sample_and_group(x, f, 16, 8)), (xyz, feat)

    def export_case(self):
        return (lambda x, f: sample_and_group(x, f, 6, 3)), (random_points(2, 20, seed=4), _feats(2, 20, 3, seed=5))

    def cuda_inputs(self, dtype, case):
        return random_points(2, 300, seed=26), _feats(2, 300, 16, seed=28), 64, 16


@pytest.mark.parametrize("device", DEVICES)
def test_sample_and_group_gradients(device):
    """A loss mixing every output (the suite's check weights them linearly)."""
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


def test_reference_checks_the_destination_batch():
    with pytest.raises(ValueError, match="dst_xyz"):
        R.knn_interpolate(torch.randn(2, 8, 3), torch.randn(2, 8, 2), torch.randn(1, 4, 3))
