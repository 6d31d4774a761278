"""Radar-camera fusion (section III-A, eq. 2-3): A-RCFM and the Table IV-c alternatives.

All modules map radar features ``F_PC [B, n, c]`` of one level plus that level's image map
``F_I [B, C_I, h, w]`` to the fused feature ``F = F_PC (+) F_{I<-P}`` of ``c + fusion_channels``
channels (``fusion="none"``: F = F_PC, radar only).

Projection (eq. 2): ``uv = (1/Z) K_l (T_cam_radar PC)_{1:3}`` with ``K_l = diag(1/s, 1/s, 1) K``,
the intrinsics of the full-resolution network image scaled to the feature map of stride s; uv is
continuous with pixel edges at integers (pixel j covers [j, j+1), centre j + 0.5), so the
normalised location of ``deform_sample`` is ``loc = uv_l / (w_l, h_l)`` (Deformable-DETR semantics,
``align_corners=False``). A point is *valid* when its camera depth exceeds ``min_depth`` and it
projects inside the image; invalid points sample at the image centre and their image term is
multiplied by 0 (no boolean indexing, no NaN/Inf from the division by Z).
"""
from __future__ import annotations

import math
from typing import List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ..geometry import project_points
from .backend import OpBackend
from .layers import full_precision

_NEG = -1.0e4  # additive attention bias of masked keys (finite: a fully masked row stays finite)


