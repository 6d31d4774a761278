"""Small building blocks shared by the model's modules (channels-last throughout)."""
from __future__ import annotations

import contextlib
from typing import Sequence

import torch
from torch import nn

from fourdrvo_ops._autocast import autocast_off


def region(name: str):
    """``torch.profiler.record_function(name)`` while a profiler runs, else a no-op context.

    The per-module breakdown of the benchmark comes from these labels. Outside profiling (and
    always under ``torch.compile``, where the label would only add graph noise) it costs one
    Python check, so CUDA-graph capture and ``fullgraph=True`` compilation are unaffected.
    """
    if torch.compiler.is_compiling() or not torch.autograd._profiler_enabled():
        return contextlib.nullcontext()
    return torch.profiler.record_function(name)


def full_precision(x: torch.Tensor):
    """Context that switches autocast off: poses, projections and warps are computed in float32
    even in a bf16/fp16 autocast region (a bf16 pixel coordinate or warped point is ~0.3% off,
    i.e. a pixel at 640 px or decimetres at 50 m). Inputs must be cast with ``.float()``.
    Outside autocast it is a no-op context (the eager forward, bound by the host, enters this a
    dozen times)."""
    return autocast_off(x)


class LBR(nn.Module):
    """Linear -> BatchNorm -> ReLU on channels-last input ``[..., C_in] -> [..., C_out]``.

    BatchNorm statistics are taken over every leading dimension (batch, points, neighbours),
    which is what a 1x1 Conv2d + BatchNorm2d over ``[B, C, N, K]`` does in PointNet++.
    """

    def __init__(self, c_in: int, c_out: int, relu: bool = True, bn: bool = True) -> None:
        super().__init__()
        self.linear = nn.Linear(c_in, c_out, bias=not bn)
        self.bn = nn.BatchNorm1d(c_out) if bn else None
        self.relu = relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.linear(x)
        if self.bn is not None:
            y = batch_norm_rows(self.bn, y)
        return torch.relu(y) if self.relu else y


def batch_norm_rows(bn: nn.BatchNorm1d, x: torch.Tensor) -> torch.Tensor:
    """``bn`` over the channels (last dim) of ``x [..., C]``. Rows ``[M, C]`` go in as they are:
    callers that keep their activations as rows save the reshape round trip (two dispatched views
    per layer; the eager forward is bound by dispatch)."""
    return bn(x) if x.dim() == 2 else bn(x.reshape(-1, x.shape[-1])).view(x.shape)


def rows(x: torch.Tensor) -> torch.Tensor:
    """``[..., C] -> [M, C]`` (a view for the contiguous activations of the model)."""
    return x.reshape(-1, x.shape[-1])


class MLP(nn.Sequential):
    """``nn.Sequential`` of ``LBR`` / ``Linear`` layers (same parameter names) on channels-last
    input ``[..., C_in] -> [..., C_out]``. A stack of several layers runs on the rows ``[M, C]``:
    one reshape in and one out instead of two around every BatchNorm."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if len(self) == 1 or x.dim() == 2:
            return super().forward(x)
        y = super().forward(rows(x))
        return y.view(*x.shape[:-1], y.shape[-1])


def mlp(c_in: int, channels: Sequence[int], last_relu: bool = True) -> MLP:
    """A stack of ``LBR`` layers; the last one is a plain Linear when ``last_relu`` is False."""
    layers = []
    for i, c in enumerate(channels):
        last = i == len(channels) - 1
        layers.append(LBR(c_in, c) if (not last or last_relu) else nn.Linear(c_in, c))
        c_in = c
    return MLP(*layers)


__all__ = ["LBR", "MLP", "mlp", "rows", "batch_norm_rows", "region", "full_precision"]
