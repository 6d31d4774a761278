"""torch_cluster's ``fps`` and ``knn`` with torch_cluster's conventions, on fourdrvo_ops' kernels.

torch_cluster works on flat point tensors ``[N, D]`` with a sorted batch vector ``batch [N]``
(example of each point; None means one example); fourdrvo_ops on padded ``[B, N, D]`` with
``lengths [B]``. These faces pack the flat batch into the padded layout, run the op and unpack
its result into torch_cluster's: ``fps`` gives flat indices into ``src``, ``knn`` an edge list
``[2, E]`` (row 0: index into ``y``, row 1: index into ``x``). Packing reads the example sizes
on the host (one device synchronisation, as torch_cluster's own CPU path has).
"""
from __future__ import annotations

from typing import Optional, Tuple, Union

import torch

from .. import _validate as V
from ..fps import furthest_point_sample as _fps
from ..knn import knn as _knn

__all__ = ["fps", "knn"]


def _flat(name: str, t: torch.Tensor) -> torch.Tensor:
    V.tensor(name, t, floating=True)
    if t.dim() == 1:
        t = t.view(-1, 1)
    if t.dim() != 2:
        raise ValueError(f"{name}: expected a [N, D] (or [N]) tensor, got {t.dim()}-D shape {tuple(t.shape)}")
    return t


def _batch_vector(name: str, batch: Optional[torch.Tensor], n: int, device) -> torch.Tensor:
    if batch is None:
        return torch.zeros(n, dtype=torch.int64, device=device)
    V.tensor(name, batch, dim=1)
    if batch.numel() != n:
        raise ValueError(f"{name}: expected {n} entries (one per point), got {batch.numel()}")
    batch = batch.to(device=device, dtype=torch.int64)
    if n and bool((batch[1:] < batch[:-1]).any()):
        raise ValueError(f"{name}: must be sorted (torch_cluster's convention: points grouped by example)")
    if n and int(batch[0]) < 0:
        raise ValueError(f"{name}: example indices must be >= 0, got {int(batch[0])}")
    return batch


def _pack(x: torch.Tensor, batch: torch.Tensor, num_examples: int) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flat ``x [N, D]`` + sorted ``batch`` -> ``(padded [B, Nmax, D], lengths [B], ptr [B], pos [N])``:
    point i lands at ``padded[batch[i], pos[i]]``; ``ptr[b]`` is the flat index of example b's first point."""
    if batch.numel() and int(batch[-1]) >= num_examples:
        raise ValueError(f"batch_size: {num_examples} examples, but the batch vector names example {int(batch[-1])}")
    lengths = torch.bincount(batch, minlength=num_examples)
    ptr = torch.cumsum(lengths, 0) - lengths
    pos = torch.arange(x.shape[0], device=x.device) - ptr[batch]
    n_max = int(lengths.max()) if num_examples else 0
    padded = x.new_zeros((num_examples, n_max, x.shape[1]))
    padded[batch, pos] = x
    return padded, lengths, ptr, pos


def _num_examples(batch_size: Optional[int], *batches: torch.Tensor) -> int:
    if batch_size is not None:
        V.positive_int("batch_size", batch_size)
        return batch_size
    return max((int(b.max()) + 1 for b in batches if b.numel()), default=1)


