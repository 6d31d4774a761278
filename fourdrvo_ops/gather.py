"""Grouping: ``gather`` (index rows of a feature tensor) and ``weighted_gather_sum`` (a weighted sum
of gathered rows, the core of KNN inverse-distance interpolation and neighbour aggregation)."""
from __future__ import annotations

import torch

from . import _validate as V
from ._call import call, register_autograd
from ._loader import require_kernels

__all__ = ["gather", "weighted_gather_sum"]


def gather(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather feature rows by index: ``out[b, i..., :] = features[b, idx[b, i...], :]``.

    Args:
        features: ``[B, N, C]`` float16/bfloat16/float32/float64 (channels-last; non-contiguous is fine).
        idx: int64 ``[B, ...]`` of any shape after the batch dimension (e.g. ``[B, M]`` from FPS or
            ``[B, M, K]`` from KNN), same device as ``features``. ``-1`` is padding.

    Returns:
        ``[B, ..., C]`` (``idx.shape + (C,)``), dtype of ``features``. Padding rows (``idx == -1``) are 0.

    Index values: on CPU an index outside ``[-1, N)`` raises ``IndexError`` naming ``idx``. On CUDA the
    values are not checked (that would need a device synchronisation); any index outside ``[0, N)``
    is treated as padding (a zero row, no gradient), so a bad index never reads or writes out of
    bounds.

    Differentiable with respect to ``features``: the backward scatter-adds ``grad_out`` into a
    ``[B, N, C]`` gradient, accumulated in float32 (float64 for float64). On CUDA it uses atomics
    (shared-memory atomics for small problems, global atomics otherwise) unless
    ``torch.use_deterministic_algorithms(True)`` is set, which selects a sort-based deterministic path
    (bitwise reproducible). The CPU backward is deterministic.
    """
    require_kernels(features, "gather")
    return call(torch.ops.fourdrvo.gather.default, features, idx)


def weighted_gather_sum(features: torch.Tensor, idx: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted sum of gathered rows: ``out[b, m, :] = sum_k w[b, m, k] * features[b, idx[b, m, k], :]``.

    Args:
        features: ``[B, N, C]`` float16/bfloat16/float32/float64.
        idx: int64 ``[B, M, K]`` (``-1`` is padding), same device as ``features``.
        weights: ``[B, M, K]`` (one weight per neighbour) or ``[B, M, K, C]`` (one per neighbour and
            channel), same dtype and device as ``features``.

    Returns:
        ``[B, M, C]``, dtype of ``features``, accumulated in float32 (float64 for float64). Padding
        slots (``idx == -1``) contribute exactly zero whatever their weight (also an Inf/NaN weight).

    Index values: checked on CPU (``IndexError`` naming ``idx`` outside ``[-1, N)``); on CUDA any index
    outside ``[0, N)`` counts as padding (no check, no device sync).

    Differentiable with respect to ``features`` AND ``weights``: ``grad_weights[b, m, k]`` is the dot of
    ``grad_out[b, m]`` with the gathered row (per channel for ``[B, M, K, C]`` weights; no atomics), 0
    for padding; ``grad_features`` is a scatter of ``w * grad_out`` (CUDA: atomics, or a sort-based
    deterministic path under ``torch.use_deterministic_algorithms(True)``; CPU: deterministic).
    """
    require_kernels(features, "weighted_gather_sum")
    return call(torch.ops.fourdrvo.weighted_gather_sum.default, features, idx, weights)


# ---- fake kernels (torch.compile / export) ----------------------------------------------------------

@torch.library.register_fake("fourdrvo::gather")
def _gather_fake(features, idx):
    V.gather_args(features, idx)
    return features.new_empty((*idx.shape, features.shape[2]))


@torch.library.register_fake("fourdrvo::_gather_backward")
def _gather_backward_fake(grad_out, idx, n, deterministic):
    return grad_out.new_empty((idx.shape[0], n, grad_out.shape[-1]))


@torch.library.register_fake("fourdrvo::weighted_gather_sum")
def _wgs_fake(features, idx, weights):
    V.weighted_gather_sum_args(features, idx, weights)
    return features.new_empty((idx.shape[0], idx.shape[1], features.shape[2]))


@torch.library.register_fake("fourdrvo::_weighted_gather_sum_backward")
def _wgs_backward_fake(grad_out, features, idx, weights, deterministic):
    return torch.empty_like(features), torch.empty_like(weights)


# ---- autograd ---------------------------------------------------------------------------------------

def _gather_setup_context(ctx, inputs, output):
    features, idx = inputs
    ctx.save_for_backward(idx)
    ctx.n = features.shape[1]


def _gather_backward(ctx, grad_out):
    if not ctx.needs_input_grad[0]:
        return None, None
    (idx,) = ctx.saved_tensors
    gf = call(torch.ops.fourdrvo._gather_backward.default,  # below autograd (see _call)
        grad_out.contiguous(), idx, ctx.n, torch.are_deterministic_algorithms_enabled())
    return gf, None


def _wgs_setup_context(ctx, inputs, output):
    features, idx, weights = inputs
    ctx.save_for_backward(features, idx, weights)


def _wgs_backward(ctx, grad_out):
    if not (ctx.needs_input_grad[0] or ctx.needs_input_grad[2]):
        return None, None, None
    features, idx, weights = ctx.saved_tensors
    gf, gw = call(torch.ops.fourdrvo._weighted_gather_sum_backward.default,  # below autograd (see _call)
        grad_out.contiguous(), features, idx, weights, torch.are_deterministic_algorithms_enabled())
    return (gf if ctx.needs_input_grad[0] else None, None, gw if ctx.needs_input_grad[2] else None)


def _no_double_backward(name):
    def raise_(ctx, *grads):
        raise RuntimeError(f"fourdrvo::{name}: double backward (gradients of gradients) is not supported")
    return raise_


def _save_nothing(ctx, inputs, output):
    pass


register_autograd("fourdrvo::gather", _gather_backward, setup_context=_gather_setup_context)
register_autograd("fourdrvo::_gather_backward", _no_double_backward("gather"),
                                setup_context=_save_nothing)
register_autograd("fourdrvo::weighted_gather_sum", _wgs_backward, setup_context=_wgs_setup_context)
register_autograd("fourdrvo::_weighted_gather_sum_backward",
                                _no_double_backward("weighted_gather_sum"), setup_context=_save_nothing)
