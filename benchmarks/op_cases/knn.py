"""KNN benchmark cases (issue sizes: radar and LiDAR scale), forward and forward+backward, against
the reference and cdist+topk. torch_cluster's CPU knn is timed beside ours in cpu_peers.py."""
import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R

from . import SCALES, Case, random_clouds


def _cdist_topk(q, r, k):
    d = torch.cdist(q, r).pow_(2)
    return torch.topk(d, k, dim=-1, largest=False)


def cases(device, scales=SCALES):
    out = []
    if "radar" in scales:
        out += _radar_cases(device)
    if "large" in scales:
        out += _large_cases(device)
    return out


def _radar_cases(device):
    out = []
    for B, N, k in [(8, 256, 16), (8, 512, 16)]:
        q = random_clouds(B, N, device, 2)
        r = random_clouds(B, N, device, 3)
        out.append(Case("knn", f"B={B} {N}x{N} k={k}", "radar",
                        {"ours": lambda q=q, r=r, k=k: fourdrvo_ops.knn(q, r, k),
                         "reference": lambda q=q, r=r, k=k: R.knn(q, r, k),
                         "cdist+topk": lambda q=q, r=r, k=k: _cdist_topk(q, r, k)}))
    # backward of knn at radar scale
    qg = random_clouds(8, 256, device, 6).requires_grad_()
    rg = random_clouds(8, 256, device, 7).requires_grad_()

    def fb(fn):
        d, _ = fn(qg, rg, 16)
        torch.autograd.grad(d.sum(), (qg, rg))

    out.append(Case("knn fwd+bwd", "B=8 256x256 k=16", "radar",
                    {"ours": lambda: fb(fourdrvo_ops.knn), "reference": lambda: fb(R.knn)}, count_launches=False))
    return out


def _large_cases(device):
    B, N, k = 8, 16384, 16
    q = random_clouds(B, N, device, 4)
    r = random_clouds(B, N, device, 5)
    impls = {"ours": lambda: fourdrvo_ops.knn(q, r, k), "cdist+topk": lambda: _cdist_topk(q, r, k)}
    # The reference materialises B x N x N distances (8.6 GB in float32) and sorts them: only where it fits.
    if device != "cpu":
        impls["reference"] = lambda: _reference_knn_chunked(q, r, k)
    return [Case("knn", f"B={B} {N}x{N} k={k}", "large", impls,
                 baseline="reference" if device != "cpu" else "cdist+topk", cpu=True,
                 notes="reference run in 4 query chunks (memory)")]


def _reference_knn_chunked(q, r, k, chunks=4):
    outs = [R.knn(qc, r, k) for qc in q.chunk(chunks, dim=1)]
    return torch.cat([o[0] for o in outs], 1), torch.cat([o[1] for o in outs], 1)
