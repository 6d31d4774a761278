"""4DRVO-Net (Fig. 2): Radar-PointNet++ + image pyramid -> A-RCFM -> cost volume -> confidence ->
pose -> pose-warp refinement, on an op backend ("custom" = fourdrvo_ops, "reference" = pure PyTorch).

Input batch (the data layer's frame-pair dict):
    ``pc1``, ``pc2``: float32 ``[B, N, 5]`` = (x, y, z, v_r, RCS) in the radar frame of frames k, k+1
        (N = ``cfg.num_points``; every slot is a real point: the data layer fills short clouds by
        duplication, so there are no ``lengths``; v_r is VoD's relative radial velocity, column 4);
    ``img1``, ``img2``: float32 ``[B, 3, H, W]`` in [0, 1] with (H, W) = ``cfg.image_size``;
    ``K``: ``[B, 3, 3]`` intrinsics of that image size; ``T_cam_radar``: ``[B, 4, 4]``.
    (``euler_gt``, ``t_gt``, ``T_gt`` are only read by the loss.) Images, K and T_cam_radar are not
    needed by the radar-only variant (``fusion="none"``).
Output dict (estimates coarse -> fine, i.e. levels ``cfg.estimate_levels`` = (4, 3, 2, 1)):
    ``euler [B, L, 3]`` (rx, ry, rz radians, R = Rz Ry Rx) and ``t [B, L, 3]`` (metres) of
    ``T_{k<-k+1}`` (maps frame-(k+1) points into frame k); ``T [B, 4, 4]`` the finest estimate;
    ``confidence [B, n]`` and ``confidence_xyz [B, n, 3]``: point confidence of the finest level on
    its frame-1 points.

Both frames go through the Siamese encoders as one batch of 2B. The forward has no host syncs
(no ``.item()``, no data-dependent shapes), so it can be captured in a CUDA graph and compiled with
``torch.compile(fullgraph=True)`` when the backend's ops are custom ops.
"""
from __future__ import annotations

from typing import Dict, Mapping, Optional, Union

import torch
from torch import nn

from ..geometry import euler_to_matrix, make_pose, matrix_to_euler_traceable
from .backend import OpBackend, get_backend
from .config import NUM_LEVELS, ModelConfig
from .confidence import PointConfidence, cloud_speed_median, velocity_features
from .cost_volume import CostVolume, EmbeddingSetConv
from .fold import is_folded
from .fusion import make_fusion, project_levels
from .image_pyramid import ImagePyramid, feature_map_sizes
from .layers import full_precision, region
from .loss import OdometryLoss
from .pose_head import PoseHead
from .radar_pointnet import RadarPointNetPP
from .refinement import PoseWarpRefinement

INITIAL_LEVEL = 3  # the initial cost volume is built on the N/8 points
POSE_LEVEL = 4     # the initial pose is regressed from the N/16-point embedding


