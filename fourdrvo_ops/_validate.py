"""Argument validation shared by the fake kernels, the reference and the Python wrappers.

The C++ kernels check the same things (csrc/common/checks.h; so direct ``torch.ops.fourdrvo.*`` calls
are safe too); these Python checks make ``torch.compile`` / ``torch.export`` and the reference fail
with the same messages before any kernel runs. Every message names the argument, what it got and
what was expected. Value checks that would need a device synchronisation (index ranges, NaN) are
not done here; each op documents what happens instead.
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch

FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def _fmt(t: torch.Tensor) -> str:
    return f"shape {tuple(t.shape)}, dtype {t.dtype}, device {t.device}"


def tensor(name: str, t, *, dim: Optional[int] = None, min_dim: Optional[int] = None,
           floating: bool = False, index: bool = False) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if dim is not None and t.dim() != dim:
        raise ValueError(f"{name}: expected a {dim}-D tensor, got {t.dim()}-D ({_fmt(t)})")
    if min_dim is not None and t.dim() < min_dim:
        raise ValueError(f"{name}: expected at least {min_dim} dims, got {t.dim()}-D ({_fmt(t)})")
    if floating and t.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name}: expected a floating tensor (float16, bfloat16, float32 or float64), "
                        f"got {t.dtype}")
    if index and t.dtype != torch.int64:
        raise TypeError(f"{name}: expected an int64 (torch.long) tensor, got {t.dtype}")


def same_device(**tensors) -> None:
    items = [(n, t) for n, t in tensors.items() if t is not None]
    if not items:
        return
    n0, t0 = items[0]
    for n, t in items[1:]:
        if t.device != t0.device:
            raise ValueError(f"{n} is on {t.device} but {n0} is on {t0.device}; all tensors must be on one device")


def same_dtype(**tensors) -> None:
    items = [(n, t) for n, t in tensors.items() if t is not None]
    n0, t0 = items[0]
    for n, t in items[1:]:
        if t.dtype != t0.dtype:
            raise TypeError(f"{n} has dtype {t.dtype} but {n0} has {t0.dtype}; they must match")


def dim_eq(name: str, t: torch.Tensor, d: int, expected, what: str) -> None:
    if t.shape[d] != expected:
        raise ValueError(f"{name}: dimension {d} must equal {what} ({expected}), got {t.shape[d]} ({_fmt(t)})")


def lengths(name: str, lens: Optional[torch.Tensor], batch: int, ref_device: torch.device) -> None:
    if lens is None:
        return
    tensor(name, lens, dim=1, index=True)
    if lens.shape[0] != batch:
        raise ValueError(f"{name}: expected shape [{batch}] (one length per batch element), got {tuple(lens.shape)}")
    if lens.device != ref_device:
        raise ValueError(f"{name} is on {lens.device} but the points are on {ref_device}")


def check_lengths_range(name: str, lens: Optional[torch.Tensor], n: int) -> None:
    """Value check of lengths (0 <= len <= n); only where it costs no device sync (CPU tensors)."""
    if lens is None or lens.device.type != "cpu" or isinstance(lens, torch._subclasses.FakeTensor):
        return
    if lens.numel() and (bool((lens < 0).any()) or bool((lens > n).any())):
        raise ValueError(f"{name}: every length must lie in [0, {n}], got min {int(lens.min())}, max {int(lens.max())}")


def positive_int(name: str, k) -> None:
    if isinstance(k, bool) or not isinstance(k, int):
        raise TypeError(f"{name}: expected a Python int, got {type(k).__name__}")
    if k <= 0:
        raise ValueError(f"{name}: must be >= 1, got {k}")


def point_dim(name: str, t: torch.Tensor) -> None:
    """Points ``[B, N, D]`` need D >= 1 (the C++ check_point_dim: the distance sums start from
    coordinate 0)."""
    if t.shape[2] < 1:
        raise ValueError(f"{name}: expected at least one coordinate per point (D >= 1), got {_fmt(t)}")


def k_output(k: int, out_shape: Sequence[int]) -> None:
    """k may exceed the points there are (padding), so what it asks for is bounded instead (the C++
    check_k_output): k < 2^31 (the kernels count a row's slots in int32) and an output of shape
    ``out_shape`` (ending in k) whose element count int64 can hold."""
    shape = shape_list(out_shape)
    if k >= 2 ** 31:
        raise ValueError(f"k: must be < 2^31 (the kernels count the k slots of a row in int32), got {k} "
                         f"(output shape {shape})")
    numel = 1
    for s in out_shape:
        numel *= s
    if numel >= 2 ** 63:
        raise ValueError(f"k: the output of shape {shape} for k = {k} has more elements than int64 can count")


def fps_args(points, k, lengths_, start_idx) -> None:
    tensor("points", points, dim=3, floating=True)
    point_dim("points", points)
    positive_int("k", k)
    k_output(k, (points.shape[0], k))
    lengths("lengths", lengths_, points.shape[0], points.device)
    if start_idx is not None:
        tensor("start_idx", start_idx, dim=1, index=True)
        if start_idx.shape[0] != points.shape[0]:
            raise ValueError(f"start_idx: expected shape [{points.shape[0]}], got {tuple(start_idx.shape)}")
        same_device(points=points, start_idx=start_idx)


def knn_args(query, ref, k, query_lengths, ref_lengths) -> None:
    tensor("query", query, dim=3, floating=True)
    tensor("ref", ref, dim=3, floating=True)
    point_dim("query", query)
    point_dim("ref", ref)
    positive_int("k", k)
    same_device(query=query, ref=ref)
    same_dtype(query=query, ref=ref)
    if query.shape[0] != ref.shape[0]:
        raise ValueError(f"ref: batch size {ref.shape[0]} does not match query's {query.shape[0]}")
    if query.shape[2] != ref.shape[2]:
        raise ValueError(f"ref: point dimension D={ref.shape[2]} does not match query's D={query.shape[2]}")
    k_output(k, (query.shape[0], query.shape[1], k))
    lengths("query_lengths", query_lengths, query.shape[0], query.device)
    lengths("ref_lengths", ref_lengths, query.shape[0], query.device)


def knn_interpolate_args(src_xyz, src_features, dst_xyz, k, src_lengths, eps) -> None:
    """The checks of ``knn_interpolate`` (op and reference), naming its own arguments; ``knn`` then
    checks the rest."""
    tensor("src_features", src_features, dim=3, floating=True)
    tensor("src_xyz", src_xyz, dim=3, floating=True)
    tensor("dst_xyz", dst_xyz, dim=3, floating=True)
    point_dim("src_xyz", src_xyz)
    point_dim("dst_xyz", dst_xyz)
    same_dtype(src_xyz=src_xyz, dst_xyz=dst_xyz)
    if tuple(src_features.shape[:2]) != tuple(src_xyz.shape[:2]):
        raise ValueError(f"src_features: expected shape [B={src_xyz.shape[0]}, N={src_xyz.shape[1]}, C] to match "
                         f"src_xyz, got {tuple(src_features.shape)}")
    if dst_xyz.shape[0] != src_xyz.shape[0] or dst_xyz.shape[2] != src_xyz.shape[2]:
        raise ValueError(f"dst_xyz: expected shape [B={src_xyz.shape[0]}, M, D={src_xyz.shape[2]}] to match "
                         f"src_xyz, got {tuple(dst_xyz.shape)}")
    if not eps > 0:
        raise ValueError(f"eps: must be > 0, got {eps}")


def sample_and_group_args(xyz, features) -> None:
    """The checks of ``sample_and_group`` (op and reference) naming its own arguments; FPS and knn
    then check the rest."""
    tensor("xyz", xyz, dim=3, floating=True)
    point_dim("xyz", xyz)
    if features is not None:
        tensor("features", features, dim=3, floating=True)
        if tuple(features.shape[:2]) != tuple(xyz.shape[:2]):
            raise ValueError(f"features: expected shape [B={xyz.shape[0]}, N={xyz.shape[1]}, C] to match xyz, "
                             f"got {tuple(features.shape)}")


def idx_batch(name: str, idx: torch.Tensor, batch: int, min_dim: int = 1) -> None:
    tensor(name, idx, min_dim=min_dim, index=True)
    if idx.shape[0] != batch:
        raise ValueError(f"{name}: batch size {idx.shape[0]} does not match features' {batch}")


def gather_args(features, idx) -> None:
    tensor("features", features, dim=3, floating=True)
    idx_batch("idx", idx, features.shape[0])
    same_device(features=features, idx=idx)


def weighted_gather_sum_args(features, idx, weights) -> None:
    tensor("features", features, dim=3, floating=True)
    tensor("idx", idx, dim=3, index=True)
    tensor("weights", weights, floating=True)
    same_device(features=features, idx=idx, weights=weights)
    same_dtype(features=features, weights=weights)
    B, M, K = idx.shape
    if idx.shape[0] != features.shape[0]:
        raise ValueError(f"idx: batch size {idx.shape[0]} does not match features' {features.shape[0]}")
    C = features.shape[2]
    if tuple(weights.shape) not in ((B, M, K), (B, M, K, C)):
        raise ValueError(f"weights: expected shape {(B, M, K)} or {(B, M, K, C)}, got {tuple(weights.shape)}")


def deform_args(value, spatial_shapes, level_start_index, loc, weight) -> None:
    tensor("value", value, dim=4, floating=True)
    tensor("spatial_shapes", spatial_shapes, dim=2, index=True)
    tensor("level_start_index", level_start_index, dim=1, index=True)
    tensor("loc", loc, dim=6, floating=True)
    tensor("weight", weight, dim=5, floating=True)
    same_device(value=value, spatial_shapes=spatial_shapes, level_start_index=level_start_index,
                loc=loc, weight=weight)
    same_dtype(value=value, loc=loc, weight=weight)
    B, S, H, D = value.shape
    L = spatial_shapes.shape[0]
    if spatial_shapes.shape[1] != 2:
        raise ValueError(f"spatial_shapes: expected shape [L, 2] (H, W per level), got {tuple(spatial_shapes.shape)}")
    if level_start_index.shape[0] != L:
        raise ValueError(f"level_start_index: expected shape [{L}] (one start per level), got "
                         f"{tuple(level_start_index.shape)}")
    if loc.shape[0] != B or loc.shape[2] != H or loc.shape[3] != L or loc.shape[5] != 2:
        raise ValueError(f"loc: expected shape [B={B}, Q, H={H}, L={L}, P, 2], got {tuple(loc.shape)}")
    Q, P = loc.shape[1], loc.shape[4]
    if tuple(weight.shape) != (B, Q, H, L, P):
        raise ValueError(f"weight: expected shape {(B, Q, H, L, P)}, got {tuple(weight.shape)}")


def check_spatial_shapes_sum(spatial_shapes, level_start_index, S: int) -> None:
    """Host-side check that the levels tile value's S; only for CPU tensors (no device sync)."""
    if spatial_shapes.device.type != "cpu" or isinstance(spatial_shapes, torch._subclasses.FakeTensor):
        return
    sizes = spatial_shapes[:, 0] * spatial_shapes[:, 1]
    if bool((spatial_shapes <= 0).any()):
        raise ValueError(f"spatial_shapes: every level needs H, W >= 1, got {spatial_shapes.tolist()}")
    if int(sizes.sum()) != S:
        raise ValueError(f"spatial_shapes: levels hold {int(sizes.sum())} pixels in total but value has S={S}")
    starts = torch.cumsum(sizes, 0) - sizes
    if not torch.equal(starts, level_start_index):
        raise ValueError(f"level_start_index: expected {starts.tolist()} (cumulative level sizes), "
                         f"got {level_start_index.tolist()}")


def cost_volume_args(feat1, feat2, xyz1, xyz2, idx, geo_weight, bias) -> None:
    tensor("feat1", feat1, dim=3, floating=True)
    tensor("feat2", feat2, dim=3, floating=True)
    tensor("xyz1", xyz1, dim=3, floating=True)
    tensor("xyz2", xyz2, dim=3, floating=True)
    tensor("idx", idx, dim=3, index=True)
    tensor("geo_weight", geo_weight, dim=2, floating=True)
    tensor("bias", bias, dim=1, floating=True)
    same_device(feat1=feat1, feat2=feat2, xyz1=xyz1, xyz2=xyz2, idx=idx, geo_weight=geo_weight, bias=bias)
    same_dtype(feat1=feat1, feat2=feat2, xyz1=xyz1, xyz2=xyz2, geo_weight=geo_weight, bias=bias)
    B, N, C = feat1.shape
    M = feat2.shape[1]
    if feat2.shape[0] != B or feat2.shape[2] != C:
        raise ValueError(f"feat2: expected shape [B={B}, M, C={C}], got {tuple(feat2.shape)}")
    if tuple(xyz1.shape) != (B, N, 3):
        raise ValueError(f"xyz1: expected shape {(B, N, 3)}, got {tuple(xyz1.shape)}")
    if tuple(xyz2.shape) != (B, M, 3):
        raise ValueError(f"xyz2: expected shape {(B, M, 3)}, got {tuple(xyz2.shape)}")
    if idx.shape[0] != B or idx.shape[1] != N:
        raise ValueError(f"idx: expected shape [B={B}, N={N}, K], got {tuple(idx.shape)}")
    if tuple(geo_weight.shape) != (C, 10):
        raise ValueError(f"geo_weight: expected shape {(C, 10)} (Linear weight for the 10-channel geometric "
                         f"code), got {tuple(geo_weight.shape)}")
    if tuple(bias.shape) != (C,):
        raise ValueError(f"bias: expected shape {(C,)}, got {tuple(bias.shape)}")


def cost_volume_first_layer_args(feat1, feat2, xyz1, xyz2, idx, weight1, weight2, geo_weight, bias) -> None:
    """The checks of ``cost_volume_first_layer``; the projections' shapes then go through
    ``cost_volume_args``."""
    tensor("feat1", feat1, dim=3, floating=True)
    tensor("feat2", feat2, dim=3, floating=True)
    tensor("weight1", weight1, dim=2, floating=True)
    tensor("weight2", weight2, dim=2, floating=True)
    tensor("geo_weight", geo_weight, dim=2, floating=True)
    same_device(feat1=feat1, feat2=feat2, weight1=weight1, weight2=weight2)
    same_dtype(feat1=feat1, feat2=feat2, weight1=weight1, weight2=weight2)
    if feat2.shape[0] != feat1.shape[0]:
        raise ValueError(f"feat2: expected batch size {feat1.shape[0]} (that of feat1), got {tuple(feat2.shape)}")
    if weight1.shape[1] != feat1.shape[2]:
        raise ValueError(f"weight1: expected shape [P, C1={feat1.shape[2]}], got {tuple(weight1.shape)}")
    if weight2.shape[1] != feat2.shape[2]:
        raise ValueError(f"weight2: expected shape [P, C2={feat2.shape[2]}], got {tuple(weight2.shape)}")
    if weight2.shape[0] != weight1.shape[0]:
        raise ValueError(f"weight2: expected P = {weight1.shape[0]} rows (those of weight1), got {tuple(weight2.shape)}")
    if weight1.shape[0] > geo_weight.shape[0]:
        raise ValueError(f"weight1: P = {weight1.shape[0]} projected channels exceed the C = {geo_weight.shape[0]} "
                         f"output channels of geo_weight {tuple(geo_weight.shape)}")
    C = geo_weight.shape[0]
    cost_volume_args(feat1.new_empty((feat1.shape[0], feat1.shape[1], C)),
                     feat2.new_empty((feat2.shape[0], feat2.shape[1], C)), xyz1, xyz2, idx, geo_weight, bias)


def softmax_aggregate_args(scores, values, idx) -> None:
    tensor("scores", scores, dim=4, floating=True)
    tensor("values", values, dim=4, floating=True)
    same_device(scores=scores, values=values, idx=idx)
    same_dtype(scores=scores, values=values)
    if scores.shape != values.shape:
        raise ValueError(f"values: expected the shape of scores {tuple(scores.shape)}, got {tuple(values.shape)}")
    if idx is not None:
        tensor("idx", idx, dim=3, index=True)
        if tuple(idx.shape) != tuple(scores.shape[:3]):
            raise ValueError(f"idx: expected shape {tuple(scores.shape[:3])}, got {tuple(idx.shape)}")


def shape_list(x: Sequence[int]) -> str:
    return "[" + ", ".join(str(int(v)) for v in x) + "]"
