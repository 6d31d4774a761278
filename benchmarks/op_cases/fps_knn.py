"""FPS and KNN benchmark cases (issue sizes: radar and LiDAR scale), with the CPU peers that are
installed side by side: torch_cluster's fps / knn (flat points + batch vector) and fpsample's FPS
(numpy, one cloud per call). Peers are optional: a missing one simply has no row."""
import importlib

import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R

from . import SCALES, Case


def _pts(B, N, device, seed):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, N, 3, generator=g) * 20).to(device)


def _cdist_topk(q, r, k):
    d = torch.cdist(q, r).pow_(2)
    return torch.topk(d, k, dim=-1, largest=False)


def installed_peer(name):
    """The peer module ``name`` (torch_cluster, fpsample) or None where it is not installed."""
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def _flat(p):
    """[B, N, D] -> flat [B*N, D] and torch_cluster's batch vector."""
    B, N, D = p.shape
    return p.reshape(B * N, D).contiguous(), torch.arange(B, device=p.device).repeat_interleave(N)


def fps_peers(p, k, device):
    """Peer FPS implementations of ``k`` samples from every cloud of ``p`` (CPU only), each
    starting at point 0 like ours."""
    impls = {}
    if device != "cpu":
        return impls
    tc, fs = installed_peer("torch_cluster"), installed_peer("fpsample")
    if tc is not None:
        flat, batch = _flat(p)
        ratio = k / p.shape[1]
        impls["torch_cluster"] = lambda flat=flat, batch=batch, ratio=ratio: tc.fps(flat, batch, ratio=ratio,
                                                                                      random_start=False)
    if fs is not None:
        clouds = [c.numpy() for c in p.cpu()]  # converted once, outside the timed call
        impls["fpsample"] = lambda clouds=clouds, k=k: [fs.fps_sampling(c, k, start_idx=0) for c in clouds]
    return impls


def knn_peers(q, r, k, device):
    """torch_cluster's knn of every query among its cloud's references (CPU only)."""
    tc = installed_peer("torch_cluster") if device == "cpu" else None
    if tc is None:
        return {}
    (y, by), (x, bx) = _flat(q), _flat(r)
    return {"torch_cluster": lambda x=x, y=y, bx=bx, by=by, k=k: tc.knn(x, y, k, bx, by)}


def cases(device, scales=SCALES):
    out = []
    if "radar" in scales:
        out += _radar_cases(device)
    if "large" in scales:
        out += _large_cases(device)
    return out


def _radar_cases(device):
    out = []
    for B, N, k in [(8, 256, 128), (8, 512, 256)]:
        p = _pts(B, N, device, 0)
        out.append(Case("fps", f"B={B} N={N}->{k}", "radar",
                        {"ours": lambda p=p, k=k: fourdrvo_ops.furthest_point_sample(p, k),
                         "reference": lambda p=p, k=k: R.furthest_point_sample(p, k), **fps_peers(p, k, device)}))
    for B, N, k in [(8, 256, 16), (8, 512, 16)]:
        q = _pts(B, N, device, 2)
        r = _pts(B, N, device, 3)
        out.append(Case("knn", f"B={B} {N}x{N} k={k}", "radar",
                        {"ours": lambda q=q, r=r, k=k: fourdrvo_ops.knn(q, r, k),
                         "reference": lambda q=q, r=r, k=k: R.knn(q, r, k),
                         "cdist+topk": lambda q=q, r=r, k=k: _cdist_topk(q, r, k), **knn_peers(q, r, k, device)}))
    # backward of knn at radar scale
    qg = _pts(8, 256, device, 6).requires_grad_()
    rg = _pts(8, 256, device, 7).requires_grad_()

    def fb(fn):
        d, _ = fn(qg, rg, 16)
        torch.autograd.grad(d.sum(), (qg, rg))

    out.append(Case("knn fwd+bwd", "B=8 256x256 k=16", "radar",
                    {"ours": lambda: fb(fourdrvo_ops.knn), "reference": lambda: fb(R.knn)}, count_launches=False))
    return out


def _large_cases(device):
    out = []
    for B, N, k in [(8, 16384, 1024), (1, 131072, 4096)]:
        p = _pts(B, N, device, 1)
        impls = {"ours": lambda p=p, k=k: fourdrvo_ops.furthest_point_sample(p, k)}
        if B * N * k <= 8 * 16384 * 1024:  # the Python-loop reference at 131072 x 4096 takes minutes
            impls["reference"] = lambda p=p, k=k: R.furthest_point_sample(p, k)
        impls.update(fps_peers(p, k, device))
        out.append(Case("fps", f"B={B} N={N}->{k}", "large", impls, cpu=(B * N * k <= 8 * 16384 * 1024)))
    B, N, k = 8, 16384, 16
    q = _pts(B, N, device, 4)
    r = _pts(B, N, device, 5)
    impls = {"ours": lambda: fourdrvo_ops.knn(q, r, k), "cdist+topk": lambda: _cdist_topk(q, r, k),
             **knn_peers(q, r, k, device)}
    # The reference materialises B x N x N distances (8.6 GB in float32) and sorts them: only where it fits.
    if device != "cpu":
        impls["reference"] = lambda: _reference_knn_chunked(q, r, k)
    out.append(Case("knn", f"B={B} {N}x{N} k={k}", "large", impls,
                    baseline="reference" if device != "cpu" else "cdist+topk", cpu=True,
                    notes="reference run in 4 query chunks (memory)"))
    return out


def _reference_knn_chunked(q, r, k, chunks=4):
    outs = [R.knn(qc, r, k) for qc in q.chunk(chunks, dim=1)]
    return torch.cat([o[0] for o in outs], 1), torch.cat([o[1] for o in outs], 1)
