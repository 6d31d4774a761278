"""Farthest point sampling (and, built on it, ``sample_and_group`` in ``fourdrvo_ops.composites``)."""
from __future__ import annotations

from typing import Optional

import torch

from . import _validate as V
from ._call import call
from ._loader import require_kernels

__all__ = ["furthest_point_sample"]


def furthest_point_sample(points: torch.Tensor, k: int, lengths: Optional[torch.Tensor] = None,
                          start_idx: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Iterative farthest point sampling.

    Args:
        points: ``[B, N, D]`` float16/bfloat16/float32/float64 (any D >= 1, else ValueError naming
            points; D=3 has the fast CUDA path).
            Non-contiguous tensors are fine.
        k: number of samples per cloud (1 <= k < 2^31; k > N gives padding). An output ``[B, k]`` that
            cannot be allocated raises an error naming k and the shape.
        lengths: optional int64 ``[B]``: cloud b uses points ``[0, lengths[b])`` (padded batches).
        start_idx: optional int64 ``[B]``: first sample of each cloud (default 0). On CPU an entry
            outside ``[0, lengths[b])`` raises; on CUDA (no host sync allowed) it is clamped to 0.

    Returns:
        int64 ``[B, k]`` indices into each cloud, in selection order. Cloud b fills
        ``min(k, lengths[b])`` slots; the rest are -1 (so a zero-length cloud is all -1).

    Rules (identical on CPU, CUDA and ``fourdrvo_ops.reference``, so indices agree bit for bit):
        * distances are squared L2 accumulated in float32 (float64 for float64 input), summed in
          coordinate order without fused multiply-add;
        * the next sample is the point whose distance to the already chosen set is largest; ties go
          to the smallest index; if fewer distinct points than k exist, indices repeat;
        * points with a NaN/Inf coordinate are never chosen unless no finite point is left (or one
          is the start point); NaN coordinates are not an error (checking would need a device sync).
    Not differentiable (indices); gather the points with ``fourdrvo_ops.gather`` for gradients.
    """
    require_kernels(points, "furthest_point_sample")
    return call(torch.ops.fourdrvo.furthest_point_sample.default, points, k, lengths, start_idx)


@torch.library.register_fake("fourdrvo::furthest_point_sample")
def _fps_fake(points, k, lengths=None, start_idx=None):
    V.fps_args(points, k, lengths, start_idx)
    return points.new_empty((points.shape[0], k), dtype=torch.int64)
