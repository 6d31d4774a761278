"""gather and weighted_gather_sum benchmark cases (issue sizes: radar B=8 N=256 K=16 C=64, large
B=8 N=16384 K=16 C=64), forward and forward+backward, against the reference and, for gather, plain
torch advanced indexing (what a user writes without the extension)."""
import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R

from . import SCALES, Case

SIZES = [("radar", 8, 256, 16, 64), ("large", 8, 16384, 16, 64)]


def _data(B, N, K, C, device, seed):
    g = torch.Generator().manual_seed(seed)
    feat = torch.randn(B, N, C, generator=g).to(device)
    idx = torch.randint(0, N, (B, N, K), generator=g).to(device)  # M = N queries, K neighbours each
    w = torch.rand(B, N, K, generator=g).to(device)
    return feat, idx, w


def _torch_index(feat, idx):
    b = torch.arange(feat.shape[0], device=feat.device).view(-1, 1, 1)
    return feat[b, idx]


def cases(device, scales=SCALES):
    out = []
    for scale, B, N, K, C in SIZES:
        if scale not in scales:
            continue
        size = f"B={B} N={N} K={K} C={C}"
        feat, idx, w = _data(B, N, K, C, device, 0)
        fg = feat.clone().requires_grad_()
        wg = w.clone().requires_grad_()
        go_g = torch.randn(B, N, K, C, device=device)
        go_w = torch.randn(B, N, C, device=device)

        out.append(Case("gather", size, scale, {
            "ours": lambda f=feat, i=idx: fourdrvo_ops.gather(f, i),
            "reference": lambda f=feat, i=idx: R.gather(f, i),
            "torch indexing": lambda f=feat, i=idx: _torch_index(f, i),
        }))

        def gather_fb(fn, f=fg, i=idx, go=go_g):
            torch.autograd.grad(fn(f, i), f, go)

        out.append(Case("gather fwd+bwd", size, scale, {
            "ours": lambda fb=gather_fb: fb(fourdrvo_ops.gather),
            "reference": lambda fb=gather_fb: fb(R.gather),
            "torch indexing": lambda fb=gather_fb: fb(_torch_index),
        }))

        out.append(Case("weighted_gather_sum", size, scale, {
            "ours": lambda f=feat, i=idx, ww=w: fourdrvo_ops.weighted_gather_sum(f, i, ww),
            "reference": lambda f=feat, i=idx, ww=w: R.weighted_gather_sum(f, i, ww),
        }))

        def wgs_fb(fn, f=fg, i=idx, ww=wg, go=go_w):
            torch.autograd.grad(fn(f, i, ww), (f, ww), go)

        out.append(Case("weighted_gather_sum fwd+bwd", size, scale, {
            "ours": lambda fb=wgs_fb: fb(fourdrvo_ops.weighted_gather_sum),
            "reference": lambda fb=wgs_fb: fb(R.weighted_gather_sum),
        }))
    return out
