"""Radar-PointNet++ (paper section III-A, eq. 1): the 4D radar point-cloud feature pyramid.

Each level samples n' = n/2 points by farthest point sampling, groups the K nearest neighbours of
every sample (K clamped to the points available) and encodes each group:

* the neighbours' spatial offsets S (xyz relative to the sample, 3), radial velocity V (v_r, 1)
  and intensity P (RCS, 1) go through three separate Linear+BN+ReLU branches
  (``point_encoder="unified_mlp"``: one LBR on the concatenated 5 values, ablation IV-a);
* the three branch outputs are fused (concatenation -> LBR, the "deep fusion") and average-pooled
  over the K neighbours into the aggregated feature f^{k,a};
* per neighbour, ``f_i^k (+) f^{k,a} (+) S (+) V (+) P`` -> LBR (eq. 1), then max-pooled over K
  (PointNet++'s symmetric reduction) into the sample's feature f_j'.

The input features f_i^k of the previous level are grouped (PWCLO-Net's TF code drops them; we
do not copy that bug). The sampled points keep their full 5-D information (x, y, z, v_r, RCS),
gathered from the input, so every level carries real velocities for the confidence module.
"""
from __future__ import annotations

from typing import List, Optional, Tuple

import torch
from torch import nn

from .backend import OpBackend
from .config import NUM_LEVELS, ModelConfig
from .layers import LBR, rows


class RadarSetAbstraction(nn.Module):
    """One Radar-PointNet++ level: ``n`` points -> ``npoint`` points with ``c_out`` features."""

    def __init__(self, npoint: int, k: int, c_in: int, c_out: int, branch: int, unified: bool) -> None:
        super().__init__()
        self.npoint, self.k, self.c_in, self.unified = npoint, k, c_in, unified
        if unified:
            self.embed = LBR(5, 3 * branch)
        else:
            self.embed_s = LBR(3, branch)
            self.embed_v = LBR(1, branch)
            self.embed_p = LBR(1, branch)
        self.fuse = LBR(3 * branch, 2 * branch)
        self.out = LBR(c_in + 2 * branch + 5, c_out)

    def forward(self, ops: OpBackend, x5: torch.Tensor, feat: Optional[torch.Tensor],
                xyz: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """
        Args:
            x5: ``[B, n, 5]`` float32 (x, y, z, v_r, RCS), radar frame.
            feat: ``[B, n, c_in]`` features of the previous level, or None at the input level.
            xyz: ``x5[..., :3]`` contiguous, if the caller has it (saves a copy), else None.
        Returns:
            ``(new_x5 [B, npoint, 5], new_feat [B, npoint, c_out], fps_idx [B, npoint] int64,
            new_xyz [B, npoint, 3] contiguous = new_x5[..., :3])``.
        """
        n = x5.shape[1]
        k = min(self.k, n)
        x5 = x5.contiguous()
        xyz = x5[..., :3].contiguous() if xyz is None else xyz
        # sample_and_group spelled out with the primitive ops, so the sampled points' full 5-D
        # information and the neighbours' (x5, features) come from one gather each.
        fps_idx = ops.furthest_point_sample(xyz, self.npoint)
        new_x5 = ops.gather(x5, fps_idx)                          # [B, n', 5]
        new_xyz = new_x5[..., :3].contiguous()
        _, nbr = ops.knn(new_xyz, xyz, k)                         # [B, n', K]
        carried = x5 if feat is None else torch.cat([x5, feat], -1)
        grouped = ops.gather(carried, nbr)                        # [B, n', K, 5 + c_in]
        s = grouped[..., :3] - new_xyz[:, :, None]                # S: offsets to the sample
        vp = grouped[..., 3:5]                                    # V, P: [B, n', K, 2]
        # The embedding layers run on the rows [B * n' * K, C] of the groups (no reshape round trip
        # around each BatchNorm: the eager forward is bound by dispatched ops).
        if self.unified:
            emb = self.embed(rows(torch.cat([s, vp], -1)))
        else:
            vp_rows = rows(vp)
            emb = torch.cat([self.embed_s(rows(s)), self.embed_v(vp_rows[:, :1]), self.embed_p(vp_rows[:, 1:])], -1)
        agg = self.fuse(emb).view(*nbr.shape, -1).mean(2, keepdim=True).expand(-1, -1, k, -1)  # f^{k,a}, [B, n', K, 2b]
        parts = [agg, s, vp] if feat is None else [grouped[..., 5:], agg, s, vp]  # f (+) f^{k,a} (+) S (+) V (+) P
        new_feat = self.out(torch.cat(parts, -1)).amax(2)
        return new_x5, new_feat, fps_idx, new_xyz


class RadarPointNetPP(nn.Module):
    """The 4-level pyramid: N -> N/2, N/4, N/8, N/16 points (levels 1..4), Siamese over frames."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        layers: List[RadarSetAbstraction] = []
        c_in = 0
        n = cfg.num_points
        for lvl in range(NUM_LEVELS):
            npoint = n // 2
            layers.append(RadarSetAbstraction(npoint, cfg.k_group, c_in, cfg.point_channels[lvl],
                                              cfg.branch_channels, cfg.point_encoder == "unified_mlp"))
            c_in, n = cfg.point_channels[lvl], npoint
        self.levels = nn.ModuleList(layers)

    def forward(self, ops: OpBackend, points: torch.Tensor) -> Tuple[List[torch.Tensor], List[torch.Tensor]]:
        """
        Args:
            points: ``[B, N, 5]`` float32 (x, y, z, v_r, RCS).
        Returns:
            ``(x5_levels, feat_levels)``: lists of 4 tensors, index 0 = level 1 (N/2 points) ...
            index 3 = level 4 (N/16 points); ``x5 [B, n_l, 5]``, ``feat [B, n_l, point_channels[l]]``.
        """
        xs, _, fs = self.encode(ops, points)
        return xs, fs

    def encode(self, ops: OpBackend, points: torch.Tensor
               ) -> Tuple[List[torch.Tensor], List[torch.Tensor], List[torch.Tensor]]:
        """``forward`` plus the coordinates of every level as contiguous ``[B, n_l, 3]`` tensors
        (``(x5_levels, xyz_levels, feat_levels)``): each level makes them for its KNN anyway, and
        the cost volumes and interpolations downstream would otherwise copy them again."""
        xs, xyzs, fs = [], [], []
        x5, xyz, feat = points, None, None
        for layer in self.levels:
            x5, feat, _, xyz = layer(ops, x5, feat, xyz)
            xs.append(x5)
            xyzs.append(xyz)
            fs.append(feat)
        return xs, xyzs, fs


__all__ = ["RadarPointNetPP", "RadarSetAbstraction"]
