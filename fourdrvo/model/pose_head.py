"""Pose regression (eq. 5): ``eula = MLP(AVG(C * E))``, ``t = MLP(AVG(C * E))``.

``AVG`` is the confidence-weighted mean over the points, ``g = sum_i c_i e_i / (sum_i c_i + 1e-6)``:
dividing by the total confidence (rather than by n) keeps g on the scale of the embeddings
whatever the confidences are, and with ``use_confidence=False`` (c_i = 1) it is the plain average
pooling. Two separate MLPs (Linear-ReLU-Dropout-Linear) regress the Euler angles (rx, ry, rz,
radians, ``R = Rz Ry Rx``) and the translation (metres) of ``T_{k<-k+1}``; at a refinement level
the same head regresses the residual (dEuler, dt).
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import nn


def confidence_pool(e: torch.Tensor, c: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """``e [B, n, C]``, ``c [B, n, 1]`` -> ``[B, C]`` confidence-weighted mean."""
    return (c * e).sum(1) / (c.sum(1) + eps)


def _regressor(c_in: int, hidden: int, dropout: float) -> nn.Sequential:
    head = nn.Sequential(nn.Linear(c_in, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, 3))
    # Small last layer: the first estimate starts near the identity, which keeps the warps of the
    # refinement levels sane at the start of training.
    nn.init.normal_(head[-1].weight, std=1e-3)
    nn.init.zeros_(head[-1].bias)
    return head


class PoseHead(nn.Module):
    """``(E [B,n,C], C [B,n,1]) -> (euler [B,3], t [B,3])``."""

    def __init__(self, c_in: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.rot = _regressor(c_in, hidden, dropout)
        self.trans = _regressor(c_in, hidden, dropout)

    def forward(self, e: torch.Tensor, c: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        g = confidence_pool(e, c)
        return self.rot(g), self.trans(g)


__all__ = ["PoseHead", "confidence_pool"]
