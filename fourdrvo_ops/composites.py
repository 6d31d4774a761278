"""Composites built from the ops, for networks to reuse: KNN inverse-distance interpolation
(feature propagation / up-sampling) and PointNet++-style sample-and-group."""
from __future__ import annotations

from typing import Optional, Tuple

import torch

from . import _validate as V
from .fps import furthest_point_sample
from .gather import gather, weighted_gather_sum
from .knn import knn

__all__ = ["knn_interpolate", "sample_and_group", "idw_weights"]


def idw_weights(dist2: torch.Tensor, idx: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Normalised inverse-distance weights of KNN results.

    ``w_k = (1 / max(d_k, eps)) / sum_{valid j} (1 / max(d_j, eps))`` with ``d = sqrt(dist2)``.

    Args:
        dist2: ``[B, M, k]`` squared distances (as returned by ``knn``), any float dtype.
        idx: int64 ``[B, M, k]`` neighbour indices, ``-1`` for padding.
        eps: distance floor (> 0).

    Returns:
        ``[B, M, k]`` float32 weights (float64 for float64 ``dist2``); padding slots get 0, every row
        with at least one valid neighbour sums to 1, an all-padding row is all 0.

    Zero distance (a destination point coinciding with a source point): that neighbour's raw weight
    is ``1 / eps``, so it dominates (weight ~1, exactly 1 if all neighbours coincide) and nothing is
    NaN. Below ``eps`` the distance is clamped, so such a neighbour passes no gradient to the
    coordinates; above it the gradient flows through ``d`` to both point sets.
    """
    acc = torch.float64 if dist2.dtype == torch.float64 else torch.float32
    # 1 / max(d, eps) = rsqrt(max(d^2, eps^2)). knn's padding distance +inf gives weight 0 and
    # gradient -w^3 / 2 = 0 (no inf/NaN in autograd); masked_fill covers padding slots of other
    # distance sources. 6 ops instead of 10: knn_interpolate runs at every refinement level of the
    # dispatch-bound eager model.
    w = torch.rsqrt(dist2.to(acc).clamp(min=eps * eps)).masked_fill(idx < 0, 0.0)
    return w / w.sum(-1, keepdim=True).clamp(min=1e-30)


def knn_interpolate(src_xyz: torch.Tensor, src_features: torch.Tensor, dst_xyz: torch.Tensor, k: int = 3,
                    src_lengths: Optional[torch.Tensor] = None, eps: float = 1e-6) -> torch.Tensor:
    """Inverse-distance interpolation of source features at destination points from their k nearest
    source points (PointNet++ feature propagation, PointPWC flow up-sampling).

    ``out[b, m] = sum_k w[b, m, k] * src_features[b, idx[b, m, k]]`` with ``(dist2, idx) = knn(dst_xyz,
    src_xyz, k, None, src_lengths)`` and ``w = idw_weights(dist2, idx, eps)`` (see there: weights
    ``1 / max(sqrt(dist2), eps)`` normalised over the valid neighbours; a zero-distance neighbour
    dominates, no NaN).

    Args:
        src_xyz: ``[B, N, D]`` source coordinates (float dtype, D >= 1).
        src_features: ``[B, N, C]`` source features (float dtype; the weights are cast to it).
        dst_xyz: ``[B, M, D]`` destination coordinates, same dtype and device as ``src_xyz``.
        k: neighbours per destination point (>= 1; fewer valid sources give padding slots).
        src_lengths: optional int64 ``[B]`` valid source counts of a padded batch.
        eps: distance floor of the weights (> 0).

    Returns:
        ``[B, M, C]`` in the dtype of ``src_features``; rows with no valid source are 0.

    Differentiable with respect to ``src_features`` and, through the weights, to ``src_xyz`` and
    ``dst_xyz``. Same values and gradients as ``fourdrvo_ops.reference.knn_interpolate``.
    """
    V.knn_interpolate_args(src_xyz, src_features, dst_xyz, k, src_lengths, eps)
    dist2, idx = knn(dst_xyz, src_xyz, k, None, src_lengths)
    w = idw_weights(dist2, idx, eps)
    return weighted_gather_sum(src_features, idx, w.to(src_features.dtype))


def sample_and_group(xyz: torch.Tensor, features: Optional[torch.Tensor], npoint: int, k: int,
                     lengths: Optional[torch.Tensor] = None
                     ) -> Tuple[torch.Tensor, torch.Tensor, Optional[torch.Tensor], torch.Tensor, torch.Tensor]:
    """PointNet++ set abstraction grouping: farthest point sampling, KNN grouping around the samples,
    coordinates relative to each sample.

    Args:
        xyz: ``[B, N, 3]`` (any D >= 1) point coordinates, float dtype.
        features: optional ``[B, N, C]`` point features (any float dtype), or None.
        npoint: samples per cloud (>= 1).
        k: neighbours per sample (>= 1).
        lengths: optional int64 ``[B]`` valid point counts of a padded batch.

    Returns:
        ``(new_xyz, grouped_xyz, grouped_features, fps_idx, nbr_idx)``:
        ``new_xyz [B, npoint, D]`` the sampled points (rows of padded samples are 0);
        ``grouped_xyz [B, npoint, k, D]`` neighbour coordinates minus their sample (0 for padding);
        ``grouped_features [B, npoint, k, C]`` gathered neighbour features (0 for padding), None
        without ``features``; ``fps_idx`` int64 ``[B, npoint]`` and ``nbr_idx`` int64
        ``[B, npoint, k]`` (-1 for padding: clouds with fewer than ``npoint`` / ``k`` valid points).

    Differentiable with respect to ``xyz`` (through both gathers) and ``features``; the indices are
    not. Same values and gradients as ``fourdrvo_ops.reference.sample_and_group``.
    """
    V.sample_and_group_args(xyz, features)
    fps_idx = furthest_point_sample(xyz, npoint, lengths)
    new_xyz = gather(xyz, fps_idx)
    new_len = None if lengths is None else torch.clamp(lengths, max=npoint)
    _, nbr = knn(new_xyz.detach(), xyz.detach(), k, new_len, lengths)
    grouped_xyz = gather(xyz, nbr) - new_xyz[:, :, None, :]
    grouped_xyz = torch.where((nbr >= 0)[..., None], grouped_xyz, torch.zeros((), dtype=xyz.dtype, device=xyz.device))
    grouped_features = None if features is None else gather(features, nbr)
    return new_xyz, grouped_xyz, grouped_features, fps_idx, nbr
