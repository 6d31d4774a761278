"""pytorch3d.ops' ``knn_points``, ``knn_gather``, ``sample_farthest_points`` and ``ball_query``
with pytorch3d's signatures and padding conventions, on fourdrvo_ops' kernels.

pytorch3d pads with zeros where fourdrvo_ops pads with -1 / +inf: ``knn_points`` returns index 0
and distance 0 in slots beyond a cloud's ``lengths2`` and in every slot of a padded query
(``i >= lengths1[n]``); ``sample_farthest_points`` and ``ball_query`` pad indices with -1 and
points / distances with 0. These faces reproduce pytorch3d's padding, not fourdrvo_ops'.
"""
from __future__ import annotations

from collections import namedtuple
from typing import List, Optional, Tuple, Union

import torch

from .. import _validate as V
from ..fps import furthest_point_sample as _fps
from ..knn import knn as _knn

__all__ = ["knn_points", "knn_gather", "sample_farthest_points", "ball_query"]

# pytorch3d.ops.knn._KNN: a namedtuple named "KNN" with fields dists, idx, knn
_KNN = namedtuple("KNN", "dists idx knn")


def _full_lengths(lengths: Optional[torch.Tensor], batch: int, n: int, device, name: str) -> torch.Tensor:
    if lengths is None:
        return torch.full((batch,), n, dtype=torch.int64, device=device)
    V.tensor(name, lengths, dim=1)
    if lengths.shape[0] != batch:
        raise ValueError(f"{name}: expected shape ({batch},) (one length per cloud), got {tuple(lengths.shape)}")
    return lengths.to(device=device, dtype=torch.int64)


def _pair(p1: torch.Tensor, p2: torch.Tensor) -> None:
    V.tensor("p1", p1, dim=3, floating=True)
    V.tensor("p2", p2, dim=3, floating=True)
    if p1.shape[0] != p2.shape[0]:
        raise ValueError(f"p1 and p2 must have the same batch dimension, got {p1.shape[0]} and {p2.shape[0]}")
    if p1.shape[2] != p2.shape[2]:
        raise ValueError(f"p1 and p2 must have the same point dimension, got {p1.shape[2]} and {p2.shape[2]}")


def knn_points(p1: torch.Tensor, p2: torch.Tensor, lengths1: Optional[torch.Tensor] = None,
               lengths2: Optional[torch.Tensor] = None, norm: int = 2, K: int = 1, version: int = -1,
               return_nn: bool = False, return_sorted: bool = True) -> _KNN:
    """pytorch3d.ops.knn_points: the K nearest points of ``p2`` for every point of ``p1``.

    Args:
        p1: ``(N, P1, D)`` queries; p2: ``(N, P2, D)`` references (same dtype and device).
        lengths1, lengths2: optional int64 ``(N,)`` valid counts in ``[0, P1]`` / ``[0, P2]``.
        norm: 2 (squared L2). pytorch3d's ``norm=1`` (L1) is not provided: ValueError.
        K: neighbours per query (>= 1). version: accepted and ignored (pytorch3d's kernel choice).
        return_nn: also return the neighbour points. return_sorted: accepted; the neighbours
            always come in ascending distance (one valid order of pytorch3d's unsorted result).

    Returns:
        ``_KNN(dists, idx, knn)``: ``dists (N, P1, K)`` squared distances (differentiable with
        respect to p1 and p2), ``idx (N, P1, K)`` int64 into p2, both 0 in slots ``k >=
        lengths2[n]`` and for padded queries ``i >= lengths1[n]`` (pytorch3d's padding);
        ``knn (N, P1, K, D)`` = ``knn_gather(p2, idx, lengths2)`` when ``return_nn`` else None.
        Ties go to the smaller index.
    """
    _pair(p1, p2)
    if norm != 2:
        raise ValueError(f"norm: only 2 (squared L2 distance) is supported, got {norm}")
    V.positive_int("K", K)
    N, P1, _ = p1.shape
    lengths1 = _full_lengths(lengths1, N, P1, p1.device, "lengths1")
    lengths2 = _full_lengths(lengths2, N, p2.shape[1], p1.device, "lengths2")
    dist2, idx = _knn(p1, p2, K, lengths1, lengths2)
    pad = idx < 0
    dists = dist2.masked_fill(pad, 0.0)
    idx = idx.masked_fill(pad, 0)
    nn = knn_gather(p2, idx, lengths2) if return_nn else None
    return _KNN(dists=dists, idx=idx, knn=nn)


def knn_gather(x: torch.Tensor, idx: torch.Tensor, lengths: Optional[torch.Tensor] = None) -> torch.Tensor:
    """pytorch3d.ops.knn_gather: ``out[n, l, k] = x[n, idx[n, l, k]]``.

    Args:
        x: ``(N, M, U)`` features; idx: int64 ``(N, L, K)`` in ``[0, M)`` (as ``knn_points`` gives).
        lengths: optional int64 ``(N,)``: slots ``k >= lengths[n]`` are zeroed (pytorch3d's rule:
            a cloud with fewer than K points has fewer than K neighbours).

    Returns:
        ``(N, L, K, U)``, dtype of ``x``, differentiable with respect to ``x``.
    """
    V.tensor("x", x, dim=3)
    V.tensor("idx", idx, dim=3, index=True)
    if x.shape[0] != idx.shape[0]:
        raise ValueError(f"x and idx must have the same batch dimension, got {x.shape[0]} and {idx.shape[0]}")
    N, M, U = x.shape
    K = idx.shape[2]
    out = x.gather(1, idx.reshape(N, -1, 1).expand(-1, -1, U)).reshape(N, idx.shape[1], K, U)
    if lengths is not None:
        lengths = _full_lengths(lengths, N, M, x.device, "lengths")
        beyond = lengths[:, None] <= torch.arange(K, device=x.device)[None]  # [N, K]
        out = out.masked_fill(beyond[:, None, :, None], 0.0)
    return out


