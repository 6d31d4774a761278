"""Cost-volume benchmark cases: the fused first cost layer and softmax aggregation (issue sizes).

Radar scale B=8, N=M=256, K=16 and large scale B=8, N=M=16384, K=16, with C1=C2=64 input features
and a first layer of width 64. Rows:
* ``cost_volume_preact``: the op alone (per-point projections given) vs the reference op;
* ``cost_volume layer1``: the whole first layer from raw features, i.e. ``cost_volume_linear``
  (two per-point Linear projections + the fused op) vs the unfused ``Linear(concat(f1 tiled,
  gather(f2), geo))`` (the baseline) vs the same split on the reference op;
* ``softmax_aggregate``: the fused op vs torch ``softmax + mul + sum`` (baseline) vs the reference.
Each forward and forward+backward (backward from a fixed, contiguous output gradient). Neighbour
indices are uniform random (no locality: the worst case for the gathers); no padding.
"""
import torch
from torch import nn

import fourdrvo_ops
from fourdrvo_ops import reference as R

from . import SCALES, Case


# The baseline is plain PyTorch throughout (as when the first H100 numbers were taken): the package's
# geometric_code now gathers with the fourdrvo gather op, so the torch versions live here.
def _gather_rows(features, idx):
    """``features[b, idx[b, ...]]`` -> ``[B, ..., C]`` with zero rows for idx -1 (torch.gather)."""
    B, _, C = features.shape
    flat = idx.reshape(B, -1)
    g = torch.gather(features, 1, flat.clamp(min=0)[..., None].expand(-1, -1, C))
    g = torch.where((flat >= 0)[..., None], g, torch.zeros((), dtype=g.dtype, device=g.device))
    return g.reshape(*idx.shape, C)


def geometric_code(xyz1, xyz2, idx):
    q = _gather_rows(xyz2, idx)
    p = xyz1[:, :, None, :].expand_as(q)
    diff = q - p
    dist = torch.sqrt((diff * diff).sum(-1, keepdim=True).clamp(min=1e-20))
    code = torch.cat([p, q, diff, dist], -1)
    return torch.where((idx >= 0)[..., None], code, torch.zeros((), dtype=code.dtype, device=code.device))


def _unfused_layer1(lin, f1, f2, x1, x2, idx):
    K = idx.shape[2]
    cat = torch.cat([f1[:, :, None, :].expand(-1, -1, K, -1), _gather_rows(f2, idx), geometric_code(x1, x2, idx)], -1)
    return lin(cat)


def _torch_softmax_aggregate(s, v, idx):
    return (torch.softmax(s, dim=2) * v).sum(2)


def _fwd_bwd(fn, leaves, grad_out_box):
    def run():
        out = fn()
        if grad_out_box[0] is None or grad_out_box[0].shape != out.shape:
            grad_out_box[0] = torch.randn_like(out)
        torch.autograd.grad(out, leaves, grad_outputs=grad_out_box[0])
    return run


def cases(device, scales=SCALES):
    sizes = {"radar": (8, 256, 16), "large": (8, 16384, 16)}
    return [c for scale in SCALES if scale in scales for c in _scale_cases(device, scale, *sizes[scale])]


