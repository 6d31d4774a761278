"""Velocity-guided point confidence (section III-B.2, eq. 4 and eq. 8).

Velocity input per point (2 channels): ``[|v_r|, | |v_r| - median(|v_r|) |]`` where v_r is the
relative radial velocity (VoD column 4) of the point and the median is taken over the whole
input frame-1 cloud (all N points; the data layer fills clouds by duplication, so every slot is a
real point). ``torch.median`` along a dim: no host sync.

``C = sigmoid(MLP(F_PC1 (+) V))`` (eq. 4) at level 4; at the refinement levels the KNN-interpolated
coarser confidence is appended: ``C^l = sigmoid(MLP(F_PC1^l (+) V^l (+) C^{l,knn}))`` (eq. 8).
F_PC1 is taken as the *fused* frame-1 feature of that level (Radar-PointNet++ feature after
A-RCFM; the plain radar feature in the radar-only variant). The paper names it F_PC1 without
saying whether before or after fusion; using the fused one lets image evidence (e.g. a vehicle)
lower the confidence of dynamic points.
"""
from __future__ import annotations

import torch
from torch import nn

from .layers import LBR


def cloud_speed_median(v_r_cloud: torch.Tensor) -> torch.Tensor:
    """``median(|v_r|)`` over the full cloud ``[B, N]`` -> ``[B, 1]`` (lower median for even N)."""
    return torch.median(v_r_cloud.abs(), dim=1, keepdim=True).values


def velocity_features(v_r: torch.Tensor, v_r_cloud: torch.Tensor = None, median: torch.Tensor = None) -> torch.Tensor:
    """``v_r [B, n]`` of the level's points -> ``[B, n, 2] = [|v_r|, ||v_r| - median|]``; the median
    is ``cloud_speed_median(v_r_cloud)`` unless given precomputed as ``median [B, 1]``."""
    a = v_r.abs()
    med = cloud_speed_median(v_r_cloud) if median is None else median
    return torch.stack([a, (a - med).abs()], -1)


class PointConfidence(nn.Module):
    """``(f_pc [B,n,c], vel [B,n,2], prior [B,n,1] or None) -> C [B,n,1]`` in (0, 1); ``vel`` is
    ignored when ``with_velocity`` is False."""

    def __init__(self, c_feat: int, hidden: int, with_prior: bool, with_velocity: bool = True) -> None:
        super().__init__()
        self.with_prior = with_prior
        # Without velocity guidance (an ablation) the MLP sees the point features only: what is left
        # is a learned per-point weight, so the ablation isolates what the radial velocity adds.
        self.with_velocity = with_velocity
        self.hidden = LBR(c_feat + 2 * int(with_velocity) + int(with_prior), hidden)
        self.out = nn.Linear(hidden, 1)

    def forward(self, f_pc: torch.Tensor, vel: torch.Tensor, prior: torch.Tensor = None) -> torch.Tensor:
        parts = [f_pc] + ([vel] if self.with_velocity else []) + ([prior] if self.with_prior else [])
        return torch.sigmoid(self.out(self.hidden(torch.cat(parts, -1))))


__all__ = ["PointConfidence", "velocity_features", "cloud_speed_median"]