def sample_farthest_points(points: torch.Tensor, lengths: Optional[torch.Tensor] = None,
                           K: Union[int, List[int], torch.Tensor] = 50,
                           random_start_point: bool = False) -> Tuple[torch.Tensor, torch.Tensor]:
    """pytorch3d.ops.sample_farthest_points: iterative farthest point sampling.

    Args:
        points: ``(N, P, D)``; lengths: optional int64 ``(N,)`` valid counts.
        K: samples per cloud: an int, or a list / int64 tensor ``(N,)`` of per-cloud counts.
        random_start_point: start each cloud at a uniformly drawn valid point (torch's RNG)
            instead of point 0.

    Returns:
        ``(selected_points, selected_indices)``: ``(N, max K, D)`` float32 points (pytorch3d
        samples in float32 whatever the input dtype) padded with 0.0, and int64 ``(N, max K)``
        indices in selection order padded with -1 (slots ``>= min(K[n], lengths[n])``). Ties go
        to the smaller index, as pytorch3d's argmax does. A cloud of length 0 gets all -1
        (pytorch3d leaves index 0 in its first slot there).
    """
    V.tensor("points", points, dim=3, floating=True)
    N, P, D = points.shape
    lengths = _full_lengths(lengths, N, P, points.device, "lengths")
    if isinstance(K, int):
        V.positive_int("K", K)
        ks = torch.full((N,), K, dtype=torch.int64, device=points.device)
    else:
        ks = torch.as_tensor(K, dtype=torch.int64, device=points.device)
        if ks.shape != (N,):
            raise ValueError(f"K: expected an int or {N} per-cloud counts, got shape {tuple(ks.shape)}")
    points = points.float()
    k_max = int(ks.max()) if N else 0
    if k_max <= 0:
        return points.new_zeros((N, max(k_max, 0), D)), torch.full((N, max(k_max, 0)), -1, dtype=torch.int64,
                                                                    device=points.device)
    start = None
    if random_start_point:
        start = (torch.rand(N, device=points.device) * lengths.clamp(min=1)).long().clamp(max=(lengths - 1).clamp(min=0))
    idx = _fps(points, k_max, lengths, start)
    idx = idx.masked_fill(ks[:, None] <= torch.arange(k_max, device=points.device)[None], -1)
    selected = points.gather(1, idx.clamp(min=0)[..., None].expand(-1, -1, D)).masked_fill((idx < 0)[..., None], 0.0)
    return selected, idx


def ball_query(p1: torch.Tensor, p2: torch.Tensor, lengths1: Optional[torch.Tensor] = None,
               lengths2: Optional[torch.Tensor] = None, K: int = 500, radius: float = 0.2,
               return_nn: bool = True) -> _KNN:
    """pytorch3d.ops.ball_query: the first K points of ``p2`` (in index order, not nearest first)
    within ``radius`` of each point of ``p1``.

    A point is inside when its squared distance is below ``radius**2``. Built on
    ``fourdrvo_ops.knn`` over all of ``p2`` (the in-radius set, then the K smallest indices of
    it), so its cost is a KNN with ``k = P2``: fine at radar scale, not for large clouds.

    Returns:
        ``_KNN(dists, idx, knn)``: ``dists (N, P1, K)`` squared distances padded with 0 (and
        differentiable), ``idx (N, P1, K)`` int64 padded with -1 (too few points in the ball,
        padded queries, padded references), ``knn (N, P1, K, D)`` the points (0 in padded slots)
        when ``return_nn`` else None.
    """
    _pair(p1, p2)
    V.positive_int("K", K)
    N, P1, D = p1.shape
    P2 = p2.shape[1]
    lengths1 = _full_lengths(lengths1, N, P1, p1.device, "lengths1")
    lengths2 = _full_lengths(lengths2, N, P2, p1.device, "lengths2")
    if P2 == 0:
        empty_idx = torch.full((N, P1, K), -1, dtype=torch.int64, device=p1.device)
        nn = p1.new_zeros((N, P1, K, D)) if return_nn else None
        return _KNN(dists=p1.new_zeros((N, P1, K)), idx=empty_idx, knn=nn)
    dist2, idx = _knn(p1, p2, P2, lengths1, lengths2)
    inside = (idx >= 0) & (dist2 < radius * radius)
    # the smallest K in-ball indices: sort the slots by index, pushing the outside ones last
    key = torch.where(inside, idx, torch.full_like(idx, P2))
    key_sorted, order = key.sort(dim=2, stable=True)
    take = min(K, P2)
    key_sorted, order = key_sorted[..., :take], order[..., :take]
    keep = key_sorted < P2
    out_idx = torch.where(keep, key_sorted, torch.full_like(key_sorted, -1))
    out_d = torch.where(keep, dist2.gather(2, order), torch.zeros((), dtype=dist2.dtype, device=dist2.device))
    if take < K:
        out_idx = torch.nn.functional.pad(out_idx, (0, K - take), value=-1)
        out_d = torch.nn.functional.pad(out_d, (0, K - take), value=0.0)
    nn = None
    if return_nn:
        nn = p2.gather(1, out_idx.clamp(min=0).reshape(N, -1, 1).expand(-1, -1, D)).reshape(N, P1, K, D)
        nn = nn.masked_fill((out_idx < 0)[..., None], 0.0)
    return _KNN(dists=out_d, idx=out_idx, knn=nn)
