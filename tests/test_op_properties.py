"""Property-based tests: every op against ``fourdrvo_ops.reference`` on random inputs.

Hypothesis draws the sizes (empty batches, empty clouds, zero channels included), the dtype, the
lengths / padding, non-finite values where the op docstrings define what they do, and the layout of
every input (contiguous, strided, or expanded with a stride-0 dimension); the values come from a
torch generator seeded by a drawn integer. Forward values are compared for every dtype (indices
exactly: FPS and KNN promise the reference's indices bit for bit, ties included), gradients for
float32 / float64. The profile is derandomised, so a run is reproducible (CI and here alike).
"""
import pytest
import torch
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

import fourdrvo_ops as F
from fourdrvo_ops import reference as R

# No example database (nothing written into the checkout) and no explain phase (it only annotates a
# failure, at the cost of tracing every example).
settings.register_profile("fourdrvo-ops", derandomize=True, deadline=None, max_examples=40, print_blob=True,
                          database=None, phases=[Phase.explicit, Phase.generate, Phase.shrink],
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
PROFILE = settings.get_profile("fourdrvo-ops")

DTYPES = [torch.float32, torch.float64, torch.float16, torch.bfloat16]
# Op and reference both accumulate in float32 (float64) and round once at the end; they differ in
# summation order only: a few float32 ulps, or one ulp of a float16 / bfloat16 result.
TOL = {torch.float64: (1e-9, 1e-9), torch.float32: (1e-5, 1e-5), torch.float16: (2e-3, 2e-3),
       torch.bfloat16: (1.6e-2, 1.6e-2)}
LAYOUTS = ["contiguous", "strided", "expanded"]

sizes = st.integers(0, 4)
nonempty = st.integers(1, 4)
seeds = st.integers(0, 2 ** 31 - 1)
dtypes = st.sampled_from(DTYPES)
layouts = st.sampled_from(LAYOUTS)


def relayout(t: torch.Tensor, kind: str, dim: int = 0) -> torch.Tensor:
    """The same shape in another layout: ``strided`` (every stride doubled) or ``expanded`` (size-1
    slice of ``dim`` broadcast with stride 0, which changes the values: repeated rows)."""
    if kind == "strided":
        return torch.stack([t, torch.zeros_like(t)], -1)[..., 0]
    if kind == "expanded" and t.dim() > dim and t.shape[dim] > 0:
        return t.narrow(dim, 0, 1).expand(t.shape)
    return t


def assert_close(a, b, dtype, what):
    rtol, atol = TOL[dtype]
    assert a.shape == b.shape and a.dtype == b.dtype, (what, a.shape, b.shape, a.dtype, b.dtype)
    scale = float(b.detach().double().nan_to_num(0.0, 0.0, 0.0).abs().max()) if b.numel() else 0.0
    torch.testing.assert_close(a, b, rtol=rtol, atol=atol * max(1.0, scale), equal_nan=True, msg=what)


def grads(fn, leaves, grad_out_seed):
    """Run ``fn`` on re-laid-out copies of ``leaves`` (name -> (tensor, layout kind, dim)); returns
    the outputs and, for float32/float64, the gradients of a random linear function of the floating
    outputs with respect to the leaves."""
    xs = {n: t.detach().clone().requires_grad_(t.is_floating_point() and t.dtype in (torch.float32, torch.float64))
          for n, (t, _, _) in leaves.items()}
    views = {n: relayout(x, leaves[n][1], leaves[n][2]) for n, x in xs.items()}
    out = fn(**views)
    outs = out if isinstance(out, tuple) else (out,)
    diff = [o for o in outs if o is not None and o.requires_grad]
    wrt = [x for x in xs.values() if x.requires_grad]
    if not wrt:
        return outs, None
    if not diff:  # the output depends on none of them (an empty level list, say): gradient 0
        return outs, {n: torch.zeros_like(x) for n, x in xs.items() if x.requires_grad}
    g = torch.Generator().manual_seed(grad_out_seed)
    gos = [torch.randn(o.shape, generator=g, dtype=torch.float64).to(o.dtype) for o in diff]
    gs = torch.autograd.grad(diff, wrt, gos, allow_unused=True)
    names = [n for n, x in xs.items() if x.requires_grad]
    return outs, {n: (torch.zeros_like(xs[n]) if gi is None else gi) for n, gi in zip(names, gs)}


def compare(op, ref, leaves, dtype, seed, exact=()):
    """Op and reference on the same inputs: outputs (exact for the positions in ``exact``) and
    gradients."""
    outs, g = grads(op, leaves, seed)
    routs, rg = grads(ref, leaves, seed)
    assert len(outs) == len(routs)
    for i, (a, b) in enumerate(zip(outs, routs)):
        if a is None or b is None:
            assert a is None and b is None
        elif i in exact or not a.is_floating_point():
            assert a.shape == b.shape and torch.equal(a.detach(), b.detach()), (i, a, b)
        else:
            assert_close(a.detach(), b.detach(), dtype, f"output {i}")
    if g is not None:
        for n in g:
            assert_close(g[n], rg[n], dtype, f"grad {n}")


def randn(g, shape, dtype, scale=1.0):
    return (torch.randn(shape, generator=g, dtype=torch.float64) * scale).to(dtype)


def lengths_of(g, B, n):
    return torch.randint(0, n + 1, (B,), generator=g)


def sprinkle_non_finite(g, t, frac=0.2):
    """Set a random fraction of the entries to NaN, +Inf or -Inf (in place; returns t)."""
    if t.numel():
        mask = torch.rand(t.shape, generator=g) < frac
        kind = torch.randint(0, 3, t.shape, generator=g)
        vals = torch.tensor([float("nan"), float("inf"), float("-inf")], dtype=t.dtype)[kind]
        t[mask] = vals[mask]
    return t


# ---------------------------------------------------------------------------------------- FPS / KNN

@PROFILE
@given(B=sizes, N=sizes, D=st.integers(1, 4), k=st.integers(1, 6), dtype=dtypes, layout=layouts,
       use_lengths=st.booleans(), use_start=st.booleans(), non_finite=st.booleans(), coarse=st.booleans(),
       seed=seeds)
def test_furthest_point_sample(B, N, D, k, dtype, layout, use_lengths, use_start, non_finite, coarse, seed):
    g = torch.Generator().manual_seed(seed)
    # coarse: small integers, so equal distances (ties) and duplicate points are common
    pts = torch.randint(-2, 3, (B, N, D), generator=g).to(dtype) if coarse else randn(g, (B, N, D), dtype)
    if non_finite:
        sprinkle_non_finite(g, pts)
    lengths = lengths_of(g, B, N) if use_lengths else None
    n_valid = lengths if lengths is not None else torch.full((B,), N)
    start = None
    if use_start:
        start = (torch.rand(B, generator=g) * n_valid).long().clamp(min=0)
    leaves = {"points": (pts, layout, 1)}
    compare(lambda points: F.furthest_point_sample(points, k, lengths, start),
            lambda points: R.furthest_point_sample(points, k, lengths, start), leaves, dtype, seed)


@PROFILE
@given(B=sizes, M=sizes, N=sizes, D=st.integers(1, 4), k=st.integers(1, 6), dtype=dtypes,
       qlayout=layouts, rlayout=layouts, use_qlen=st.booleans(), use_rlen=st.booleans(),
       non_finite=st.booleans(), coarse=st.booleans(), seed=seeds)
def test_knn(B, M, N, D, k, dtype, qlayout, rlayout, use_qlen, use_rlen, non_finite, coarse, seed):
    g = torch.Generator().manual_seed(seed)
    if coarse:
        q = torch.randint(-2, 3, (B, M, D), generator=g).to(dtype)
        r = torch.randint(-2, 3, (B, N, D), generator=g).to(dtype)
    else:
        q, r = randn(g, (B, M, D), dtype), randn(g, (B, N, D), dtype)
    if non_finite:
        sprinkle_non_finite(g, q, 0.15)
        sprinkle_non_finite(g, r, 0.15)
    ql = lengths_of(g, B, M) if use_qlen else None
    rl = lengths_of(g, B, N) if use_rlen else None
    leaves = {"query": (q, qlayout, 1), "ref": (r, rlayout, 1)}
    compare(lambda query, ref: F.knn(query, ref, k, ql, rl), lambda query, ref: R.knn(query, ref, k, ql, rl),
            leaves, dtype, seed, exact=(0, 1))


# ---------------------------------------------------------------------------------------- grouping

def random_idx(g, shape, n, pad_frac=0.3):
    idx = torch.randint(0, max(n, 1), shape, generator=g)
    pad = torch.rand(shape, generator=g) < (1.0 if n == 0 else pad_frac)
    return torch.where(pad, torch.full_like(idx, -1), idx)


@PROFILE
@given(B=sizes, N=sizes, C=sizes, idx_shape=st.lists(st.integers(0, 3), min_size=0, max_size=2), dtype=dtypes,
       flayout=layouts, ilayout=layouts, non_finite=st.booleans(), seed=seeds)
def test_gather(B, N, C, idx_shape, dtype, flayout, ilayout, non_finite, seed):
    g = torch.Generator().manual_seed(seed)
    f = randn(g, (B, N, C), dtype)
    if non_finite:
        sprinkle_non_finite(g, f)  # gathered as they are
    idx = relayout(random_idx(g, (B, *idx_shape), N), ilayout, 0)
    compare(lambda features: F.gather(features, idx), lambda features: R.gather(features, idx),
            {"features": (f, flayout, 1)}, dtype, seed)


@PROFILE
@given(B=sizes, N=sizes, M=sizes, K=sizes, C=sizes, per_channel=st.booleans(), dtype=dtypes,
       flayout=layouts, wlayout=layouts, non_finite_padding_weights=st.booleans(), seed=seeds)
def test_weighted_gather_sum(B, N, M, K, C, per_channel, dtype, flayout, wlayout, non_finite_padding_weights,
                             seed):
    g = torch.Generator().manual_seed(seed)
    f = randn(g, (B, N, C), dtype)
    idx = random_idx(g, (B, M, K), N)
    w = randn(g, (B, M, K, C) if per_channel else (B, M, K), dtype)
    if non_finite_padding_weights:
        # "padding slots contribute exactly zero whatever their weight (also an Inf/NaN weight)"
        pad = (idx < 0)[..., None].expand(w.shape) if per_channel else idx < 0
        w = torch.where(pad, sprinkle_non_finite(g, torch.empty_like(w).fill_(1.0), 1.0), w)
    compare(lambda features, weights: F.weighted_gather_sum(features, idx, weights),
            lambda features, weights: R.weighted_gather_sum(features, idx, weights),
            {"features": (f, flayout, 1), "weights": (w, wlayout, 2)}, dtype, seed)


# ---------------------------------------------------------------------------------------- composites

@PROFILE
@given(B=sizes, N=sizes, M=sizes, C=sizes, D=st.integers(1, 3), k=st.integers(1, 5), dtype=dtypes,
       layout=layouts, use_lengths=st.booleans(), seed=seeds)
def test_knn_interpolate(B, N, M, C, D, k, dtype, layout, use_lengths, seed):
    g = torch.Generator().manual_seed(seed)
    src, dst, feat = randn(g, (B, N, D), dtype), randn(g, (B, M, D), dtype), randn(g, (B, N, C), dtype)
    lengths = lengths_of(g, B, N) if use_lengths else None
    leaves = {"src_xyz": (src, layout, 1), "src_features": (feat, layout, 2), "dst_xyz": (dst, layout, 0)}
    compare(lambda **a: F.knn_interpolate(**a, k=k, src_lengths=lengths),
            lambda **a: R.knn_interpolate(**a, k=k, src_lengths=lengths), leaves, dtype, seed)


@PROFILE
@given(B=sizes, N=sizes, C=sizes, D=st.integers(1, 3), npoint=st.integers(1, 5), k=st.integers(1, 5),
       dtype=dtypes, layout=layouts, with_features=st.booleans(), use_lengths=st.booleans(), seed=seeds)
def test_sample_and_group(B, N, C, D, npoint, k, dtype, layout, with_features, use_lengths, seed):
    g = torch.Generator().manual_seed(seed)
    leaves = {"xyz": (randn(g, (B, N, D), dtype), layout, 1)}
    if with_features:
        leaves["features"] = (randn(g, (B, N, C), dtype), layout, 2)
    lengths = lengths_of(g, B, N) if use_lengths else None

    def call(fn):
        return lambda xyz, features=None: fn(xyz, features, npoint, k, lengths)

    compare(call(F.sample_and_group), call(R.sample_and_group), leaves, dtype, seed, exact=(0, 3, 4))


# ---------------------------------------------------------------------------------------- deform

@st.composite
def level_shapes(draw):
    return [(draw(st.integers(1, 3)), draw(st.integers(1, 3))) for _ in range(draw(st.integers(0, 2)))]


@PROFILE
@given(B=sizes, Q=sizes, H=st.integers(1, 2), D=st.integers(0, 3), shapes=level_shapes(), P=st.integers(0, 3),
       dtype=dtypes, vlayout=layouts, llayout=layouts, non_finite_loc=st.booleans(), seed=seeds)
def test_deform_sample(B, Q, H, D, shapes, P, dtype, vlayout, llayout, non_finite_loc, seed):
    g = torch.Generator().manual_seed(seed)
    ss = torch.tensor(shapes, dtype=torch.int64).reshape(len(shapes), 2)
    sizes_ = ss[:, 0] * ss[:, 1]
    starts = torch.cumsum(sizes_, 0) - sizes_
    S, L = int(sizes_.sum()), len(shapes)
    value = randn(g, (B, S, H, D), dtype)
    # [-0.3, 1.3]: inside, across the border and fully outside; continuous, so off the pixel grid
    # (where grid_sample's one-sided derivatives apply) almost surely in float32 / float64
    loc = (torch.rand((B, Q, H, L, P, 2), generator=g, dtype=torch.float64) * 1.6 - 0.3).to(dtype)
    if non_finite_loc:
        sprinkle_non_finite(g, loc)  # "a sample with ... NaN or Inf location contributes 0"
    weight = torch.rand((B, Q, H, L, P), generator=g, dtype=torch.float64).to(dtype)
    if non_finite_loc:  # whatever the weight of such a sample, Inf or NaN included
        dropped = ~torch.isfinite(loc).all(-1)
        weight = torch.where(dropped, sprinkle_non_finite(g, torch.ones_like(weight), 1.0), weight)
    # loc and weight expand along the same axis, so a non-finite weight stays with its dropped sample
    # (an Inf weight on a sample inside the map is outside the contract)
    leaves = {"value": (value, vlayout, 1), "loc": (loc, llayout, 1), "weight": (weight, llayout, 1)}
    compare(lambda value, loc, weight: F.deform_sample(value, ss, starts, loc, weight),
            lambda value, loc, weight: R.deform_sample(value, ss, starts, loc, weight), leaves, dtype, seed)


# ---------------------------------------------------------------------------------------- cost volume

@PROFILE
@given(B=sizes, N=sizes, M=sizes, K=sizes, C=sizes, dtype=dtypes, layout=layouts, seed=seeds)
def test_cost_volume_preact(B, N, M, K, C, dtype, layout, seed):
    g = torch.Generator().manual_seed(seed)
    leaves = {"feat1": (randn(g, (B, N, C), dtype), layout, 1), "feat2": (randn(g, (B, M, C), dtype), layout, 2),
              "xyz1": (randn(g, (B, N, 3), dtype, 2.0), layout, 0), "xyz2": (randn(g, (B, M, 3), dtype, 2.0), layout, 1),
              "geo_weight": (randn(g, (C, 10), dtype, 0.3), layout, 0), "bias": (randn(g, (C,), dtype), layout, 0)}
    idx = random_idx(g, (B, N, K), M)
    compare(lambda **a: F.cost_volume_preact(idx=idx, **a), lambda **a: R.cost_volume_preact(idx=idx, **a),
            leaves, dtype, seed)


@PROFILE
@given(B=sizes, N=sizes, M=sizes, K=sizes, C1=sizes, C2=sizes, C=sizes, pad=st.integers(0, 2), dtype=dtypes,
       layout=layouts, seed=seeds)
def test_cost_volume_first_layer(B, N, M, K, C1, C2, C, pad, dtype, layout, seed):
    g = torch.Generator().manual_seed(seed)
    P = max(C - pad, 0)
    leaves = {"feat1": (randn(g, (B, N, C1), dtype), layout, 1), "feat2": (randn(g, (B, M, C2), dtype), layout, 2),
              "xyz1": (randn(g, (B, N, 3), dtype, 2.0), layout, 0), "xyz2": (randn(g, (B, M, 3), dtype, 2.0), layout, 1),
              "weight1": (randn(g, (P, C1), dtype, 0.5), layout, 1), "weight2": (randn(g, (P, C2), dtype, 0.5), layout, 0),
              "geo_weight": (randn(g, (C, 10), dtype, 0.3), layout, 0), "bias": (randn(g, (C,), dtype), layout, 0)}
    idx = random_idx(g, (B, N, K), M)
    compare(lambda **a: F.cost_volume_first_layer(idx=idx, **a), lambda **a: R.cost_volume_first_layer(idx=idx, **a),
            leaves, dtype, seed)


@PROFILE
@given(B=sizes, N=sizes, K=sizes, C=sizes, dtype=dtypes, layout=layouts, with_idx=st.booleans(),
       minus_inf=st.booleans(), seed=seeds)
def test_softmax_aggregate(B, N, K, C, dtype, layout, with_idx, minus_inf, seed):
    g = torch.Generator().manual_seed(seed)
    scores = randn(g, (B, N, K, C), dtype, 2.0)
    if minus_inf and scores.numel():
        # "every score of a channel is -inf: output 0, gradient 0" (and single -inf scores excluded)
        scores[torch.rand(scores.shape, generator=g) < 0.4] = float("-inf")
    idx = random_idx(g, (B, N, K), 5) if with_idx else None
    leaves = {"scores": (scores, layout, 2), "values": (randn(g, (B, N, K, C), dtype), layout, 1)}
    compare(lambda scores, values: F.softmax_aggregate(scores, values, idx),
            lambda scores, values: R.softmax_aggregate(scores, values, idx), leaves, dtype, seed)

