"""``fourdrvo baselines``: run the classical baselines over a frame source; same tables and plots.

``fourdrvo baselines --data DATA [--methods icp-po2po,icp-po2pl,gicp,kiss-icp,doppler]``
writes trajectories, ``table.md``/``table.json`` (with per-frame runtime) and plots to
``<out>/<YYYYmmdd-HHMMSS>/``. Settings per method are documented in :mod:`fourdrvo.baselines`
and recorded in ``table.json``.
"""
from __future__ import annotations

import sys

from fourdrvo.baselines import BASELINES
from fourdrvo.cli.eval import add_common_arguments, parse_lengths, sequences_arg
from fourdrvo.cli.threads import apply_threads


def add_arguments(parser) -> None:
    parser.add_argument("--data", required=True, help="a View-of-Delft or .npz-clips folder (detected), or KIND:PATH (vod:, npz:)")
    parser.add_argument("--methods", default=",".join(BASELINES),
                        help=f"comma-separated subset of {','.join(BASELINES)} (also: doppler-ackermann)")
    add_common_arguments(parser, "runs/baselines")


def run(args) -> int:
    from fourdrvo.baselines import make_baseline
    from fourdrvo.data.sources import open_frame_source
    from fourdrvo.eval.pipeline import BaselinePredictor, evaluate_source

    apply_threads(args.threads)
    lengths = parse_lengths(args.lengths)
    names = [m for m in args.methods.split(",") if m]
    if not names:
        raise ValueError("--methods: empty")
    predictors = [BaselinePredictor(make_baseline(m)) for m in names]
    run_dir = evaluate_source(open_frame_source(args.data, sequences_arg(args)), predictors, args.out,
                              lengths, args.step, not args.no_plots, (), not args.no_progress,
                              reference={"command": " ".join(sys.argv), "data": args.data})
    print((run_dir / "table.md").read_text())
    print(f"results: {run_dir}")
    return 0