def _scale_cases(device, scale, B, N, K):
    # one function call per scale so that every lambda closes over its own scale's tensors
    out = []
    C1 = C2 = C = 64
    if True:
        size = f"B={B} N=M={N} K={K} C={C}"
        g = torch.Generator().manual_seed(0)
        x1 = (torch.randn(B, N, 3, generator=g) * 10).to(device)
        x2 = (torch.randn(B, N, 3, generator=g) * 10).to(device)
        f1 = torch.randn(B, N, C1, generator=g).to(device)
        f2 = torch.randn(B, N, C2, generator=g).to(device)
        idx = torch.randint(0, N, (B, N, K), generator=g).to(device)
        lin = nn.Linear(C1 + C2 + 10, C).to(device)
        w = lin.weight.detach()
        p1, p2 = f1 @ w[:, :C1].t(), f2 @ w[:, C1:C1 + C2].t()
        gw, bias = w[:, C1 + C2:].contiguous(), lin.bias.detach().clone()
        # CPU at large scale: the forward only (the unfused/reference backward needs several GB).
        cpu_bwd = scale == "radar"

        def preact(be, a=(p1, p2, x1, x2, idx, gw, bias)):
            return lambda: be.cost_volume_preact(*a)

        out.append(Case("cost_volume_preact", size, scale,
                        {"ours": preact(fourdrvo_ops), "reference": preact(R)}))
        out.append(Case("cost_volume layer1", size, scale,
                        {"ours": lambda: fourdrvo_ops.cost_volume_linear(lin, f1, f2, x1, x2, idx),
                         "linear(concat)": lambda: _unfused_layer1(lin, f1, f2, x1, x2, idx),
                         "reference": lambda: fourdrvo_ops.cost_volume_linear(lin, f1, f2, x1, x2, idx, R)},
                        baseline="linear(concat)", notes="fused = 2 per-point Linear + cost_volume_preact"))

        # forward + backward, gradients to features, points and the Linear parameters
        lf1, lf2 = f1.clone().requires_grad_(), f2.clone().requires_grad_()
        lx1, lx2 = x1.clone().requires_grad_(), x2.clone().requires_grad_()
        leaves = [lf1, lf2, lx1, lx2, lin.weight, lin.bias]
        pl = [p1.clone().requires_grad_(), p2.clone().requires_grad_(), lx1, lx2, gw.clone().requires_grad_(),
              bias.clone().requires_grad_()]
        pleaves = [pl[0], pl[1], pl[2], pl[3], pl[4], pl[5]]

        def preact_g(be):
            return lambda: be.cost_volume_preact(pl[0], pl[1], pl[2], pl[3], idx, pl[4], pl[5])

        box1, box2 = [None], [None]
        out.append(Case("cost_volume_preact fwd+bwd", size, scale,
                        {"ours": _fwd_bwd(preact_g(fourdrvo_ops), pleaves, box1),
                         "reference": _fwd_bwd(preact_g(R), pleaves, box1)},
                        count_launches=False, cpu=cpu_bwd))
        out.append(Case("cost_volume layer1 fwd+bwd", size, scale,
                        {"ours": _fwd_bwd(lambda: fourdrvo_ops.cost_volume_linear(lin, lf1, lf2, lx1, lx2, idx),
                                          leaves, box2),
                         "linear(concat)": _fwd_bwd(lambda: _unfused_layer1(lin, lf1, lf2, lx1, lx2, idx), leaves,
                                                    box2),
                         "reference": _fwd_bwd(lambda: fourdrvo_ops.cost_volume_linear(lin, lf1, lf2, lx1, lx2,
                                                                                       idx, R), leaves, box2)},
                        baseline="linear(concat)", count_launches=False, cpu=cpu_bwd))

        # softmax aggregation over the same neighbourhoods
        s = torch.randn(B, N, K, C, generator=g).to(device)
        v = torch.randn(B, N, K, C, generator=g).to(device)
        out.append(Case("softmax_aggregate", size, scale,
                        {"ours": lambda s=s, v=v, i=idx: fourdrvo_ops.softmax_aggregate(s, v, i),
                         "torch softmax+mul+sum": lambda s=s, v=v, i=idx: _torch_softmax_aggregate(s, v, i),
                         "reference": lambda s=s, v=v, i=idx: R.softmax_aggregate(s, v, i)},
                        baseline="torch softmax+mul+sum"))
        sg, vg = s.clone().requires_grad_(), v.clone().requires_grad_()
        box3 = [None]
        out.append(Case("softmax_aggregate fwd+bwd", size, scale,
                        {"ours": _fwd_bwd(lambda: fourdrvo_ops.softmax_aggregate(sg, vg, idx), [sg, vg], box3),
                         "torch softmax+mul+sum": _fwd_bwd(lambda: _torch_softmax_aggregate(sg, vg, idx), [sg, vg],
                                                           box3),
                         "reference": _fwd_bwd(lambda: R.softmax_aggregate(sg, vg, idx), [sg, vg], box3)},
                        baseline="torch softmax+mul+sum", count_launches=False, cpu=cpu_bwd))
    return out
