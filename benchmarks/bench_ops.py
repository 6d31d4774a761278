"""Op benchmark: every op at radar and large scale, ours against the pure-PyTorch reference (and
cdist+topk for KNN), on CPU and CUDA. Prints a table and writes JSON + Markdown under
benchmarks/results/ with device, torch, CUDA and commit.

    python benchmarks/bench_ops.py [--device cpu|cuda|all] [--runs 100] [--only fps,knn] [--quick]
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

from common import count_kernel_launches, environment, markdown_table, save_results, time_fn  # noqa: E402
import op_cases  # noqa: E402

COLUMNS = ["op", "size", "scale", "impl", "median_ms", "p90_ms", "runs", "speedup_vs_baseline", "launches"]


def all_cases(device, only):
    for mod in pkgutil.iter_modules(op_cases.__path__):
        m = importlib.import_module(f"op_cases.{mod.name}")
        for c in m.cases(device):
            if only and not any(c.op.startswith(o) for o in only):
                continue
            yield c


def run_device(device: str, runs: int, only, quick: bool, on_case=None):
    rows = []
    for case in all_cases(device, only):
        if device == "cpu" and not case.cpu:
            continue
        timings = {}
        for name, fn in case.impls.items():
            slow = name != "ours"
            budget = 20.0 if slow else 60.0
            if quick:
                budget = 2.0
            try:
                t = time_fn(fn, device, runs=runs, warmup=3 if slow else 10, min_runs=100,
                            budget_s=budget)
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
        print(markdown_table(rows[-len(case.impls):], COLUMNS).split("\n", 2)[-1], flush=True)
        if on_case is not None:
            on_case(rows)  # results survive a run stopped at a time limit
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="all", choices=["cpu", "cuda", "all"])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--only", default="", help="comma-separated op name prefixes")
    ap.add_argument("--quick", action="store_true", help="short time budget per row (smoke run)")
    ap.add_argument("--no-save", action="store_true")
    args = ap.parse_args()
    only = [o for o in args.only.split(",") if o]
    devices = ["cpu", "cuda"] if args.device == "all" else [args.device]
    if "cuda" in devices and not torch.cuda.is_available():
        devices.remove("cuda")
    for dev in devices:
        env = environment(dev)
        print(f"\n## {env['device']} (torch {env['torch']}, CUDA {env['cuda']}, commit {env['commit']})")
        print("| " + " | ".join(COLUMNS) + " |")
        name = "ops" + ("-" + "-".join(only) if only else "")
        notes = ("Median/p90 over >= 100 runs after warm-up for our ops; slow baselines stop after a time "
                 "budget (>= 10 runs). " + ("Quick mode (short budgets). " if args.quick else "")
                 + "launches = CUDA kernels one call of ours starts (torch profiler).")
        save = None if args.no_save else (lambda rows, env=env, name=name: save_results(name, env, rows, COLUMNS, notes))
        rows = run_device(dev, args.runs, only, args.quick, save)
        if save is not None:
            print(f"wrote {save(rows)}.md / .json")


if __name__ == "__main__":
    main()
