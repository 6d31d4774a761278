"""Multi-scale deformable attention sampling (Deformable-DETR's MSDeformAttn core)."""
from __future__ import annotations

import torch

from . import _validate as V
from ._call import call, register_autograd
from ._loader import require_kernels

__all__ = ["deform_sample"]


def deform_sample(value: torch.Tensor, spatial_shapes: torch.Tensor, level_start_index: torch.Tensor,
                  loc: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Bilinearly sample a multi-level feature map at deformable locations and sum with weights.

    ``out[b, q, h*D + d] = sum_{l, p} weight[b, q, h, l, p] * bilinear(value level l, head h,
    channel d, at loc[b, q, h, l, p])``: Deformable-DETR's ``ms_deform_attn`` with the same signature
    and semantics, without its ``im2col_step`` argument (any batch size works).

    Args:
        value: ``[B, S, H, D]`` float16/bfloat16/float32/float64: the L levels flattened row-major
            (pixel ``(y, x)`` of level ``l`` is ``S`` index ``level_start_index[l] + y * W_l + x``),
            H heads of D channels each (channels contiguous).
        spatial_shapes: int64 ``[L, 2]``, ``(H_l, W_l)`` of every level, on value's device.
        level_start_index: int64 ``[L]``, where each level starts along S
            (``[0, H_0 W_0, H_0 W_0 + H_1 W_1, ...]``), on value's device.
        loc: ``[B, Q, H, L, P, 2]`` sampling locations ``(x, y)`` normalised to ``[0, 1]`` per level
            (0 and 1 are the outer edges of the first and last pixels), value's dtype.
        weight: ``[B, Q, H, L, P]`` attention weights (not normalised by the op), value's dtype.

    Returns:
        ``[B, Q, H * D]`` of value's dtype (heads concatenated, head-major).

    Sampling: the pixel coordinate is ``x = loc_x * W_l - 0.5``, ``y = loc_y * H_l - 0.5``, bilinear
    between the 4 surrounding pixels with zero padding: exactly
    ``F.grid_sample(level, 2 * loc - 1, mode="bilinear", padding_mode="zeros", align_corners=False)``
    (``fourdrvo_ops.reference.deform_sample``), including grid_sample's floor convention on the
    boundary of the support. A sample with no corner inside its level (far outside the map, NaN or
    Inf location) contributes 0 and gets 0 gradient; corners outside read 0.

    Accumulation is in float32 for float16/bfloat16/float32 (float64 for float64). Gradients flow to
    ``value``, ``loc`` and ``weight`` (``spatial_shapes`` and ``level_start_index`` are indices). On
    CUDA the backward scatters into value's gradient with atomics unless
    ``torch.use_deterministic_algorithms(True)`` is set, which selects a sort-based gather path that
    is bitwise reproducible; the loc and weight gradients never use atomics. The CPU backward is
    deterministic by construction (each thread owns the (batch, head) slices it writes). Double
    backward is not supported.

    Checks: on the CPU the levels must tile S (``sum H_l W_l == S``, ``level_start_index`` the
    cumulative sizes), else ValueError. On CUDA those values are not checked (that would need a
    device-to-host copy, which breaks CUDA graphs and costs a sync): inconsistent levels give wrong
    numbers but stay memory-safe, since the device checks that each level lies inside value's S
    pixels and skips one that does not.
    """
    require_kernels(value, "deform_sample")
    return call(torch.ops.fourdrvo.deform_sample.default, value, spatial_shapes, level_start_index, loc, weight)


@torch.library.register_fake("fourdrvo::deform_sample")
def _deform_sample_fake(value, spatial_shapes, level_start_index, loc, weight):
    V.deform_args(value, spatial_shapes, level_start_index, loc, weight)
    B, _, H, D = value.shape
    return value.new_empty((B, loc.shape[1], H * D))


@torch.library.register_fake("fourdrvo::_deform_sample_backward")
def _deform_sample_backward_fake(grad_out, value, spatial_shapes, level_start_index, loc, weight, deterministic):
    V.deform_args(value, spatial_shapes, level_start_index, loc, weight)
    # the kernels return contiguous gradients whatever the inputs' layout
    return value.new_empty(value.shape), loc.new_empty(loc.shape), weight.new_empty(weight.shape)


def _setup_context(ctx, inputs, output):
    value, spatial_shapes, level_start_index, loc, weight = inputs
    ctx.save_for_backward(value, spatial_shapes, level_start_index, loc, weight)


def _backward(ctx, grad_out):
    value, spatial_shapes, level_start_index, loc, weight = ctx.saved_tensors
    need = ctx.needs_input_grad
    if not (need[0] or need[3] or need[4]):
        return None, None, None, None, None
    gv, gl, gw = call(torch.ops.fourdrvo._deform_sample_backward.default,  # below autograd (see _call)
        grad_out.contiguous(), value, spatial_shapes, level_start_index, loc, weight,
        torch.are_deterministic_algorithms_enabled())
    return (gv if need[0] else None, None, None, gl if need[3] else None, gw if need[4] else None)


def _no_double_backward(ctx, *grads):
    raise RuntimeError("fourdrvo::deform_sample: double backward (gradients of gradients) is not supported")


def _save_nothing(ctx, inputs, output):
    pass


register_autograd("fourdrvo::deform_sample", _backward, setup_context=_setup_context)
register_autograd("fourdrvo::_deform_sample_backward", _no_double_backward,
                                setup_context=_save_nothing)
