"""Pure-PyTorch reference of every fourdrvo op: the oracle of the tests and a CPU/GPU fallback.

Each function has exactly the signature, semantics, padding and tie rules of the custom op of the
same name (see the docstrings in ``fourdrvo_ops.fps`` / ``knn`` / ``gather`` / ``deform_sample`` /
``cost_volume`` / ``composites``). They are written for clarity, not speed: O(N*M) memory for
KNN, a Python loop over FPS iterations. Gradients come from autograd through these plain torch expressions, so the
reference is also the oracle for the kernels' backward passes.

Arithmetic rules mirrored from the kernels so that indices agree bit for bit:
* distances are accumulated in float32 for float16/bfloat16/float32 inputs (float64 for float64)
  as ``((d0*d0 + d1*d1) + d2*d2) + ...`` in coordinate order, without fused multiply-add;
* ties in FPS and KNN go to the smallest index;
* a point with a non-finite coordinate (NaN or +-Inf) is never picked by FPS (unless it is the start
  point or no finite point is left; a NaN distance counts as +inf) and is never returned as a KNN
  neighbour; a non-finite query gets only padding.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn.functional as F

from . import _validate as V
from ._autocast import autocast_off

__all__ = [
    "furthest_point_sample", "knn", "gather", "weighted_gather_sum", "deform_sample",
    "cost_volume_preact", "cost_volume_first_layer", "softmax_aggregate", "knn_interpolate", "sample_and_group",
]


def _acc_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _sqdist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distance over the last dim, summed in coordinate order (no FMA), broadcasting."""
    d = a - b
    out = d[..., 0] * d[..., 0]
    for j in range(1, d.shape[-1]):
        out = out + d[..., j] * d[..., j]
    return out


def _valid_mask(n_total: int, lengths: Optional[torch.Tensor], batch: int, device) -> torch.Tensor:
    ar = torch.arange(n_total, device=device)
    if lengths is None:
        return torch.ones(batch, n_total, dtype=torch.bool, device=device)
    return ar[None, :] < lengths[:, None]


def furthest_point_sample(points: torch.Tensor, k: int, lengths: Optional[torch.Tensor] = None,
                          start_idx: Optional[torch.Tensor] = None) -> torch.Tensor:
    V.fps_args(points, k, lengths, start_idx)
    V.check_lengths_range("lengths", lengths, points.shape[1])
    B, N, _ = points.shape
    dev = points.device
    p = points.detach().to(_acc_dtype(points.dtype))
    valid = _valid_mask(N, lengths, B, dev)
    finite = torch.isfinite(p).all(-1)
    out = torch.full((B, k), -1, dtype=torch.int64, device=dev)
    for b in range(B):
        n = int(valid[b].sum())
        if n == 0:
            continue
        s = 0 if start_idx is None else int(start_idx[b])
        if not 0 <= s < n:
            raise ValueError(f"start_idx: entry {b} is {s}, outside the valid points [0, {n})")
        pb = p[b, :n]
        fin = finite[b, :n]
        # Non-finite points carry key -1 so a finite point (key >= 0) always wins.
        mind = torch.where(fin, torch.full((n,), float("inf"), dtype=p.dtype, device=dev),
                           torch.full((n,), -1.0, dtype=p.dtype, device=dev))
        cur = s
        for j in range(min(k, n)):
            out[b, j] = cur
            if j + 1 == min(k, n):
                break
            d = _sqdist(pb, pb[cur][None, :])
            # A distance to a non-finite start point carries no information: treat it as +inf.
            d = torch.where(torch.isnan(d), torch.full_like(d, float("inf")), d)
            mind = torch.where(fin, torch.minimum(mind, d), mind)
            cur = int(torch.argmax(mind))  # first maximum = smallest index among ties
    return out


