"""The image feature pyramid (section III-A): ResNet basic blocks, four stages F_I^1..F_I^4.

Stage l has stride 2**(l+1) (4, 8, 16, 32), matching radar level l (N/2**l points). Every conv is
3x3 with padding 1 and stride 2 at the start of a stage, so a map of size h becomes ceil(h/2):
for 640x400 the maps are 160x100, 80x50, 40x25, 20x13. Siamese: both frames share the weights
(they are run as one batch of 2B images).
"""
from __future__ import annotations

from typing import List, Tuple

import torch
from torch import nn

from .config import NUM_LEVELS, ModelConfig


def feature_map_sizes(image_size: Tuple[int, int]) -> List[Tuple[int, int]]:
    """(h, w) of F_I^1..F_I^4 for an input of ``image_size = (H, W)``: ceil-halving 2..5 times."""
    h, w = image_size
    out = []
    for i in range(NUM_LEVELS + 1):
        h, w = (h + 1) // 2, (w + 1) // 2
        if i >= 1:
            out.append((h, w))
    return out


class BasicBlock(nn.Module):
    """ResNet basic block: conv3x3-BN-ReLU-conv3x3-BN + (projected) shortcut, ReLU."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.short = None
        if stride != 1 or c_in != c_out:
            self.short = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + (x if self.short is None else self.short(x)))


class ImagePyramid(nn.Module):
    """``img [B, 3, H, W]`` in [0, 1] -> 4 maps ``[B, image_channels[l], h_l, w_l]`` (strides 4..32)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        stem_c = max(16, cfg.image_channels[0] // 2)
        self.stem = nn.Sequential(nn.Conv2d(3, stem_c, 3, 2, 1, bias=False), nn.BatchNorm2d(stem_c), nn.ReLU())
        stages = []
        c_in = stem_c
        for c in cfg.image_channels:
            blocks = [BasicBlock(c_in, c, 2)] + [BasicBlock(c, c, 1) for _ in range(cfg.image_blocks_per_stage - 1)]
            stages.append(nn.Sequential(*blocks))
            c_in = c
        self.stages = nn.ModuleList(stages)
        # ImageNet statistics: a fixed, documented input normalisation (not learned).
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, img: torch.Tensor) -> List[torch.Tensor]:
        x = self.stem((img - self.mean) / self.std)
        out = []
        for stage in self.stages:
            x = stage(x)
            out.append(x)
        return out


__all__ = ["ImagePyramid", "BasicBlock", "feature_map_sizes"]
