"""Op benchmark: every op at radar and large scale, ours against the pure-PyTorch reference (and
cdist+topk for KNN), on CPU and CUDA; on the CPU also against the peer libraries that are
installed (torch_cluster's fps / knn, fpsample's FPS; peers are optional and skipped when absent).
Prints each case as it finishes and writes JSON + Markdown with device, torch, CUDA and commit at
the end (each file atomically: an interrupted run leaves nothing behind) under --out, by default
the untracked runs/benchmarks/.

    python benchmarks/bench_ops.py [--device cpu|cuda|all] [--runs 100] [--only fps,knn] [--quick] [--out DIR]

--quick is a smoke run: radar-scale cases only, each implementation timed for a short budget.
"""
from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(1, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # in-place builds

from common import RESULTS_DIR, count_kernel_launches, environment, markdown_table, save_results, time_fn  # noqa: E402
import op_cases  # noqa: E402

COLUMNS = ["op", "size", "scale", "impl", "median_ms", "p90_ms", "runs", "speedup_vs_baseline", "launches",
           "peer_over_ours"]


def all_cases(device, only, quick=False):
    scales = ("radar",) if quick else op_cases.SCALES
    for mod in pkgutil.iter_modules(op_cases.__path__):
        m = importlib.import_module(f"op_cases.{mod.name}")
        for c in m.cases(device, scales):
            if only and not any(c.op.startswith(o) for o in only):
                continue
            yield c


def _budget(name: str, quick: bool):
    """(warm-up calls, minimum timed runs, time budget in s) of one implementation: ours gets the
    longer budget (it is what the numbers are about); --quick cuts both to a smoke run."""
    if quick:
        return 1, 5, 0.5
    return (10, 100, 60.0) if name == "ours" else (3, 100, 20.0)


def run_device(device: str, runs: int, only, quick: bool):
    rows = []
    for case in all_cases(device, only, quick):
        if device == "cpu" and not case.cpu:
            continue
        timings = {}
        for name, fn in case.impls.items():
            warmup, min_runs, budget = _budget(name, quick)
            try:
                t = time_fn(fn, device, runs=runs, warmup=warmup, min_runs=min_runs, budget_s=budget)
            except torch.cuda.OutOfMemoryError:
                torch.cuda.empty_cache()
                t = None
            timings[name] = t
            row = {"op": case.op, "size": case.size, "scale": case.scale, "impl": name}
            if t is None:
                row["median_ms"] = "OOM"
            else:
                row.update(t)
            if name == "ours" and device.startswith("cuda") and case.count_launches:
                row["launches"] = count_kernel_launches(fn)
            rows.append(row)
        base = timings.get(case.baseline)
        ours = timings.get("ours")
        for row in rows[-len(case.impls):]:
            if row["impl"] == "ours" and base and ours:
                row["speedup_vs_baseline"] = f"{base['median_ms'] / ours['median_ms']:.1f}x vs {case.baseline}"
            peer = timings.get(row["impl"]) if row["impl"] in case.meta.get("peers", ()) else None
            if peer and ours:  # > 1: ours is faster than this peer library
                row["peer_over_ours"] = f"{peer['median_ms'] / ours['median_ms']:.2f}"
        print(markdown_table(rows[-len(case.impls):], COLUMNS).split("\n", 2)[-1], flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="all", choices=["cpu", "cuda", "all"])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--only", default="", help="comma-separated op name prefixes")
    ap.add_argument("--quick", action="store_true", help="radar-scale cases, short time budgets (smoke run)")
    ap.add_argument("--out", default=RESULTS_DIR, help="folder of the result files (default: %(default)s)")
    ap.add_argument("--no-save", action="store_true")
    args = ap.parse_args(argv)
    only = [o for o in args.only.split(",") if o]
    devices = ["cpu", "cuda"] if args.device == "all" else [args.device]
    if "cuda" in devices and not torch.cuda.is_available():
        devices.remove("cuda")
    for dev in devices:
        env = environment(dev)
        print(f"\n## {env['device']} (torch {env['torch']}, CUDA {env['cuda']}, commit {env['commit']})")
        print("| " + " | ".join(COLUMNS) + " |")
        name = "ops" + ("-" + "-".join(only) if only else "") + ("-quick" if args.quick else "")
        notes = (("Quick mode: radar-scale cases only, each implementation timed for about 0.5 s (>= 5 runs). "
                  if args.quick else
                  "Median/p90 over >= 100 runs after warm-up for our ops; slow baselines stop after a time "
                  "budget (>= 10 runs). ")
                 + "launches = CUDA kernels one call of ours starts (torch profiler). "
                 "Peer rows (torch_cluster, fpsample) appear where those libraries are installed.")
        rows = run_device(dev, args.runs, only, args.quick)
        if not args.no_save:
            print(f"wrote {save_results(name, env, rows, COLUMNS, notes, out_dir=args.out)}.md / .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
