"""How fast can any kernel gather deform_sample's corner rows? A ceiling for issue #3's 10x target.

At Deformable-DETR size with uniform sampling locations (benchmarks/op_cases/deform_sample.py: B=8,
Q=10000, 8 heads, 4 levels 100x150..13x19, 4 points, D=32, float32) the forward reads
B*Q*H*L*P*4 = 40.96 M corner rows of D*4 = 128 bytes (5.24 GB, one cache line each) from a value
tensor of 20.4 MB per batch element, which stays in L2 (50 MB), and writes 82 MB. Uniform locations
give no reuse between neighbouring queries, so the time is bound by how fast rows come from L2.

This script times the same access pattern through a library kernel: ``F.embedding_bag`` (mode
"sum", per-sample weights, int32 indices) over a 20.4 MB table of 128-byte rows with 64 random
rows per bag (= L*P*4 corners of one (b, q, h)), 640,000 bags (= B*Q*H, the 82 MB output). It
then times ``fourdrvo_ops.deform_sample`` at the benchmark size in the same process and prints
both as effective L2 row bandwidth (row bytes / time). Where ours is at or above the library gather,
the remaining gap to a target is the L2, not the kernel.

    python benchmarks/l2_gather_ceiling.py [--device cuda] [--runs 50] [--scale 1.0]

``--scale`` shrinks the row count (the CPU smoke test uses a tiny one). Writes
``runs/benchmarks/l2-gather-ceiling-<device>-<date>.{md,json}`` unless ``--no-save``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Dict, List

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from common import RESULTS_DIR, device_slug, environment, time_fn, write_atomic  # noqa: E402

import fourdrvo_ops  # noqa: E402

SHAPES = [(100, 150), (50, 75), (25, 38), (13, 19)]
B, Q, H, P, D = 8, 10000, 8, 4, 32


def run(device: str, runs: int, scale: float) -> Dict[str, object]:
    g = torch.Generator().manual_seed(0)
    L = len(SHAPES)
    S = sum(h * w for h, w in SHAPES)
    rows_table = S * H                                  # one batch element's value rows
    n_bags = max(1, int(B * Q * H * scale))
    per_bag = L * P * 4                                 # corners summed into one output row
    table = torch.randn(rows_table, D, generator=g).to(device)
    idx = torch.randint(0, rows_table, (n_bags, per_bag), generator=g, dtype=torch.int64).to(torch.int32).to(device)
    w = torch.rand(n_bags, per_bag, generator=g).to(device)
    out: List[Dict[str, object]] = []
    row_bytes = D * 4

    def emb():
        return F.embedding_bag(idx, table, mode="sum", per_sample_weights=w)

    t = time_fn(emb, device, runs=runs)
    out.append({"kernel": "F.embedding_bag sum (library gather, same rows)", "median_ms": t["median_ms"],
                "rows": n_bags * per_bag})

    q = max(1, int(Q * scale))
    ss = torch.tensor(SHAPES, dtype=torch.int64)
    sizes = ss[:, 0] * ss[:, 1]
    starts = torch.cumsum(sizes, 0) - sizes
    value = torch.randn(B, S, H, D, generator=g).to(device)
    loc = torch.rand(B, q, H, L, P, 2, generator=g).to(device)
    wt = torch.rand(B, q, H, L, P, generator=g).to(device)
    ss, starts = ss.to(device), starts.to(device)
    t2 = time_fn(lambda: fourdrvo_ops.deform_sample(value, ss, starts, loc, wt), device, runs=runs)
    out.append({"kernel": "fourdrvo_ops.deform_sample forward (bilinear, 4 corners per sample)",
                "median_ms": t2["median_ms"], "rows": B * q * H * L * P * 4})
    for r in out:
        r["row_GB"] = r["rows"] * row_bytes / 1e9
        r["effective_TB_per_s"] = r["row_GB"] / r["median_ms"]  # GB/ms = TB/s
    return {"env": environment(device), "scale": scale, "rows": out}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--scale", type=float, default=1.0, help="fraction of the benchmark's queries")
    ap.add_argument("--no-save", action="store_true")
    ap.add_argument("--out", default=RESULTS_DIR)
    args = ap.parse_args(argv)
    res = run(args.device, args.runs, args.scale)
    env = res["env"]
    lines = [f"# Random 128-byte row gathers from L2 on {env['device']}", "",
             f"torch {env['torch']}, CUDA {env['cuda']}, commit {env['commit']}, {env['date']}, scale {args.scale}", "",
             "| kernel | rows (M) | row bytes (GB) | median ms | effective TB/s |", "|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['kernel']} | {r['rows'] / 1e6:.2f} | {r['row_GB']:.2f} | {r['median_ms']:.4g} | "
                     f"{r['effective_TB_per_s']:.2f} |")
    print("\n".join(lines))
    if not args.no_save:
        base = os.path.join(args.out, f"l2-gather-ceiling-{device_slug(env)}-{env['date'][:10]}")
        write_atomic(base + ".json", json.dumps(res, indent=1))
        write_atomic(base + ".md", "\n".join(lines) + "\n")
        print(f"wrote {base}.json/.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