class FourDRVONet(nn.Module):
    """The network. ``backend`` is "custom", "reference" or an ``OpBackend``; switch with ``set_backend``."""

    def __init__(self, cfg: Optional[ModelConfig] = None, backend: Union[str, OpBackend] = "custom") -> None:
        super().__init__()
        self.cfg = cfg = cfg if cfg is not None else ModelConfig()
        self.set_backend(backend)
        self.point_encoder = RadarPointNetPP(cfg)
        if cfg.uses_images:
            self.image_encoder = ImagePyramid(cfg)
            sizes = feature_map_sizes(cfg.image_size)
            # One fusion module per level whose fused feature is consumed (keys "1".."4"): levels 3
            # and 4 always, 2 and 1 only when refined there (no dead parameters in the ablations).
            self.fusion = nn.ModuleDict({
                str(lvl): make_fusion(cfg.fusion, cfg.point_channels[lvl - 1], cfg.image_channels[lvl - 1],
                                      cfg.fusion_channels, cfg.heads, cfg.points_per_head, 2 ** (lvl + 1),
                                      sizes[lvl - 1], cfg.min_depth)
                for lvl in self.fused_levels(cfg)})
        else:
            self.image_encoder = None
            self.fusion = None
        c3 = cfg.fused_channels[INITIAL_LEVEL - 1]
        self.cost_volume = CostVolume(c3, c3, cfg.cv_mlp1, cfg.cv_mlp2, cfg.cv_nsample_q_initial, cfg.cv_nsample)
        self.embedding = EmbeddingSetConv(cfg.embedding_channels, cfg.fused_channels[POSE_LEVEL - 1], cfg.embed_mlp,
                                          cfg.k_group)
        self.confidence = (PointConfidence(cfg.fused_channels[POSE_LEVEL - 1], cfg.confidence_hidden, False,
                                           cfg.velocity_guidance)
                           if cfg.use_confidence else None)
        self.pose_head = PoseHead(cfg.embedding_channels, cfg.pose_hidden, cfg.dropout)
        self.refinement = nn.ModuleList(PoseWarpRefinement(cfg, lvl) for lvl in cfg.estimate_levels[1:])
        self.criterion = OdometryLoss(cfg.estimate_levels, cfg.level_weights, cfg.init_s_e, cfg.init_s_t)

    @staticmethod
    def fused_levels(cfg: ModelConfig):
        """Levels whose fused features are used: 3 (initial cost volume), 4 (confidence) and the
        refinement levels."""
        return tuple(sorted({INITIAL_LEVEL, POSE_LEVEL, *cfg.estimate_levels[1:]}))

    def set_backend(self, backend: Union[str, OpBackend]) -> "FourDRVONet":
        self.ops = backend if isinstance(backend, OpBackend) else get_backend(backend)
        return self

    def train(self, mode: bool = True) -> "FourDRVONet":
        if mode and is_folded(self):
            raise RuntimeError("this FourDRVONet has its BatchNorms folded (fourdrvo.model.fold_batchnorm): "
                               "it is an inference copy and cannot be trained; train the original model")
        return super().train(mode)

    @property
    def estimate_levels(self):
        return self.cfg.estimate_levels

    def forward(self, batch: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        ops, cfg = self.ops, self.cfg
        pc1, pc2 = batch["pc1"], batch["pc2"]
        B = pc1.shape[0]
        with region("radar_pointnet"):
            xs, xyzs, fs = self.point_encoder.encode(ops, torch.cat([pc1, pc2], 0))
        if self.image_encoder is not None:
            img = torch.cat([batch["img1"], batch["img2"]], 0)
            with region("image_pyramid"):
                fmaps = self.image_encoder(img)
            K = torch.cat([batch["K"], batch["K"]], 0)
            T_cr = torch.cat([batch["T_cam_radar"], batch["T_cam_radar"]], 0)
            hw = (img.shape[-2], img.shape[-1])
            with region("fusion"):
                feats = self._fuse(ops, xyzs, fs, fmaps, K, T_cr, hw, B)
        else:
            feats = fs
        # Split the Siamese batch back into frame 1 (k) and frame 2 (k+1). The coordinates are the
        # encoder's contiguous ones (a batch slice stays contiguous): every op downstream (KNN, cost
        # volume, interpolation) wants them contiguous and would otherwise copy the same slice
        # again (~30 copies per forward).
        xyz1 = [x[:B] for x in xyzs]
        xyz2 = [x[B:] for x in xyzs]
        f1 = [f[:B] for f in feats]
        f2 = [f[B:] for f in feats[:POSE_LEVEL - 1]]  # frame-2 features of levels 1..3 (cost volumes)
        med = cloud_speed_median(pc1[..., 3])  # once per cloud, shared by all levels
        # One (elementwise) velocity_features call for the frame-1 points of all levels.
        vel1 = list(velocity_features(torch.cat([x[:B, :, 3] for x in xs], 1), median=med)
                    .split([x.shape[1] for x in xs], 1))

        i3, i4 = INITIAL_LEVEL - 1, POSE_LEVEL - 1
        with region("cost_volume"):
            e3 = self.cost_volume(ops, xyz1[i3], f1[i3], xyz2[i3], f2[i3])
            e = self.embedding(ops, xyz1[i4], f1[i4], xyz1[i3], e3)
        with region("confidence"):
            c = (self.confidence(f1[i4], vel1[i4]) if self.confidence is not None
                 else torch.ones_like(e[..., :1]))
        with region("pose_head"):
            euler, t = self.pose_head(e, c)
            euler, t = euler.float(), t.float()
            with full_precision(euler):
                R = euler_to_matrix(euler)
        Rs, ts = [], [t]
        with region("refinement"):
            prev = i4
            for ref in self.refinement:
                i = ref.level - 1
                e, c, R, t = ref(ops, xyz1[i], f1[i], vel1[i], xyz2[i], f2[i], xyz1[prev], e, c, R, t)
                Rs.append(R)
                ts.append(t)
                prev = i
        with full_precision(R):
            # The Euler angles of all refined levels in one batched call (elementwise math: the
            # same values as one call per level, a third of the dispatched ops).
            eulers = euler[:, None] if not Rs else torch.cat(
                [euler[:, None], matrix_to_euler_traceable(torch.stack(Rs, 1))], 1)
            T = make_pose(R, t)
        return {"euler": eulers, "t": torch.stack(ts, 1), "T": T,
                "confidence": c[..., 0].float(), "confidence_xyz": xyz1[prev]}

    def _fuse(self, ops: OpBackend, xyzs, fs, fmaps, K, T_cr, hw, B: int):
        """Fused features of the levels in ``self.fusion`` (radar features elsewhere: never read).
        Level 4 is only consumed through frame 1 (eq. 4 confidence, level-4 embedding): fused for
        frame 1 only. The points of all levels are projected in one call (``project_levels``)."""
        fusers = [(int(key) - 1, fuse) for key, fuse in self.fusion.items()]
        projecting = [(i, fuse) for i, fuse in fusers if fuse.projects]
        projections = dict(zip((i for i, _ in projecting), project_levels(
            [xyzs[i] for i, _ in projecting], K, T_cr, [f.stride for _, f in projecting], hw,
            self.cfg.min_depth))) if projecting else {}
        feats = list(fs)
        for i, fuse in fusers:
            proj = projections.get(i)
            if i < POSE_LEVEL - 1:
                feats[i] = fuse(ops, xyzs[i], fs[i], fmaps[i], K, T_cr, hw, projection=proj)
            else:
                proj = None if proj is None else (proj[0][:B], proj[1][:B])
                feats[i] = fuse(ops, xyzs[i][:B], fs[i][:B], fmaps[i][:B], K[:B], T_cr[:B], hw,
                                projection=proj)
        return feats

    def loss(self, out: Mapping[str, torch.Tensor], batch: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """Eq. 10-12 on the output of ``forward`` (see ``OdometryLoss``)."""
        return self.criterion(out, batch)


def build_model(cfg: Optional[ModelConfig] = None, backend: Union[str, OpBackend] = "custom") -> FourDRVONet:
    return FourDRVONet(cfg, backend)


__all__ = ["FourDRVONet", "build_model", "INITIAL_LEVEL", "POSE_LEVEL"]
