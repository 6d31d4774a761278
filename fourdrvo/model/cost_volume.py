"""Point-cloud association (section III-B.1): PWCLO-Net's attentive cost volume on the fused ops.

``CostVolume`` correlates frame-1 points (``xyz1, f1``, n points) with (warped) frame-2 points
(``xyz2, f2``, m points) into an embedding ``E [B, n, 64]``:

1. point-to-patch: the ``nsample_q`` nearest frame-2 points q_k of each frame-1 point p_i;
   ``pi_ik = mlp1([g_ik, f1_i, f2_k])`` with the geometric code ``g = [p, q, q-p, |q-p|]`` (10);
   attention scores ``mlp2([g_ik, pi_ik])`` (per channel, softmax over k) weight ``sum_k pi_ik``.
2. patch-to-patch: the ``nsample`` nearest frame-1 neighbours p_k of p_i;
   scores ``mlp2'([g_ik, f1_i, e_k])``, softmax over k, output ``sum_k e_k``.

The first linear layer of every MLP whose input is such a concatenation is computed by
``cost_volume_first_layer`` (per-point Linear projections of each side plus ``cost_volume_preact``
for the geometric code, one op), so the ``[B, n, K, C1 + C2 + 10]`` concatenation is never built.
In step 1 the geometric term of the score MLP's first layer comes from the same fused call (its feature
projections are zero-padded in those channels). Neighbour counts are clamped to the cloud sizes,
so no slot is padding. ``EmbeddingSetConv`` is the set-conv that turns the level-3 cost volume
into the level-4 embedding (PWCLO-Net's ``layer3_flow``, input features grouped).
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import nn

from .backend import OpBackend
from .layers import mlp


class _FusedFirstLayer(nn.Module):
    """Parameters of a first layer ``W [g, a_i, b_k] + bias`` split into ``W_a``, ``W_b`` (Linear,
    no bias) and ``W_g [C, 10]`` + ``bias [C]`` for ``cost_volume_first_layer``."""

    def __init__(self, c_a: int, c_b: int, c_out: int, c_geo_out: int) -> None:
        super().__init__()
        self.proj_a = nn.Linear(c_a, c_out, bias=False)
        self.proj_b = nn.Linear(c_b, c_out, bias=False)
        bound = 1.0 / math.sqrt(10 + c_a + c_b)
        self.geo_weight = nn.Parameter(torch.empty(c_geo_out, 10).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(c_geo_out).uniform_(-bound, bound))

    def forward(self, ops: OpBackend, a: torch.Tensor, b: torch.Tensor, xyz_a: torch.Tensor,
                xyz_b: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        # One op for projections, zero padding and the fused layer (one autograd node; the eager
        # forward is bound by dispatch). float32 at the op boundary: the op wants one dtype and the
        # geometric code needs float32, so under autocast the projections are float32 too.
        return ops.cost_volume_first_layer(a.float(), b.float(), xyz_a.float(), xyz_b.float(), idx,
                                           self.proj_a.weight, self.proj_b.weight, self.geo_weight, self.bias)


def _bn_relu(bn: Optional[nn.BatchNorm1d], x: torch.Tensor) -> torch.Tensor:
    """ReLU(BN(x)) over the last dim; ``bn`` is None once folded into the first layer (``fold.py``)."""
    if bn is None:
        return torch.relu(x)
    return torch.relu(bn(x.reshape(-1, x.shape[-1])).reshape(x.shape))


class CostVolume(nn.Module):
    """Attentive cost volume: ``(xyz1 [B,n,3], f1 [B,n,c1], xyz2 [B,m,3], f2 [B,m,c2]) -> E [B,n,mlp1[-1]]``."""

    def __init__(self, c1: int, c2: int, mlp1: Sequence[int], mlp2: Sequence[int], nsample_q: int,
                 nsample: int) -> None:
        super().__init__()
        self.nsample_q, self.nsample = nsample_q, nsample
        c0, cs = mlp1[0], mlp2[0]
        self.c0 = c0
        # Step 1: channels [0, c0) are mlp1's first layer, [c0, c0 + cs) the geometric part of the
        # score MLP's first layer.
        self.first1 = _FusedFirstLayer(c1, c2, c0, c0 + cs)
        self.bn1 = nn.BatchNorm1d(c0)
        self.mlp1 = mlp(c0, mlp1[1:])
        self.score1_pi = nn.Linear(mlp1[-1], cs, bias=False)
        self.bn_s1 = nn.BatchNorm1d(cs)
        self.score1 = mlp(cs, mlp2[1:], last_relu=False)
        # Step 2: first layer of the score MLP over [g, f1_i, e_k].
        self.first2 = _FusedFirstLayer(c1, mlp1[-1], cs, cs)
        self.bn_s2 = nn.BatchNorm1d(cs)
        self.score2 = mlp(cs, mlp2[1:], last_relu=False)

    def forward(self, ops: OpBackend, xyz1: torch.Tensor, f1: torch.Tensor, xyz2: torch.Tensor,
                f2: torch.Tensor) -> torch.Tensor:
        n, m = xyz1.shape[1], xyz2.shape[1]
        _, idx_q = ops.knn(xyz1.contiguous(), xyz2.contiguous(), min(self.nsample_q, m))
        pre = self.first1(ops, f1, f2, xyz1, xyz2, idx_q)                  # [B, n, Kq, c0 + cs]
        # split, not two slices: one cat in the backward instead of two zero-filled slice_backward
        # buffers and an add
        pre_h, pre_s = pre.split([self.c0, pre.shape[-1] - self.c0], -1)
        pi = self.mlp1(_bn_relu(self.bn1, pre_h))                          # [B, n, Kq, C]
        s1 = self.score1(_bn_relu(self.bn_s1, pre_s + self.score1_pi(pi)))
        e = ops.softmax_aggregate(s1.float().contiguous(), pi.float().contiguous(), idx_q)  # [B, n, C]
        _, idx = ops.knn(xyz1.contiguous(), xyz1.contiguous(), min(self.nsample, n))
        s2 = self.score2(_bn_relu(self.bn_s2, self.first2(ops, f1, e, xyz1, xyz1, idx)))
        return ops.softmax_aggregate(s2.float().contiguous(), ops.gather(e.contiguous(), idx), idx)


class EmbeddingSetConv(nn.Module):
    """Set-conv from the level-3 cost volume to the level-4 embedding E^4.

    Groups the K nearest level-3 points of every level-4 point (the level-4 points are the FPS
    subset of level 3 from the encoder), MLP on ``[xyz_k - xyz_i, E_k, F_i]``, max over K, where
    ``F_i`` is the level-4 frame-1 fused feature of the centre point (as PointNet++ SA layers with
    centre features; PWCLO-Net feeds its level-3 frame-1 features to the embedding-mask predictor).
    It also gives the level-4 features a consumer when the confidence (eq. 4) is ablated.
    """

    def __init__(self, c_in: int, c_center: int, channels: Sequence[int], k: int) -> None:
        super().__init__()
        self.k = k
        self.mlp = mlp(c_in + 3 + c_center, channels)

    def forward(self, ops: OpBackend, xyz_out: torch.Tensor, f_out: torch.Tensor, xyz_in: torch.Tensor,
                e_in: torch.Tensor) -> torch.Tensor:
        """``xyz_out [B,n4,3]``, ``f_out [B,n4,C_F]``, ``xyz_in [B,n3,3]``, ``e_in [B,n3,C]`` -> ``[B,n4,C']``."""
        k = min(self.k, xyz_in.shape[1])
        _, idx = ops.knn(xyz_out.contiguous(), xyz_in.contiguous(), k)
        grouped = ops.gather(torch.cat([xyz_in, e_in.float()], -1).contiguous(), idx)  # [B, n4, K, 3 + C]
        rel = grouped[..., :3] - xyz_out[:, :, None, :]
        centre = f_out[:, :, None, :].expand(-1, -1, k, -1).to(grouped.dtype)
        return self.mlp(torch.cat([rel, grouped[..., 3:], centre], -1)).amax(2)


__all__ = ["CostVolume", "EmbeddingSetConv"]
