"""Inference-time BatchNorm folding: an eval copy of a ``FourDRVONet`` with fewer kernels.

In eval mode a BatchNorm is a per-channel affine map ``y = a * x + c`` with
``a = gamma / sqrt(running_var + eps)`` and ``c = beta - a * running_mean``. When it follows a
linear map (Linear, Conv2d, or the fused first layer of the cost volume, whose pre-activation is a
sum of per-point projections plus a geometric projection plus a bias), the affine map can be
folded into that linear map's weight rows and bias. The eager forward on a GPU is bound by the
number of dispatched ops (one kernel launch and ~10 us of host work each), so removing every
BatchNorm (66 ops per forward in the default config) is a direct latency win. With the BatchNorms
gone the three S / V / P branches of each Radar-PointNet++ level (three Linear + ReLU on 3, 1 and
1 input channels, then a concatenation) are one block-diagonal Linear + ReLU on the 5 values.

The folded copy is for inference only: its state_dict has a different layout (biases instead of
BatchNorm buffers), so ``train()`` and ``save_checkpoint`` refuse it. Outputs equal the unfolded
eval model's up to float32 rounding (tested).
"""
from __future__ import annotations

import copy
from typing import Optional, Tuple

import torch
from torch import nn

from .cost_volume import CostVolume, _FusedFirstLayer
from .image_pyramid import BasicBlock, ImagePyramid
from .layers import LBR
from .radar_pointnet import RadarSetAbstraction

FOLDED_ATTR = "bn_folded"


def is_folded(model: nn.Module) -> bool:
    return bool(getattr(model, FOLDED_ATTR, False))


