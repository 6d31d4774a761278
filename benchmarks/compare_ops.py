"""Compare two sets of bench_ops.py result files (e.g. this tree against the commit before a port,
timed in one device call): per row, the best median of each set and their ratio.

    python benchmarks/compare_ops.py --new NEW1.json [NEW2.json ...] --old OLD1.json [OLD2.json ...]
        [--tolerance 0.05] [--impl ours]

Rows match on (op, size, scale, impl); only rows of ``--impl`` (default: ours) are compared. Each
side's value is the smallest median over its files: repeated runs, alternated between the trees,
keep machine noise out of the ratio. A ratio above 1 + tolerance is marked SLOWER; rows present
on one side only are listed. Exit 0 whatever the ratios (a report, not a gate); 2 for unreadable
input.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Dict, List, Tuple

Key = Tuple[str, str, str, str]


def best_medians(paths: List[str], impl: str) -> Dict[Key, float]:
    """``{(op, size, scale, impl): smallest median_ms}`` over the result files ``paths``."""
    best: Dict[Key, float] = {}
    for path in paths:
        with open(path) as f:
            try:
                rows = json.load(f)["rows"]
            except (ValueError, KeyError) as exc:
                raise ValueError(f"{path}: not a bench_ops result file ({exc})") from None
        for r in rows:
            if r.get("impl") != impl or not isinstance(r.get("median_ms"), (int, float)):
                continue
            key = (str(r["op"]), str(r["size"]), str(r.get("scale", "")), str(r["impl"]))
            best[key] = min(best.get(key, float("inf")), float(r["median_ms"]))
    return best


def compare(new: Dict[Key, float], old: Dict[Key, float], tolerance: float) -> Tuple[List[str], int, int]:
    """Markdown table lines (one per row on both sides, then the rows on one side only), the
    number of rows on both sides and of those more than ``tolerance`` slower in ``new``."""
    lines = ["| op | size | scale | new ms | old ms | new / old | |", "|---|---|---|---|---|---|---|"]
    both = sorted(set(new) & set(old))
    slower = 0
    for key in both:
        ratio = new[key] / old[key] if old[key] > 0 else float("inf")
        slower += ratio > 1.0 + tolerance
        mark = "SLOWER" if ratio > 1.0 + tolerance else ""
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {new[key]:.4g} | {old[key]:.4g} | {ratio:.3f} | {mark} |")
    for side, a, b in (("new", new, old), ("old", old, new)):
        for key in sorted(set(a) - set(b)):
            lines.append(f"| {key[0]} | {key[1]} | {key[2]} | only in {side} | | | |")
    return lines, len(both), slower


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--new", nargs="+", required=True, help="bench_ops result files (.json) of this tree")
    ap.add_argument("--old", nargs="+", required=True, help="bench_ops result files (.json) of the other tree")
    ap.add_argument("--tolerance", type=float, default=0.05)
    ap.add_argument("--impl", default="ours")
    args = ap.parse_args(argv)
    try:
        new, old = best_medians(args.new, args.impl), best_medians(args.old, args.impl)
    except (OSError, ValueError) as exc:
        print(f"compare_ops: error: {exc}", file=sys.stderr)
        return 2
    lines, n_both, slower = compare(new, old, args.tolerance)
    print("\n".join(lines))
    print(f"\n{n_both} rows compared, {slower} more than {args.tolerance:.0%} slower than the old tree")
    return 0


if __name__ == "__main__":
    sys.exit(main())
