"""Training loss (eq. 10-12) with the learnable uncertainty weights s_e, s_t.

Per estimate level l: ``L_e = ||eula_gt - eula^l||_2`` and ``L_t = ||t_gt - t^l||_2`` (L2 norm of
the 3-vector per sample, averaged over the batch),
``L^l = L_e exp(-s_e) + s_e + L_t exp(-s_t) + s_t`` (eq. 11), ``L = sum_l lambda_l L^l`` (eq. 12)
with ``lambda = 8, 4, 2, 1`` for levels 4, 3, 2, 1 (coarsest estimate weighted most). s_e and s_t
start at -2.5 and 0 and are shared by all levels. The total can be negative (the s terms), so
learning is judged on L_e and L_t themselves.
"""
from __future__ import annotations

from typing import Dict, Mapping, Sequence

import torch
from torch import nn


def _l2(x: torch.Tensor) -> torch.Tensor:
    # sqrt with a tiny floor: the gradient of ||x|| at exactly 0 would be NaN.
    return torch.sqrt((x * x).sum(-1) + 1e-12)


class OdometryLoss(nn.Module):
    def __init__(self, levels: Sequence[int], level_weights: Sequence[float], init_s_e: float = -2.5,
                 init_s_t: float = 0.0) -> None:
        super().__init__()
        self.levels = tuple(levels)
        # level_weights are indexed by level 4, 3, 2, 1 (index 0 = level 4).
        w = [level_weights[4 - lvl] for lvl in self.levels]
        self.register_buffer("weights", torch.tensor(w, dtype=torch.float32), persistent=False)
        self.s_e = nn.Parameter(torch.tensor(float(init_s_e)))
        self.s_t = nn.Parameter(torch.tensor(float(init_s_t)))

    def forward(self, out: Mapping[str, torch.Tensor], batch: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """
        Args:
            out: the network output (``euler [B, L, 3]``, ``t [B, L, 3]``, levels coarse -> fine).
            batch: ``euler_gt [B, 3]``, ``t_gt [B, 3]`` of ``T_{k<-k+1}``.
        Returns:
            dict with ``loss`` (scalar), ``L_e [L]``, ``L_t [L]`` (per level, coarse -> fine) and
            ``L_e_final``, ``L_t_final`` (finest level).
        """
        e_gt = batch["euler_gt"].to(out["euler"].dtype)[:, None, :]
        t_gt = batch["t_gt"].to(out["t"].dtype)[:, None, :]
        L_e = _l2(e_gt - out["euler"]).mean(0)                   # [L]
        L_t = _l2(t_gt - out["t"]).mean(0)
        per_level = L_e * torch.exp(-self.s_e) + self.s_e + L_t * torch.exp(-self.s_t) + self.s_t
        return {"loss": (self.weights * per_level).sum(), "L_e": L_e, "L_t": L_t,
                "L_e_final": L_e[-1], "L_t_final": L_t[-1]}


__all__ = ["OdometryLoss"]