def _affine(bn: nn.modules.batchnorm._BatchNorm) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(a, c)`` with ``bn(x) == a * x + c`` in eval mode (float64 for the folding arithmetic)."""
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError(f"fold_batchnorm: {bn} has no running statistics (track_running_stats=False); "
                         "it normalises with batch statistics and cannot be folded")
    a = bn.running_var.double().add(bn.eps).rsqrt()
    if bn.weight is not None:
        a = a * bn.weight.double()
    c = -a * bn.running_mean.double()
    if bn.bias is not None:
        c = c + bn.bias.double()
    return a, c


def _scale_rows(weight: torch.Tensor, a: torch.Tensor) -> None:
    """``weight[o, ...] *= a[o]`` in place, computed in float64."""
    shape = (-1,) + (1,) * (weight.dim() - 1)
    weight.copy_((weight.double() * a.view(shape)).to(weight.dtype))


def _fold_into(layer: nn.Module, bn: nn.modules.batchnorm._BatchNorm) -> None:
    """Fold ``bn`` into ``layer`` (Linear or Conv2d), giving it a bias if it had none."""
    a, c = _affine(bn)
    w = layer.weight
    bias = c if layer.bias is None else layer.bias.double() * a + c
    _scale_rows(w.data, a)
    layer.bias = nn.Parameter(bias.to(device=w.device, dtype=w.dtype), requires_grad=False)


def _fold_lbr(m: LBR) -> None:
    if m.bn is not None:
        _fold_into(m.linear, m.bn)
        m.bn = None


def _fold_basic_block(m: BasicBlock) -> None:
    _fold_into(m.conv1, m.bn1)
    _fold_into(m.conv2, m.bn2)
    m.bn1, m.bn2 = nn.Identity(), nn.Identity()
    if m.short is not None:
        conv, bn = m.short[0], m.short[1]
        _fold_into(conv, bn)
        m.short = nn.Sequential(conv)


def _fold_stem(m: ImagePyramid) -> None:
    conv, bn, act = m.stem[0], m.stem[1], m.stem[2]
    _fold_into(conv, bn)
    m.stem = nn.Sequential(conv, act)


def _fold_first_layer(first: _FusedFirstLayer, lo: int, hi: int, a: torch.Tensor, c: torch.Tensor,
                      extra: Optional[nn.Linear] = None) -> None:
    """Fold ``a * pre[..., lo:hi] + c`` into the fused first layer's channels [lo, hi) (and into
    ``extra``, a bias-free Linear whose output is added to those channels before the BatchNorm)."""
    n_proj = first.proj_a.out_features  # channels past it are zero-padded feature projections
    plo, phi = min(lo, n_proj), min(hi, n_proj)
    if phi > plo:
        _scale_rows(first.proj_a.weight.data[plo:phi], a[plo - lo:phi - lo])
        _scale_rows(first.proj_b.weight.data[plo:phi], a[plo - lo:phi - lo])
    _scale_rows(first.geo_weight.data[lo:hi], a)
    b = first.bias.data[lo:hi]
    b.copy_((b.double() * a + c).to(b.dtype))
    if extra is not None:
        if extra.bias is not None:
            raise ValueError("fold_batchnorm: expected a bias-free Linear before the score BatchNorm")
        _scale_rows(extra.weight.data, a)


def _fold_cost_volume(m: CostVolume) -> None:
    c0 = m.c0
    cs = m.first2.geo_weight.shape[0]
    _fold_first_layer(m.first1, 0, c0, *_affine(m.bn1))
    _fold_first_layer(m.first1, c0, c0 + cs, *_affine(m.bn_s1), extra=m.score1_pi)
    _fold_first_layer(m.first2, 0, cs, *_affine(m.bn_s2))
    m.bn1 = m.bn_s1 = m.bn_s2 = None


def _merge_branches(m: RadarSetAbstraction) -> None:
    """S / V / P branches (already folded) -> one block-diagonal LBR on [S, V, P] (5 inputs)."""
    if m.unified:
        return
    parts = [m.embed_s.linear, m.embed_v.linear, m.embed_p.linear]
    ref = parts[0].weight
    c_out = sum(p.out_features for p in parts)
    merged = LBR(5, c_out, bn=False).to(device=ref.device, dtype=ref.dtype)
    w = torch.zeros_like(merged.linear.weight)
    row = col = 0
    for p in parts:
        o, i = p.weight.shape
        w[row:row + o, col:col + i] = p.weight
        row, col = row + o, col + i
    merged.linear.weight = nn.Parameter(w, requires_grad=False)
    merged.linear.bias = nn.Parameter(torch.cat([p.bias for p in parts]), requires_grad=False)
    del m.embed_s, m.embed_v, m.embed_p
    m.embed = merged
    m.unified = True


@torch.no_grad()
def fold_batchnorm(model: nn.Module, inplace: bool = False) -> nn.Module:
    """An inference copy of ``model`` (a ``FourDRVONet`` in eval mode) with every BatchNorm folded
    into the linear map before it (see the module doc). ``inplace=True`` folds ``model`` itself.

    Raises ``ValueError`` if the model is in training mode (its BatchNorms use batch statistics,
    which cannot be folded) or already folded.
    """
    if model.training:
        raise ValueError("fold_batchnorm: the model is in training mode; call .eval() first "
                         "(training-mode BatchNorm uses batch statistics and cannot be folded)")
    if is_folded(model):
        raise ValueError("fold_batchnorm: the model is already folded")
    # The op backend wraps Python modules (not copyable) and is stateless: the copy shares it.
    ops = getattr(model, "ops", None)
    m = model if inplace else copy.deepcopy(model, memo={} if ops is None else {id(ops): ops})
    for mod in list(m.modules()):
        if isinstance(mod, LBR):
            _fold_lbr(mod)
        elif isinstance(mod, BasicBlock):
            _fold_basic_block(mod)
        elif isinstance(mod, ImagePyramid):
            _fold_stem(mod)
        elif isinstance(mod, CostVolume):
            _fold_cost_volume(mod)
    for mod in list(m.modules()):
        if isinstance(mod, RadarSetAbstraction):
            _merge_branches(mod)
    for p in m.parameters():
        p.requires_grad_(False)
    m.eval()  # the modules made above (Identity, Sequential, the merged LBR) start in training mode
    object.__setattr__(m, FOLDED_ATTR, True)
    return m


__all__ = ["fold_batchnorm", "is_folded"]