def fps(src: torch.Tensor, batch: Optional[torch.Tensor] = None, ratio: Union[float, torch.Tensor] = 0.5,
        random_start: bool = True, batch_size: Optional[int] = None) -> torch.Tensor:
    """torch_cluster.fps: farthest point sampling of each example of a flat batch.

    Args:
        src: ``[N, D]`` (or ``[N]``) points; batch: optional sorted int64 ``[N]`` example index.
        ratio: fraction of each example to sample, in ``(0, 1]``: a float or a tensor of one
            ratio per example (``[B]``) or one for all (0-D / ``[1]``).
        random_start: start each example at a uniformly drawn point (torch's RNG) instead of its
            first point. batch_size: number of examples (saves reading ``batch.max()``).

    Returns:
        int64 ``[sum_b ceil(ratio_b * n_b)]``: indices into ``src``, example by example, each in
        selection order. Ties go to the smaller index.
    """
    src = _flat("src", src)
    batch = _batch_vector("batch", batch, src.shape[0], src.device)
    B = _num_examples(batch_size, batch)
    ratios = torch.as_tensor(ratio, dtype=torch.float32, device=src.device).reshape(-1)
    if ratios.numel() not in (1, B):
        raise ValueError(f"ratio: expected a float or {B} per-example ratios, got {ratios.numel()}")
    if bool(((ratios <= 0) | (ratios > 1)).any()):
        raise ValueError(f"ratio: must lie in (0, 1], got {ratios.tolist()}")
    padded, lengths, ptr, _ = _pack(src, batch, B)
    ks = torch.ceil(lengths.to(torch.float32) * ratios).long()
    k_max = int(ks.max()) if B else 0
    if k_max == 0:
        return torch.empty(0, dtype=torch.int64, device=src.device)
    start = None
    if random_start:
        start = torch.minimum((torch.rand(B, device=src.device) * lengths).long(), (lengths - 1).clamp(min=0))
    idx = _fps(padded, k_max, lengths, start)
    keep = torch.arange(k_max, device=src.device)[None] < ks[:, None]
    return (idx + ptr[:, None])[keep]


def knn(x: torch.Tensor, y: torch.Tensor, k: int, batch_x: Optional[torch.Tensor] = None,
        batch_y: Optional[torch.Tensor] = None, cosine: bool = False, num_workers: int = 1,
        batch_size: Optional[int] = None) -> torch.Tensor:
    """torch_cluster.knn: for each point of ``y`` the ``k`` nearest points of ``x`` in its example.

    Args:
        x: ``[N, D]`` (or ``[N]``) references; y: ``[M, D]`` queries (same dtype and device).
        k: neighbours per query (>= 1). batch_x, batch_y: optional sorted int64 example vectors.
        cosine: rank by cosine distance ``1 - cos(a, b)`` (the L2 ranking of unit vectors) instead
            of Euclidean distance. num_workers: accepted and ignored (the op uses torch's threads).
        batch_size: number of examples (saves reading the batch vectors' maxima).

    Returns:
        int64 ``[2, E]``: ``row`` indices into ``y``, ``col`` indices into ``x``; query by query,
        each query's neighbours nearest first (ties to the smaller index). A query whose example
        has fewer than k points of ``x`` gets only those (E is the total).
    """
    x = _flat("x", x)
    y = _flat("y", y)
    V.same_dtype(x=x, y=y)
    V.same_device(x=x, y=y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"x and y must have the same point dimension, got {x.shape[1]} and {y.shape[1]}")
    V.positive_int("k", k)
    batch_x = _batch_vector("batch_x", batch_x, x.shape[0], x.device)
    batch_y = _batch_vector("batch_y", batch_y, y.shape[0], x.device)
    B = _num_examples(batch_size, batch_x, batch_y)
    if cosine:
        x = torch.nn.functional.normalize(x, dim=1)
        y = torch.nn.functional.normalize(y, dim=1)
    px, lx, ptr_x, _ = _pack(x, batch_x, B)
    py, ly, _, pos_y = _pack(y, batch_y, B)
    _, idx = _knn(py, px, k, ly, lx)  # [B, My, k], -1 padded
    nbr = idx[batch_y, pos_y]  # [M, k]: the neighbours of each flat query, in y's order
    valid = nbr >= 0
    row = torch.arange(y.shape[0], device=x.device)[:, None].expand_as(nbr)
    col = nbr + ptr_x[batch_y][:, None]
    return torch.stack([row[valid], col[valid]], dim=0)
