"""Attentive cost volume (PWCLO-Net / PointPWC): fused first cost layer and softmax aggregation.

The first layer of the cost MLP, ``Linear(concat(f1_i, f2_k, geo(p_i, q_k)))`` over every point i
and its K neighbours k, splits exactly into per-point projections of each frame's features plus a
projection of the 10-channel geometric code; ``cost_volume_preact`` gathers and sums those per
neighbour in one kernel, so the ``B*N*K*(C1+C2+10)`` concatenation is never materialised.
``softmax_aggregate`` is the per-channel softmax over the K neighbours followed by the weighted sum,
also one kernel (and one for its backward). The attentive cost volume module built on them is the
model's (``fourdrvo.model.cost_volume.CostVolume``); the library keeps the ops and the functions that
compose them (``geometric_code``, ``cost_volume_linear``).
"""
from __future__ import annotations

from types import ModuleType
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from . import _validate as V
from ._autocast import autocast_off
from ._call import call, register_autograd
from ._loader import require_kernels

__all__ = ["cost_volume_preact", "cost_volume_first_layer", "softmax_aggregate", "geometric_code",
           "cost_volume_linear"]


# --------------------------------------------------------------------------------------------
# cost_volume_preact

def cost_volume_preact(feat1: torch.Tensor, feat2: torch.Tensor, xyz1: torch.Tensor, xyz2: torch.Tensor,
                       idx: torch.Tensor, geo_weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """Pre-activation of the cost MLP's first layer for every point and neighbour, fused.

    ``out[b, i, k] = feat1[b, i] + feat2[b, idx[b, i, k]] + geo(p_i, q_k) @ geo_weight.T + bias`` with
    ``p_i = xyz1[b, i]``, ``q_k = xyz2[b, idx[b, i, k]]`` and the geometric code
    ``geo = [p_i (3), q_k (3), q_k - p_i (3), |q_k - p_i| (1)]`` (10 channels, in this order). With
    ``feat1 = f1 @ W1.T`` and ``feat2 = f2 @ W2.T`` computed per point by the caller, this equals
    ``Linear(concat(f1_i, f2_k, geo))`` with weight ``[W1 | W2 | geo_weight]`` (see
    ``cost_volume_linear``), without materialising the concatenation.

    Args:
        feat1: ``[B, N, C]`` float16/bfloat16/float32/float64, per-point projection of frame 1.
        feat2: ``[B, M, C]``, per-point projection of frame 2 (same dtype and device everywhere).
        xyz1: ``[B, N, 3]`` query points (frame 1).
        xyz2: ``[B, M, 3]`` points of frame 2.
        idx: int64 ``[B, N, K]`` neighbours of each query in xyz2 (e.g. from ``fourdrvo_ops.knn``);
            -1 marks padding. On CPU a value outside ``[-1, M)`` raises IndexError; on CUDA (no host
            synchronisation allowed) it is treated as padding.
        geo_weight: ``[C, 10]`` weight of the geometric code (a Linear weight, any strides).
        bias: ``[C]``.

    Returns:
        ``[B, N, K, C]`` of the input dtype. Padded neighbours give zero rows and no gradient.
        ``|q - p|`` is ``sqrt(max(|q - p|^2, 1e-20))``: finite gradient 0 at zero distance, as in
        ``fourdrvo_ops.reference.geometric_code``.

    Accumulation is float32 for float16/bfloat16/float32 (float64 for float64). Differentiable with
    respect to every floating input. The CUDA backward scatters into feat2's and xyz2's gradients
    with atomics unless ``torch.use_deterministic_algorithms(True)`` is set, which selects a
    sort-based deterministic path; the gradients of geo_weight and bias are reduced in a fixed order
    on every path (bitwise reproducible). Double backward is not supported.
    """
    require_kernels(feat1, "cost_volume_preact")
    return call(torch.ops.fourdrvo.cost_volume_preact.default, feat1, feat2, xyz1, xyz2, idx, geo_weight, bias)


def _contiguous_empty(t: torch.Tensor, shape=None) -> torch.Tensor:
    return torch.empty(tuple(t.shape) if shape is None else shape, dtype=t.dtype, device=t.device)


@torch.library.register_fake("fourdrvo::cost_volume_preact")
def _cost_volume_preact_fake(feat1, feat2, xyz1, xyz2, idx, geo_weight, bias):
    V.cost_volume_args(feat1, feat2, xyz1, xyz2, idx, geo_weight, bias)
    B, N, C = feat1.shape
    return feat1.new_empty((B, N, idx.shape[2], C))


@torch.library.register_fake("fourdrvo::_cost_volume_preact_backward")
def _cost_volume_preact_backward_fake(grad_out, feat1, feat2, xyz1, xyz2, idx, geo_weight, deterministic):
    return (_contiguous_empty(feat1), _contiguous_empty(feat2), _contiguous_empty(xyz1), _contiguous_empty(xyz2),
            _contiguous_empty(geo_weight), _contiguous_empty(feat1, (feat1.shape[2],)))


def _cv_setup_context(ctx, inputs, output):
    feat1, feat2, xyz1, xyz2, idx, geo_weight, _bias = inputs
    ctx.save_for_backward(feat1, feat2, xyz1, xyz2, idx, geo_weight)


def _cv_backward(ctx, grad_out):
    need = ctx.needs_input_grad
    if not any(need):
        return (None,) * 7
    feat1, feat2, xyz1, xyz2, idx, geo_weight = ctx.saved_tensors
    # below autograd in a plain backward (see _call)
    grads = call(torch.ops.fourdrvo._cost_volume_preact_backward.default,
                 grad_out, feat1, feat2, xyz1, xyz2, idx, geo_weight, torch.are_deterministic_algorithms_enabled())
    g1, g2, gx1, gx2, gw, gb = grads
    return (g1 if need[0] else None, g2 if need[1] else None, gx1 if need[2] else None, gx2 if need[3] else None,
            None, gw if need[5] else None, gb if need[6] else None)


# --------------------------------------------------------------------------------------------
# cost_volume_first_layer

def cost_volume_first_layer(feat1: torch.Tensor, feat2: torch.Tensor, xyz1: torch.Tensor, xyz2: torch.Tensor,
                            idx: torch.Tensor, weight1: torch.Tensor, weight2: torch.Tensor, geo_weight: torch.Tensor,
                            bias: torch.Tensor) -> torch.Tensor:
    """The whole first layer of a cost MLP from raw per-point features, as one op.

    ``out = cost_volume_preact(pad(feat1 @ weight1.T), pad(feat2 @ weight2.T), xyz1, xyz2, idx,
    geo_weight, bias)``, where ``pad`` appends ``C - P`` zero channels. With ``P = C`` and
    ``[weight1 | weight2 | geo_weight]`` the weight of a ``Linear(C1 + C2 + 10, C)`` this is
    ``Linear(concat(feat1_i, feat2_k, geo(p_i, q_k)))`` (``cost_volume_linear`` passes it so);
    ``P < C`` is a layer whose last ``C - P`` channels see only the geometric code (4DRVO-Net's
    score MLP shares the fused call that way).

    Args:
        feat1: ``[B, N, C1]`` frame-1 features; feat2: ``[B, M, C2]`` frame-2 features.
        xyz1: ``[B, N, 3]``, xyz2: ``[B, M, 3]``; idx: int64 ``[B, N, K]`` into frame 2 (-1 = padding).
        weight1: ``[P, C1]``, weight2: ``[P, C2]`` (any strides: column slices of a Linear weight
            are read in place); geo_weight: ``[C, 10]``; bias: ``[C]``; ``P <= C``.
        All floating tensors share one dtype (float16/bfloat16/float32/float64) and device.

    Returns:
        ``[B, N, K, C]``, zero rows for padded neighbours. Differentiable with respect to every
        floating input; the same values and gradients as ``fourdrvo_ops.reference.cost_volume_first_layer``
        (the projections are the same matmuls; the CUDA backward's atomics as in ``cost_volume_preact``).

    Why an op: forward and backward are one autograd node whose backward is one op
    (``_cost_volume_first_layer_backward``, ``csrc/cost_volume_first_layer.cpp``) instead of ~12
    autograd nodes; at radar scale the layer is bound by host time.
    """
    require_kernels(feat1, "cost_volume_first_layer")
    return call(torch.ops.fourdrvo.cost_volume_first_layer.default, feat1, feat2, xyz1, xyz2, idx, weight1, weight2,
                                                              geo_weight, bias)


@torch.library.register_fake("fourdrvo::cost_volume_first_layer")
def _cost_volume_first_layer_fake(feat1, feat2, xyz1, xyz2, idx, weight1, weight2, geo_weight, bias):
    V.cost_volume_first_layer_args(feat1, feat2, xyz1, xyz2, idx, weight1, weight2, geo_weight, bias)
    return feat1.new_empty((feat1.shape[0], feat1.shape[1], idx.shape[2], geo_weight.shape[0]))


@torch.library.register_fake("fourdrvo::_cost_volume_first_layer_backward")
def _cost_volume_first_layer_backward_fake(grad_out, feat1, feat2, xyz1, xyz2, idx, weight1, weight2, geo_weight,
                                           deterministic):
    return (_contiguous_empty(feat1), _contiguous_empty(feat2), _contiguous_empty(xyz1), _contiguous_empty(xyz2),
            _contiguous_empty(weight1), _contiguous_empty(weight2), _contiguous_empty(geo_weight),
            _contiguous_empty(feat1, (geo_weight.shape[0],)))


def _cvfl_setup_context(ctx, inputs, output):
    feat1, feat2, xyz1, xyz2, idx, weight1, weight2, geo_weight, _bias = inputs
    ctx.save_for_backward(feat1, feat2, xyz1, xyz2, idx, weight1, weight2, geo_weight)


def _cvfl_backward(ctx, grad_out):
    need = ctx.needs_input_grad
    if not any(need):
        return (None,) * 9
    feat1, feat2, xyz1, xyz2, idx, weight1, weight2, geo_weight = ctx.saved_tensors
    g = call(torch.ops.fourdrvo._cost_volume_first_layer_backward.default,  # below autograd (see _call)
             grad_out, feat1, feat2, xyz1, xyz2, idx, weight1, weight2, geo_weight,
             torch.are_deterministic_algorithms_enabled())
    # g: feat1, feat2, xyz1, xyz2, weight1, weight2, geo_weight, bias; the op's inputs have idx at 4
    return (g[0] if need[0] else None, g[1] if need[1] else None, g[2] if need[2] else None,
            g[3] if need[3] else None, None, g[4] if need[5] else None, g[5] if need[6] else None,
            g[6] if need[7] else None, g[7] if need[8] else None)


def _cvfl_autocast_off(*args):
    """The op under autocast: run with autocast off (it computes in its inputs' dtype; its nested
    matmuls would otherwise be cast to float16 / bfloat16)."""
    with autocast_off(args[0]):
        return torch.ops.fourdrvo.cost_volume_first_layer.default(*args)


_LIB = torch.library.Library("fourdrvo", "IMPL")
for _key in ("AutocastCPU", "AutocastCUDA"):
    _LIB.impl("cost_volume_first_layer", _cvfl_autocast_off, _key)


# --------------------------------------------------------------------------------------------
# softmax_aggregate

def softmax_aggregate(scores: torch.Tensor, values: torch.Tensor, idx: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Per-channel softmax of ``scores`` over the K neighbours, then the weighted sum of ``values``.

    ``out[b, n, c] = sum_k softmax_k(scores[b, n, :, c])[k] * values[b, n, k, c]``, in one kernel.

    Args:
        scores: ``[B, N, K, C]`` float16/bfloat16/float32/float64 attention logits.
        values: ``[B, N, K, C]``, same dtype and device.
        idx: optional int64 ``[B, N, K]``: neighbours with ``idx < 0`` (padding) are excluded from
            the softmax. Only the sign is read.

    Returns:
        ``[B, N, C]`` of the input dtype. Where every neighbour of (b, n) is padded (or every score of
        a channel is -inf) the output is 0 and the gradient is 0. The softmax is max-subtracted and
        accumulated in float32 (float64 for float64 input). NaN scores give NaN (undefined).

    Differentiable with respect to scores and values; the backward is one kernel with no atomics
    (deterministic). Double backward is not supported.
    """
    require_kernels(scores, "softmax_aggregate")
    return call(torch.ops.fourdrvo.softmax_aggregate.default, scores, values, idx)


@torch.library.register_fake("fourdrvo::softmax_aggregate")
def _softmax_aggregate_fake(scores, values, idx=None):
    V.softmax_aggregate_args(scores, values, idx)
    B, N, _, C = scores.shape
    return scores.new_empty((B, N, C))


@torch.library.register_fake("fourdrvo::_softmax_aggregate_backward")
def _softmax_aggregate_backward_fake(grad_out, scores, values, idx):
    return _contiguous_empty(scores), _contiguous_empty(values)


def _sa_setup_context(ctx, inputs, output):
    scores, values, idx = inputs
    ctx.save_for_backward(scores, values, idx)


def _sa_backward(ctx, grad_out):
    need = ctx.needs_input_grad
    if not (need[0] or need[1]):
        return None, None, None
    scores, values, idx = ctx.saved_tensors
    # below autograd in a plain backward (see _call)
    gs, gv = call(torch.ops.fourdrvo._softmax_aggregate_backward.default, grad_out, scores, values, idx)
    return (gs if need[0] else None, gv if need[1] else None, None)


def _no_double_backward_cv(ctx, *grads):
    raise RuntimeError("fourdrvo::cost_volume_preact: double backward (gradients of gradients) is not supported")


def _no_double_backward_sa(ctx, *grads):
    raise RuntimeError("fourdrvo::softmax_aggregate: double backward (gradients of gradients) is not supported")


def _save_nothing(ctx, inputs, output):
    pass


def _no_double_backward_cvfl(ctx, *grads):
    raise RuntimeError("fourdrvo::cost_volume_first_layer: double backward (gradients of gradients) is not supported")


register_autograd("fourdrvo::cost_volume_preact", _cv_backward, setup_context=_cv_setup_context)
register_autograd("fourdrvo::softmax_aggregate", _sa_backward, setup_context=_sa_setup_context)
register_autograd("fourdrvo::cost_volume_first_layer", _cvfl_backward,
                                setup_context=_cvfl_setup_context)
# The backward ops: under create_graph the backward records them, and these raise.
register_autograd("fourdrvo::_cost_volume_preact_backward", _no_double_backward_cv,
                                setup_context=_save_nothing)
register_autograd("fourdrvo::_softmax_aggregate_backward", _no_double_backward_sa,
                                setup_context=_save_nothing)
register_autograd("fourdrvo::_cost_volume_first_layer_backward", _no_double_backward_cvfl,
                                setup_context=_save_nothing)


# --------------------------------------------------------------------------------------------
# composites

def geometric_code(xyz1: torch.Tensor, xyz2: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """The 10-channel geometric code ``[p_i, q_k, q_k - p_i, |q_k - p_i|]`` -> ``[B, N, K, 10]``.

    ``xyz1 [B, N, 3]``, ``xyz2 [B, M, 3]``, ``idx`` int64 ``[B, N, K]`` into xyz2 (-1 = padding, giving
    a zero row). ``|q - p| = sqrt(max(|q - p|^2, 1e-20))`` like ``cost_volume_preact``. Built on the
    ``gather`` op (differentiable, no host synchronisation); the same contract as ``reference.geometric_code``.
    """
    from .gather import gather

    q = gather(xyz2, idx)
    p = xyz1[:, :, None, :].expand_as(q)
    diff = q - p
    dist = torch.sqrt((diff * diff).sum(-1, keepdim=True).clamp(min=1e-20))
    code = torch.cat([p, q, diff, dist], -1)
    return torch.where((idx >= 0)[..., None], code, torch.zeros((), dtype=code.dtype, device=code.device))


def cost_volume_linear(linear: nn.Linear, feat1: torch.Tensor, feat2: torch.Tensor, xyz1: torch.Tensor,
                       xyz2: torch.Tensor, idx: torch.Tensor, backend: Optional[ModuleType] = None) -> torch.Tensor:
    """``linear(concat(feat1_i, feat2_k, geo(p_i, q_k)))`` for every point and neighbour, fused.

    ``linear`` is an ``nn.Linear(C1 + C2 + 10, C)`` whose input is ordered ``[f1 (C1), f2 (C2), geo (10)]``
    (geo as in ``geometric_code``); ``feat1 [B, N, C1]``, ``feat2 [B, M, C2]``, ``idx [B, N, K]`` into frame 2.
    The weight splits into ``[W1 | W2 | Wg]``: ``feat1 @ W1.T`` and ``feat2 @ W2.T`` are computed per
    point and ``cost_volume_preact`` adds them per neighbour with ``geo @ Wg.T + bias``. The result is
    the same function as the concatenated layer (the same parameters and state dict), ``[B, N, K, C]``,
    with zero rows for padded neighbours. ``backend``: a module with ``cost_volume_preact``
    (default ``fourdrvo_ops``; ``fourdrvo_ops.reference`` for the reference).
    """
    c1, c2 = feat1.shape[-1], feat2.shape[-1]
    if linear.in_features != c1 + c2 + 10:
        raise ValueError(f"linear: expected in_features = C1 + C2 + 10 = {c1 + c2 + 10}, got {linear.in_features}")
    if linear.bias is None:
        raise ValueError("linear: expected a Linear with a bias")
    be = _resolve_backend(backend)
    # One split, not three slices: its backward is a single cat into the weight's gradient, where
    # three slices cost three zero-filled slice_backward buffers and two adds (8 kernels -> 1; the
    # radar-scale layer is bound by launches).
    w1, w2, wg = linear.weight.split([c1, c2, 10], dim=1)
    if hasattr(be, "cost_volume_first_layer"):
        return be.cost_volume_first_layer(feat1, feat2, xyz1, xyz2, idx, w1, w2, wg, linear.bias)
    return be.cost_volume_preact(F.linear(feat1, w1), F.linear(feat2, w2), xyz1, xyz2, idx, wg, linear.bias)


def _resolve_backend(backend: Optional[ModuleType]) -> ModuleType:
    if backend is None:
        import fourdrvo_ops

        return fourdrvo_ops
    return backend
