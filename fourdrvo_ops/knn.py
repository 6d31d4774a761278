"""K nearest neighbours (differentiable squared distances)."""
from __future__ import annotations

from typing import Optional, Tuple

import torch

from . import _validate as V
from ._call import call, register_autograd
from ._loader import require_kernels

__all__ = ["knn"]


def knn(query: torch.Tensor, ref: torch.Tensor, k: int, query_lengths: Optional[torch.Tensor] = None,
        ref_lengths: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """Exact k nearest neighbours of every query point among the reference points of its cloud.

    Args:
        query: ``[B, M, D]`` float16/bfloat16/float32/float64, D >= 1 (else ValueError naming it).
        ref: ``[B, N, D]``, same dtype and device as ``query``.
        k: neighbours per query (1 <= k < 2^31; k > N is fine, the extra slots are padding; k <= 32
            takes the register fast path on CUDA). A k whose output ``[B, M, k]`` cannot be counted
            or allocated raises an error naming k and the output shape.
        query_lengths, ref_lengths: optional int64 ``[B]`` valid counts of padded batches.

    Returns:
        ``(dist2, idx)``: ``dist2 [B, M, k]`` (dtype of query) squared L2 distances ascending,
        ``idx [B, M, k]`` int64 indices into ``ref``. Ties go to the smaller index. Slots beyond the
        number of valid reference points, all slots of padded queries (``m >= query_lengths[b]``)
        and of queries with a NaN/Inf coordinate are ``idx = -1``, ``dist2 = +inf``. Reference
        points with a NaN/Inf coordinate are never neighbours.

    Distances are accumulated in float32 (float64 for float64 input). ``dist2`` is differentiable
    with respect to ``query`` and ``ref`` (d dist2 / d q = 2 (q - r)); padded slots get no gradient.
    The backward on CUDA scatters with atomics into ``ref``'s gradient unless
    ``torch.use_deterministic_algorithms(True)`` is set, which selects a sort-based deterministic path.
    """
    require_kernels(query, "knn")
    return call(torch.ops.fourdrvo.knn.default, query, ref, k, query_lengths, ref_lengths)


@torch.library.register_fake("fourdrvo::knn")
def _knn_fake(query, ref, k, query_lengths=None, ref_lengths=None):
    V.knn_args(query, ref, k, query_lengths, ref_lengths)
    B, M, _ = query.shape
    return query.new_empty((B, M, k)), query.new_empty((B, M, k), dtype=torch.int64)


@torch.library.register_fake("fourdrvo::_knn_backward")
def _knn_backward_fake(grad_dist2, query, ref, idx, deterministic):
    return torch.empty_like(query), torch.empty_like(ref)


def _knn_setup_context(ctx, inputs, output):
    query, ref, _k, _ql, _rl = inputs
    _, idx = output
    ctx.save_for_backward(query, ref, idx)
    ctx.mark_non_differentiable(idx)


def _knn_backward(ctx, grad_dist2, _grad_idx):
    query, ref, idx = ctx.saved_tensors
    if not (ctx.needs_input_grad[0] or ctx.needs_input_grad[1]):
        return None, None, None, None, None
    gq, gr = call(torch.ops.fourdrvo._knn_backward.default,  # below autograd (see _call)
        grad_dist2.contiguous(), query, ref, idx, torch.are_deterministic_algorithms_enabled())
    return (gq if ctx.needs_input_grad[0] else None, gr if ctx.needs_input_grad[1] else None, None, None, None)


def _no_double_backward(ctx, *grads):
    raise RuntimeError("fourdrvo::knn: double backward (gradients of gradients) is not supported")


def _save_nothing(ctx, inputs, output):
    pass


register_autograd("fourdrvo::knn", _knn_backward, setup_context=_knn_setup_context)
register_autograd("fourdrvo::_knn_backward", _no_double_backward, setup_context=_save_nothing)