def knn(query: torch.Tensor, ref: torch.Tensor, k: int, query_lengths: Optional[torch.Tensor] = None,
        ref_lengths: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    V.knn_args(query, ref, k, query_lengths, ref_lengths)
    V.check_lengths_range("query_lengths", query_lengths, query.shape[1])
    V.check_lengths_range("ref_lengths", ref_lengths, ref.shape[1])
    B, M, _ = query.shape
    N = ref.shape[1]
    acc = _acc_dtype(query.dtype)
    q = query.to(acc)
    r = ref.to(acc)
    with torch.no_grad():
        d = _sqdist(q[:, :, None, :], r[:, None, :, :])  # [B, M, N]
        rvalid = _valid_mask(N, ref_lengths, B, q.device) & torch.isfinite(r).all(-1)
        qvalid = _valid_mask(M, query_lengths, B, q.device) & torch.isfinite(q).all(-1)
        ok = rvalid[:, None, :] & qvalid[:, :, None] & torch.isfinite(d)
        d = torch.where(ok, d, torch.full_like(d, float("inf")))
        sd, si = torch.sort(d, dim=-1, stable=True)
        kk = min(k, N)
        sd, si = sd[..., :kk], si[..., :kk]
        okk = torch.gather(ok, 2, si)
        idx = torch.where(okk, si, torch.full_like(si, -1))
        if kk < k:
            idx = torch.cat([idx, idx.new_full((B, M, k - kk), -1)], -1)
    # Differentiable distances recomputed on the chosen neighbours (padding reads a zero row, so
    # N = 0 works too; explicit sizes, not -1, since B, M or N may be 0). A non-finite query is all
    # padding: it is zeroed first, or its NaN would leak into the gradient through 0 * NaN.
    D = r.shape[-1]
    q = torch.where(qvalid[..., None], q, torch.zeros((), dtype=acc, device=q.device))
    nbr = torch.gather(_zero_row_appended(r), 1, _pad_to_last_row(idx, N).reshape(B, M * k, 1).expand(B, M * k, D))
    dist2 = _sqdist(q[:, :, None, :], nbr.reshape(B, M, k, D))
    dist2 = torch.where(idx >= 0, dist2, torch.full_like(dist2, float("inf")))
    return dist2.to(query.dtype), idx


def _zero_row_appended(t: torch.Tensor) -> torch.Tensor:
    """``[B, N, C]`` -> ``[B, N + 1, C]`` with a zero row N: padding indices read it (also where N = 0)."""
    return torch.cat([t, t.new_zeros((t.shape[0], 1, t.shape[2]))], 1)


def _pad_to_last_row(idx: torch.Tensor, n: int) -> torch.Tensor:
    """Padding (-1) -> n, the zero row of ``_zero_row_appended``."""
    return torch.where(idx >= 0, idx, torch.full_like(idx, n))


def gather(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    V.gather_args(features, idx)
    B, N, C = features.shape
    if idx.numel() and (bool((idx < -1).any()) or bool((idx >= N).any())):
        raise IndexError(f"idx: values must lie in [-1, {N}) (N = features.shape[1]), got min "
                         f"{int(idx.min())}, max {int(idx.max())}")
    flat = idx.flatten(1) if idx.dim() > 1 else idx[:, None]  # not reshape(B, -1): B may be 0
    g = torch.gather(_zero_row_appended(features), 1, _pad_to_last_row(flat, N)[..., None].expand(-1, -1, C))
    return g.reshape(*idx.shape, C)


def weighted_gather_sum(features: torch.Tensor, idx: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    V.weighted_gather_sum_args(features, idx, weights)
    acc = _acc_dtype(features.dtype)
    g = gather(features, idx).to(acc)  # [B, M, K, C]
    w = weights.to(acc)
    if w.dim() == 3:
        w = w[..., None]
    # Padding slots contribute exactly zero, also for an Inf/NaN weight (and give it zero gradient).
    gw = torch.where((idx >= 0)[..., None], g * w, torch.zeros((), dtype=acc, device=g.device))
    return gw.sum(2).to(features.dtype)


def deform_sample(value: torch.Tensor, spatial_shapes: torch.Tensor, level_start_index: torch.Tensor,
                  loc: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Deformable-DETR's ``ms_deform_attn_core_pytorch``: per level grid_sample on ``2*loc-1``."""
    V.deform_args(value, spatial_shapes, level_start_index, loc, weight)
    V.check_spatial_shapes_sum(spatial_shapes, level_start_index, value.shape[1])
    B, S, H, D = value.shape
    _, Q, _, L, P, _ = loc.shape
    acc = _acc_dtype(value.dtype)
    out = value.new_zeros((B * H, D, Q, P), dtype=acc).sum(-1)  # [B*H, D, Q]
    shapes = spatial_shapes.tolist()
    starts = level_start_index.tolist()
    for lvl, ((h, w), s0) in enumerate(zip(shapes, starts)):
        v = value[:, s0:s0 + h * w].to(acc)  # [B, h*w, H, D]
        v = v.permute(0, 2, 3, 1).reshape(B * H, D, h, w)
        lx = loc[:, :, :, lvl].to(acc)  # [B, Q, H, P, 2]
        # The op's rule (common/bilinear.h): a sample with no corner inside the level (also a NaN or
        # Inf location) contributes 0 and gets 0 gradient whatever its weight; grid_sample alone
        # would give NaN for a non-finite location, and 0 times an Inf weight is NaN.
        px, py = lx[..., 0] * w - 0.5, lx[..., 1] * h - 0.5
        inside = (px >= -1) & (px < w) & (py >= -1) & (py < h)
        lx = torch.where(inside[..., None], lx, torch.full_like(lx, 0.5))
        grid = (2 * lx - 1).permute(0, 2, 1, 3, 4).reshape(B * H, Q, P, 2)
        sampled = F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        keep = inside.permute(0, 2, 1, 3).reshape(B * H, 1, Q, P)
        zero = torch.zeros((), dtype=acc, device=value.device)
        # the weight is masked too: an Inf weight times the zero gradient of a dropped sample is NaN
        wl = torch.where(keep, weight[:, :, :, lvl].to(acc).permute(0, 2, 1, 3).reshape(B * H, 1, Q, P), zero)
        out = out + torch.where(keep, sampled * wl, zero).sum(-1)
    return out.reshape(B, H, D, Q).permute(0, 3, 1, 2).reshape(B, Q, H * D).to(value.dtype)


def geometric_code(xyz1: torch.Tensor, xyz2: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``[p_i, q_k, q_k - p_i, |q_k - p_i|]`` -> ``[B, N, K, 10]`` (padded neighbours give zeros)."""
    q = gather(xyz2, idx)  # [B, N, K, 3], zeros for -1
    p = xyz1[:, :, None, :].expand_as(q)
    diff = q - p
    dist = torch.sqrt((diff * diff).sum(-1, keepdim=True).clamp(min=1e-20))
    code = torch.cat([p, q, diff, dist], -1)
    return torch.where((idx >= 0)[..., None], code, torch.zeros_like(code))


def cost_volume_preact(feat1: torch.Tensor, feat2: torch.Tensor, xyz1: torch.Tensor, xyz2: torch.Tensor,
                       idx: torch.Tensor, geo_weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    V.cost_volume_args(feat1, feat2, xyz1, xyz2, idx, geo_weight, bias)
    acc = _acc_dtype(feat1.dtype)
    geo = geometric_code(xyz1.to(acc), xyz2.to(acc), idx)
    out = feat1.to(acc)[:, :, None, :] + gather(feat2.to(acc), idx) + geo @ geo_weight.to(acc).t() + bias.to(acc)
    out = torch.where((idx >= 0)[..., None], out, torch.zeros_like(out))
    return out.to(feat1.dtype)


def cost_volume_first_layer(feat1: torch.Tensor, feat2: torch.Tensor, xyz1: torch.Tensor, xyz2: torch.Tensor,
                            idx: torch.Tensor, weight1: torch.Tensor, weight2: torch.Tensor, geo_weight: torch.Tensor,
                            bias: torch.Tensor) -> torch.Tensor:
    """The per-point projections (zero-padded from P to C channels) and the reference ``cost_volume_preact``."""
    V.cost_volume_first_layer_args(feat1, feat2, xyz1, xyz2, idx, weight1, weight2, geo_weight, bias)
    pad = geo_weight.shape[0] - weight1.shape[0]
    # in the inputs' dtype, as the op: autocast would turn the matmuls into bfloat16 / float16
    with autocast_off(feat1):
        p1, p2 = feat1 @ weight1.t(), feat2 @ weight2.t()
        if pad:
            p1, p2 = torch.nn.functional.pad(p1, (0, pad)), torch.nn.functional.pad(p2, (0, pad))
        return cost_volume_preact(p1, p2, xyz1, xyz2, idx, geo_weight, bias)


def softmax_aggregate(scores: torch.Tensor, values: torch.Tensor, idx: Optional[torch.Tensor] = None) -> torch.Tensor:
    V.softmax_aggregate_args(scores, values, idx)
    acc = _acc_dtype(scores.dtype)
    s = scores.to(acc)
    if idx is not None:
        s = s.masked_fill((idx < 0)[..., None], float("-inf"))
    # A channel whose scores are all -inf (every neighbour padded, say) has weights 0, output 0 and
    # gradient 0: softmax alone would give NaN there, in the output and in the gradient.
    dead = (s == float("-inf")).all(dim=2, keepdim=True)
    zero = torch.zeros((), dtype=acc, device=s.device)
    w = torch.where(dead, zero, torch.softmax(torch.where(dead, zero, s), dim=2))
    return (w * values.to(acc)).sum(2).to(scores.dtype)


def knn_interpolate(src_xyz: torch.Tensor, src_features: torch.Tensor, dst_xyz: torch.Tensor, k: int = 3,
                    src_lengths: Optional[torch.Tensor] = None, eps: float = 1e-6) -> torch.Tensor:
    """Inverse-distance KNN interpolation built from the reference ``knn`` + ``weighted_gather_sum``."""
    V.knn_interpolate_args(src_xyz, src_features, dst_xyz, k, src_lengths, eps)
    dist2, idx = knn(dst_xyz, src_xyz, k, None, src_lengths)
    w = _idw_weights(dist2, idx, eps)
    return weighted_gather_sum(src_features, idx, w.to(src_features.dtype))


def _idw_weights(dist2: torch.Tensor, idx: torch.Tensor, eps: float) -> torch.Tensor:
    """Normalised inverse-distance weights: ``w_k = (1 / max(d_k, eps)) / sum_valid``, ``d = sqrt(dist2)``.

    Padding slots (``idx == -1``) get weight 0; a neighbour at distance 0 gets ``1 / eps`` and so
    dominates (no NaN, and the clamp gives it zero gradient); all-padding rows get all-zero weights.
    Computed in float32 (float64 for float64 distances).
    """
    acc = _acc_dtype(dist2.dtype)
    d = torch.sqrt(torch.clamp(torch.where(idx >= 0, dist2, torch.ones_like(dist2)).to(acc), min=eps * eps))
    w = torch.where(idx >= 0, 1.0 / d, torch.zeros_like(d))
    return w / w.sum(-1, keepdim=True).clamp(min=1e-30)


def sample_and_group(xyz: torch.Tensor, features: Optional[torch.Tensor], npoint: int, k: int,
                     lengths: Optional[torch.Tensor] = None):
    V.sample_and_group_args(xyz, features)
    fps_idx = furthest_point_sample(xyz, npoint, lengths)
    new_xyz = gather(xyz, fps_idx)
    new_len = None if lengths is None else torch.clamp(lengths, max=npoint)
    _, nbr = knn(new_xyz, xyz, k, new_len, lengths)
    grouped_xyz = gather(xyz, nbr) - new_xyz[:, :, None, :]
    grouped_xyz = torch.where((nbr >= 0)[..., None], grouped_xyz, torch.zeros_like(grouped_xyz))
    grouped_feat = None if features is None else gather(features, nbr)
    return new_xyz, grouped_xyz, grouped_feat, fps_idx, nbr
