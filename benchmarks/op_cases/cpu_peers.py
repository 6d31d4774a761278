"""knn and FPS on the CPU beside the CPU peer libraries, on the same inputs (issue sizes): torch_cluster's
knn (kd-tree) and fps, and fpsample's bucket FPS (QuickFPS, ``bucket_fps_kdline_sampling``). Each
size runs on one thread and on all of torch's threads; ``bench_ops.py`` puts ``peer / ours`` beside
every peer row (> 1: ours is faster). Peers are optional: a missing one has no row, and without any
peer the module has no cases."""
from concurrent.futures import ThreadPoolExecutor

import torch

import fourdrvo_ops

from . import SCALES, Case, flat_batch, installed_peer, random_clouds

# fpsample's kd-tree height h (buckets of 2**h points) for each cloud size: the fastest of h = 3..9
# on the 2-core benchmark machine (docs/benchmarks/cpu-2core.md), so the peer runs at its best.
FPSAMPLE_HEIGHT = {4096: 6, 50000: 7}

# (scale, B, M = N, k, threads): threads None = all of torch's threads.
KNN_SIZES = [("radar", 8, 256, 16, 1), ("radar", 8, 256, 16, None),
             ("large", 4, 4096, 16, 1), ("large", 4, 4096, 16, None), ("large", 8, 16384, 16, None)]
# (scale, B, N, k, threads): one cloud on one thread, a batch on all threads.
FPS_SIZES = [("radar", 1, 4096, 1024, 1), ("large", 8, 4096, 1024, None),
             ("large", 1, 50000, 4096, 1), ("large", 4, 50000, 4096, None)]


def on_threads(n, fn):
    """``fn`` run with torch's thread count set to ``n`` (None: left as it is)."""
    if n is None:
        return fn

    def call():
        old = torch.get_num_threads()
        torch.set_num_threads(n)
        try:
            return fn()
        finally:
            torch.set_num_threads(old)
    return call


def fpsample_batch(fs, clouds, k, h, threads):
    """fpsample's bucket FPS of every cloud (its API takes one numpy cloud; it releases the GIL, so
    a batch on several threads runs the clouds in a thread pool), each starting at its point 0."""
    def one(c):
        return fs.bucket_fps_kdline_sampling(c, k, h, start_idx=0)
    if threads == 1 or len(clouds) == 1:
        return lambda: [one(c) for c in clouds]
    pool = ThreadPoolExecutor(max_workers=torch.get_num_threads())
    return lambda: list(pool.map(one, clouds))


def knn_case(scale, B, N, k, threads, seed=0):
    tc = installed_peer("torch_cluster")
    if tc is None:
        return None
    q, r = random_clouds(B, N, "cpu", seed), random_clouds(B, N, "cpu", seed + 1)
    (y, by), (x, bx) = flat_batch(q), flat_batch(r)
    impls = {"ours": on_threads(threads, lambda: fourdrvo_ops.knn(q, r, k)),
             "torch_cluster": on_threads(threads, lambda: tc.knn(x, y, k, bx, by))}
    return Case("knn", f"B={B} {N}x{N} k={k} threads={threads or 'all'}", scale, impls, baseline="torch_cluster",
                count_launches=False, meta={"peers": ["torch_cluster"], "inputs": (q, r)})


def fps_case(scale, B, N, k, threads, seed=0):
    tc, fs = installed_peer("torch_cluster"), installed_peer("fpsample")
    if tc is None and fs is None:
        return None
    p = random_clouds(B, N, "cpu", seed)
    impls = {"ours": on_threads(threads, lambda: fourdrvo_ops.furthest_point_sample(p, k))}
    if fs is not None:
        clouds = [c.numpy() for c in p]  # converted once, outside the timed call
        impls["fpsample"] = on_threads(threads, fpsample_batch(fs, clouds, k, FPSAMPLE_HEIGHT[N], threads))
    if tc is not None:
        flat, batch = flat_batch(p)
        impls["torch_cluster"] = on_threads(threads, lambda: tc.fps(flat, batch, ratio=k / N, random_start=False))
    peers = [n for n in impls if n != "ours"]
    return Case("fps", f"B={B} N={N}->{k} threads={threads or 'all'}", scale, impls, baseline=peers[0],
                count_launches=False, meta={"peers": peers, "inputs": (p,), "fpsample_height": FPSAMPLE_HEIGHT[N]})


def cases(device, scales=SCALES):
    if device != "cpu":
        return []
    out = [knn_case(*s) for s in KNN_SIZES if s[0] in scales]
    out += [fps_case(*s) for s in FPS_SIZES if s[0] in scales]
    return [c for c in out if c is not None]
