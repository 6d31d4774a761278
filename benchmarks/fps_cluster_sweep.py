"""Where the CUDA FPS kernel's time goes: the same clouds at every thread-block cluster size.

    python benchmarks/fps_cluster_sweep.py [--runs 30] [--out DIR]

csrc/cuda/fps.cu splits a cloud over a cluster of CTAs that meet at one cluster barrier per FPS
iteration; the split divides each CTA's per-iteration work (points per thread) but not the
barrier's cost. Timing one shape at cluster sizes 1 (where the cloud fits one CTA) to 16
(``FOURDRVO_FPS_CLUSTER``, a tuning override read per call) separates the two: a time that stops
falling as the cluster grows is the barrier's. A forced size the cloud does not fit (its points
need more registers) is ignored: that row is the default plan. Every size must return the same
indices (checked).
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from benchmarks.common import environment, save_results, time_fn  # noqa: E402

SHAPES = [(8, 16384, 1024), (8, 8192, 1024), (16, 4096, 512), (1, 131072, 4096)]
SIZES = ["default", "1", "2", "4", "8", "16"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--out", default=None, help="results folder (default runs/benchmarks)")
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        print("fps_cluster_sweep: needs a CUDA device", file=sys.stderr)
        return 2
    import fourdrvo_ops

    rows = []
    for B, N, k in SHAPES:
        pts = torch.randn(B, N, 3, generator=torch.Generator().manual_seed(0)).mul(20).cuda()
        os.environ.pop("FOURDRVO_FPS_CLUSTER", None)
        expect = fourdrvo_ops.furthest_point_sample(pts, k)
        for size in SIZES:
            if size == "default":
                os.environ.pop("FOURDRVO_FPS_CLUSTER", None)
            else:
                os.environ["FOURDRVO_FPS_CLUSTER"] = size
            got = fourdrvo_ops.furthest_point_sample(pts, k)
            t = time_fn(lambda: fourdrvo_ops.furthest_point_sample(pts, k), "cuda", runs=args.runs, warmup=3,
                        min_runs=args.runs)
            row = {"shape": f"B={B} N={N}->{k}", "cluster": size, "median_ms": round(t["median_ms"], 4),
                   "us_per_iteration": round(1e3 * t["median_ms"] / k, 3), "same_idx": bool(torch.equal(got, expect))}
            rows.append(row)
            print(f"{row['shape']:24s} cluster {size:>7s}  {row['median_ms']:9.4f} ms  "
                  f"{row['us_per_iteration']:7.3f} us/iter  same idx {row['same_idx']}", flush=True)
    os.environ.pop("FOURDRVO_FPS_CLUSTER", None)
    path = save_results("fps-cluster-sweep", environment("cuda"), rows,
                        ["shape", "cluster", "median_ms", "us_per_iteration", "same_idx"], out_dir=args.out)
    print(f"results: {path}")
    return 0 if all(r["same_idx"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
