"""Pose warp refinement (section III-C, eq. 6-9) at one level l (3, 2 or 1).

Inputs from level l+1: embedding ``E^{l+1}``, confidence ``C^{l+1}`` on the frame-1 points of that
level and the pose ``(R^{l+1}, t^{l+1})`` of ``T_{k<-k+1}``. Steps:

1. KNN interpolation (3 neighbours, inverse distance) of E^{l+1} and C^{l+1} onto the level-l
   frame-1 points: ``E^{l,knn}``, ``C^{l,knn}``.
2. Pose warping (eq. 6): ``y^{warped} = R^{l+1} y + t^{l+1}`` for the level-l frame-2 points, i.e.
   frame-(k+1) points moved into frame k, onto PC_1.
3. Cost volume of ``PC_1^l`` with ``PC_2^{l,warped}`` -> ``E^{l,coarse}``; eq. 7
   ``E^l = MLP(E^{l,knn} (+) E^{l,coarse})``; eq. 8 ``C^l = sigmoid(MLP(F_1^l (+) V^l (+) C^{l,knn}))``.
   With ``refine_embedding_and_confidence=False`` (ablation IV-e) E^l = MLP(E^{l,coarse}) and
   C^l = sigmoid(MLP(F_1^l (+) V^l)): both estimated independently at every level.
4. Residual pose ``(dEuler, dt)`` from eq. 5 on (E^l, C^l), composed as eq. 9:
   ``R^l = dR R^{l+1}``, ``t^l = dR t^{l+1} + dt`` (i.e. ``T^l = dT T^{l+1}``; PWCLO-Net's code
   rotates t by R^{l+1} instead, we follow the paper).
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import nn

from ..geometry import euler_to_matrix
from .backend import OpBackend
from .config import ModelConfig
from .confidence import PointConfidence
from .cost_volume import CostVolume
from .layers import full_precision, mlp
from .pose_head import PoseHead


def warp_points(R: torch.Tensor, t: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
    """Eq. 6: ``R [B,3,3]``, ``t [B,3]``, ``xyz [B,n,3]`` -> ``R xyz + t`` (float32, autocast off)."""
    with full_precision(xyz):
        return xyz.float() @ R.float().transpose(-1, -2) + t.float()[:, None, :]


def compose_residual(d_euler: torch.Tensor, dt: torch.Tensor, R: torch.Tensor, t: torch.Tensor
                     ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Eq. 9: ``R' = dR R``, ``t' = dR t + dt`` with ``dR = euler_to_matrix(d_euler)``.

    Zero residuals return ``(R, t)`` exactly (``euler_to_matrix(0)`` is exactly the identity).
    """
    with full_precision(R):
        dR = euler_to_matrix(d_euler.float())
        R, t, dt = R.float(), t.float(), dt.float()
        return dR @ R, (dR @ t[..., None])[..., 0] + dt


class PoseWarpRefinement(nn.Module):
    """One refinement level; see the module docstring for the data flow."""

    def __init__(self, cfg: ModelConfig, level: int) -> None:
        super().__init__()
        self.level = level
        self.refine = cfg.refine_embedding_and_confidence
        self.use_confidence = cfg.use_confidence
        self.interp_k = cfg.interp_k
        c_f = cfg.fused_channels[level - 1]
        ce = cfg.embedding_channels
        self.cost_volume = CostVolume(c_f, c_f, cfg.cv_mlp1, cfg.cv_mlp2, cfg.cv_nsample_q_refine, cfg.cv_nsample)
        self.embed = mlp(2 * ce if self.refine else ce, cfg.refine_mlp)
        self.confidence = (PointConfidence(c_f, cfg.confidence_hidden, self.refine, cfg.velocity_guidance)
                           if cfg.use_confidence else None)
        self.pose = PoseHead(ce, cfg.pose_hidden, cfg.dropout)

    def forward(self, ops: OpBackend, xyz1: torch.Tensor, f1: torch.Tensor, vel1: torch.Tensor, xyz2: torch.Tensor, f2: torch.Tensor, xyz1_coarse: torch.Tensor,
                e_coarse: torch.Tensor, c_coarse: torch.Tensor, R: torch.Tensor, t: torch.Tensor
                ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """
        Args (frame 1 = k, frame 2 = k+1, n = points of this level, n' of the coarser one):
            xyz1 ``[B,n,3]``, f1 ``[B,n,C_F]`` fused features (also the confidence input), vel1 ``[B,n,2]`` velocity input; xyz2 ``[B,n,3]``, f2 ``[B,n,C_F]``; xyz1_coarse
            ``[B,n',3]``, e_coarse ``[B,n',C_E]``, c_coarse ``[B,n',1]``; R ``[B,3,3]``, t ``[B,3]``.
        Returns:
            ``(E^l [B,n,C_E], C^l [B,n,1], R^l [B,3,3], t^l [B,3])``.
        """
        k = min(self.interp_k, xyz1_coarse.shape[1])
        interp = ops.knn_interpolate(xyz1_coarse.contiguous(), torch.cat([e_coarse, c_coarse], -1).float().contiguous(),
                                     xyz1.contiguous(), k)
        e_knn, c_knn = interp[..., :-1], interp[..., -1:]
        e_cv = self.cost_volume(ops, xyz1, f1, warp_points(R, t, xyz2), f2)
        e = self.embed(torch.cat([e_knn, e_cv], -1) if self.refine else e_cv)
        if self.confidence is None:
            c = torch.ones_like(e[..., :1])
        else:
            c = self.confidence(f1, vel1, c_knn if self.refine else None)
        d_euler, dt = self.pose(e, c)
        R_new, t_new = compose_residual(d_euler, dt, R, t)
        return e, c, R_new, t_new


__all__ = ["PoseWarpRefinement", "warp_points", "compose_residual"]