def project_to_level(xyz: torch.Tensor, K: torch.Tensor, T_cam_radar: torch.Tensor, stride: int,
                     image_hw: Tuple[int, int], min_depth: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """Project radar points onto the feature map of stride ``stride``.

    Args:
        xyz: ``[B, n, 3]`` radar-frame points; K: ``[B, 3, 3]`` intrinsics of the network image;
        T_cam_radar: ``[B, 4, 4]``; image_hw: (H, W) of the network image.
    Returns:
        ``(uv_l [B, n, 2], valid [B, n] float 0/1)``: feature-map pixel coordinates (invalid points
        moved to the map centre) and the validity mask.
    """
    H, W = image_hw
    with full_precision(xyz):
        xyz, K, T_cam_radar = xyz.float(), K.float(), T_cam_radar.float()
        # Arithmetic, not torch.tensor(...): a host-to-device copy would break CUDA-graph capture.
        K_l = torch.cat([K[..., :2, :] / stride, K[..., 2:, :]], -2)
        uv_l, depth = project_points(K_l, T_cam_radar, xyz)
    u_img, v_img = uv_l[..., 0] * stride, uv_l[..., 1] * stride
    valid = (depth > min_depth) & (u_img >= 0) & (u_img < W) & (v_img >= 0) & (v_img < H)
    centre = torch.stack([torch.full_like(u_img, W / (2.0 * stride)), torch.full_like(v_img, H / (2.0 * stride))], -1)
    uv_l = torch.where(valid[..., None], uv_l, centre)
    return uv_l, valid.to(xyz.dtype)


def project_levels(xyz_levels: Sequence[torch.Tensor], K: torch.Tensor, T_cam_radar: torch.Tensor,
                   strides: Sequence[int], image_hw: Tuple[int, int], min_depth: float
                   ) -> List[Tuple[torch.Tensor, torch.Tensor]]:
    """``project_to_level`` of several levels' points (``xyz_levels[i] [B, n_i, 3]`` at stride
    ``strides[i]``) by one projection of their concatenation onto the network image.

    The eager forward is bound by per-op dispatch and a projection is ~30 small ops, so this runs
    them once instead of once per level. The result is bitwise the per-level one: the strides are
    powers of two, so scaling K by 1/stride (there) and scaling the pixel coordinates by 1/stride
    (here) are exact and commute with the rest; validity is decided in network-image pixels in both.
    """
    if any(s & (s - 1) for s in strides):
        raise ValueError(f"project_levels: strides must be powers of two, got {tuple(strides)}")
    sizes = [x.shape[1] for x in xyz_levels]
    uv, valid = project_to_level(torch.cat(list(xyz_levels), 1), K, T_cam_radar, 1, image_hw, min_depth)
    return [(u / s, v) for u, v, s in zip(uv.split(sizes, 1), valid.split(sizes, 1), strides)]


def _merge_heads(att: torch.Tensor) -> torch.Tensor:
    """``[B, heads, n, D] -> [B, n, heads*D]`` (head-major), by concatenation rather than
    ``transpose().reshape()``: the memory layout of ``scaled_dot_product_attention``'s output differs
    between kernels (and between fake and real tensors under torch.compile), and a reshape that the
    tracer turned into a view would then fail at run time."""
    return torch.cat(att.unbind(1), -1)


def _shape_tensors(hw: Tuple[int, int], device) -> Tuple[torch.Tensor, torch.Tensor]:
    return (torch.tensor([list(hw)], dtype=torch.int64, device=device),
            torch.zeros(1, dtype=torch.int64, device=device))


class _LevelShapes(nn.Module):
    """Holds ``spatial_shapes [1, 2]`` and ``level_start_index [1]`` of one map as buffers, so no
    host-to-device copy happens in forward (CUDA-graph capture forbids it)."""

    def __init__(self, hw: Tuple[int, int]) -> None:
        super().__init__()
        self.hw = tuple(hw)
        shapes, start = _shape_tensors(hw, "cpu")
        self.register_buffer("spatial_shapes", shapes, persistent=False)
        self.register_buffer("level_start_index", start, persistent=False)
        # 1 / (w, h): turns feature-map pixels into deform_sample's normalised locations.
        self.register_buffer("inv_size", torch.tensor([1.0 / hw[1], 1.0 / hw[0]]), persistent=False)

    def check(self, fmap: torch.Tensor) -> None:
        if tuple(fmap.shape[-2:]) != self.hw:
            raise ValueError(f"image feature map is {tuple(fmap.shape[-2:])}, the model was built for "
                             f"{self.hw}: resize images to ModelConfig.image_size")


class ARCFM(nn.Module):
    """Adaptive 4D radar-camera fusion module (eq. 3) for one level.

    ``Q = F_PC W_P``; offsets ``dp`` (pixels of this map) and weights ``A`` (softmax over the points
    of each head) are linear in Q; ``deform_sample`` gives ``F_hat = sum_k A_k F_I(p + dp_k)`` per
    head (the value projection of F_I is split into heads as in Deformable-DETR); then multi-head
    cross attention with queries Q over keys ``F_hat W_K`` / values ``F_hat W_V`` of all valid points
    of the cloud; output projection -> ``F_{I<-P}``, concatenated with F_PC.
    """

    def __init__(self, c_point: int, c_img: int, d: int, heads: int, points: int, stride: int,
                 hw: Tuple[int, int], min_depth: float) -> None:
        super().__init__()
        self.d, self.heads, self.points, self.stride, self.min_depth = d, heads, points, stride, min_depth
        self.shapes = _LevelShapes(hw)
        self.w_p = nn.Linear(c_point, d)
        self.offset = nn.Linear(d, heads * points * 2)
        self.weight = nn.Linear(d, heads * points)
        self.value = nn.Linear(c_img, d)
        self.w_k = nn.Linear(d, d)
        self.w_v = nn.Linear(d, d)
        self.out = nn.Linear(d, d)
        self._reset_offsets()

    def _reset_offsets(self) -> None:
        # Deformable-DETR initialisation: head h looks in direction 2*pi*h/heads, point p at radius p+1 px.
        nn.init.zeros_(self.offset.weight)
        ang = torch.arange(self.heads, dtype=torch.float32) * (2.0 * math.pi / self.heads)
        grid = torch.stack([ang.cos(), ang.sin()], -1)
        grid = grid / grid.abs().max(-1, keepdim=True).values
        grid = grid[:, None, :] * torch.arange(1, self.points + 1, dtype=torch.float32)[None, :, None]
        with torch.no_grad():
            self.offset.bias.copy_(grid.reshape(-1))
        nn.init.zeros_(self.weight.weight)
        nn.init.zeros_(self.weight.bias)

    projects = True  # takes ``projection=project_to_level(xyz, ..., self.stride, ...)`` precomputed

    def forward(self, ops: OpBackend, xyz: torch.Tensor, f_pc: torch.Tensor, fmap: torch.Tensor,
                K: torch.Tensor, T_cam_radar: torch.Tensor, image_hw: Tuple[int, int],
                projection: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> torch.Tensor:
        self.shapes.check(fmap)
        B, n, _ = f_pc.shape
        h, w = self.shapes.hw
        Hh, P, D = self.heads, self.points, self.d // self.heads
        uv, valid = projection if projection is not None else \
            project_to_level(xyz, K, T_cam_radar, self.stride, image_hw, self.min_depth)
        q = self.w_p(f_pc)                                                   # Q^P [B, n, d]
        dp = self.offset(q).view(B, n, Hh, 1, P, 2)
        # Clamp keeps huge learned offsets finite and cheap; beyond [0, 1] the zero padding gives 0 anyway.
        loc = ((uv.view(B, n, 1, 1, 1, 2) + dp.float()) * self.shapes.inv_size).clamp(-0.5, 1.5)
        a = torch.softmax(self.weight(q).float().view(B, n, Hh, P), -1).view(B, n, Hh, 1, P)
        value = self.value(fmap.flatten(2).transpose(1, 2)).view(B, h * w, Hh, D)
        # The ops take one dtype for all float inputs: sample in float32 (also under autocast).
        f_hat = ops.deform_sample(value.float().contiguous(), self.shapes.spatial_shapes, self.shapes.level_start_index,
                                  loc.contiguous(), a.contiguous())          # [B, n, d]
        f_hat = f_hat * valid[..., None]
        qh = q.view(B, n, Hh, D).transpose(1, 2)
        kh = self.w_k(f_hat).view(B, n, Hh, D).transpose(1, 2)
        vh = self.w_v(f_hat).view(B, n, Hh, D).transpose(1, 2)
        bias = ((1.0 - valid) * _NEG).view(B, 1, 1, n).to(q.dtype)
        att = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=bias)    # [B, heads, n, D]
        fused = self.out(_merge_heads(att))
        any_valid = valid.amax(1).view(B, 1, 1)                              # no valid key: no image term
        return torch.cat([f_pc, fused * any_valid], -1)


class ConcatFusion(nn.Module):
    """Table IV-c "feature concatenation": the bilinear image feature at the projected point,
    linearly projected, concatenated with F_PC (no interaction)."""

    def __init__(self, c_point: int, c_img: int, d: int, stride: int, hw: Tuple[int, int], min_depth: float) -> None:
        super().__init__()
        self.d, self.stride, self.min_depth = d, stride, min_depth
        self.shapes = _LevelShapes(hw)
        self.value = nn.Linear(c_img, d)

    projects = True

    def forward(self, ops, xyz, f_pc, fmap, K, T_cam_radar, image_hw, projection=None):
        self.shapes.check(fmap)
        B, n, _ = f_pc.shape
        h, w = self.shapes.hw
        uv, valid = projection if projection is not None else \
            project_to_level(xyz, K, T_cam_radar, self.stride, image_hw, self.min_depth)
        loc = (uv * self.shapes.inv_size).view(B, n, 1, 1, 1, 2).contiguous()
        wgt = valid.view(B, n, 1, 1, 1).contiguous()
        value = self.value(fmap.flatten(2).transpose(1, 2)).view(B, h * w, 1, self.d)
        f_img = ops.deform_sample(value.float().contiguous(), self.shapes.spatial_shapes, self.shapes.level_start_index, loc, wgt)
        return torch.cat([f_pc, f_img], -1)


class TransformerFusion(nn.Module):
    """Table IV-c "transformer attention": every radar query attends to every pixel of the map
    (plain multi-head cross attention, no projection-guided selection)."""

    def __init__(self, c_point: int, c_img: int, d: int, heads: int) -> None:
        super().__init__()
        self.d, self.heads = d, heads
        self.w_p = nn.Linear(c_point, d)
        self.w_k = nn.Linear(c_img, d)
        self.w_v = nn.Linear(c_img, d)
        self.out = nn.Linear(d, d)

    projects = False  # attends to every pixel: no projection

    def forward(self, ops, xyz, f_pc, fmap, K, T_cam_radar, image_hw, projection=None):
        B, n, _ = f_pc.shape
        D = self.d // self.heads
        pix = fmap.flatten(2).transpose(1, 2)                                # [B, h*w, C_I]
        qh = self.w_p(f_pc).view(B, n, self.heads, D).transpose(1, 2)
        kh = self.w_k(pix).view(B, -1, self.heads, D).transpose(1, 2)
        vh = self.w_v(pix).view(B, -1, self.heads, D).transpose(1, 2)
        att = F.scaled_dot_product_attention(qh, kh, vh)
        return torch.cat([f_pc, self.out(_merge_heads(att))], -1)


def make_fusion(kind: str, c_point: int, c_img: int, d: int, heads: int, points: int, stride: int,
                hw: Tuple[int, int], min_depth: float) -> nn.Module:
    if kind == "arcfm":
        return ARCFM(c_point, c_img, d, heads, points, stride, hw, min_depth)
    if kind == "concat":
        return ConcatFusion(c_point, c_img, d, stride, hw, min_depth)
    if kind == "transformer":
        return TransformerFusion(c_point, c_img, d, heads)
    raise ValueError(f"fusion: no module for {kind!r}")


__all__ = ["ARCFM", "ConcatFusion", "TransformerFusion", "make_fusion", "project_to_level", "project_levels"]
