"""``fourdrvo eval``: evaluate trajectory files or a checkpoint; tables (Table I) and plots.

Two modes:

* files: ``fourdrvo eval --gt GT_DIR --pred [NAME=]PRED_DIR [--pred ...]``: a folder of KITTI
  (12 numbers) or TUM (8 fields) files per sequence (``<seq>.txt``, ``.kitti``, ``.tum``, kiss-icp's
  ``<seq>_poses_kitti.txt``), or a fourdrvo run folder (``NAME`` picks its method);
  :mod:`fourdrvo.eval.trajectories` reads them;
* model: ``fourdrvo eval --data DATA --checkpoint CKPT [--loader module:callable]`` runs the
  predictor returned by the loader over every sequence of the data (a folder, format detected,
  or ``KIND:PATH``).

Results go to ``<out>/<YYYYmmdd-HHMMSS>/`` with ``<out>/latest`` pointing at the newest run.
"""
from __future__ import annotations

import sys
from pathlib import Path

from fourdrvo.cli.threads import add_threads_argument, apply_threads
from fourdrvo.eval import metrics as M

DEFAULT_LOADER = "fourdrvo.inference.predictor:load_predictor"
BIDIRECTIONAL_LOADER = "fourdrvo.inference.predictor:load_bidirectional_predictor"


def parse_lengths(text: str):
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--lengths: expected comma-separated metres, got {text!r}") from None
    if not vals or any(v <= 0 for v in vals):
        raise ValueError(f"--lengths: expected positive metres, got {text!r}")
    return vals


def parse_pred(items):
    """``["a=dir1", "dir2", "b=run#4drvo-net+map"]`` -> ``{"a": "dir1", "dir2": "dir2",
    "b": ("run", "4drvo-net+map")}``: the name defaults to the dir name; in a run folder it is also
    the method read, unless ``#METHOD`` after the folder names another (a run of several methods,
    e.g. ``eval --refine both``, shown under a new name)."""
    out = {}
    for it in items:
        name, sep, path = it.partition("=")
        if not sep:
            name, path = Path(it.rstrip("/")).name or "pred", it
        if not name or name == "gt" or name in out:
            raise ValueError(f"--pred: method names must be unique, non-empty and not 'gt' ({it!r})")
        folder, hash_, method = path.rpartition("#")
        if hash_:
            if not folder or not method:
                raise ValueError(f"--pred: expected [NAME=]DIR[#METHOD], got {it!r}")
            out[name] = (folder, method)
        else:
            out[name] = path
    return out


def add_common_arguments(parser, default_out: str) -> None:
    parser.add_argument("--out", default=default_out, help=f"results root (default {default_out})")
    parser.add_argument("--sequences", default=None, help="comma-separated subset of sequences")
    parser.add_argument("--lengths", default=",".join(str(int(x)) for x in M.PAPER_LENGTHS),
                        help="segment lengths in m (default 20..160 step 20; KITTI 100..800 is always reported too)")
    parser.add_argument("--step", type=int, default=M.DEFAULT_STEP, help="start a segment every STEP frames (default 10)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_threads_argument(parser)


def add_arguments(parser) -> None:
    parser.add_argument("--gt", help="folder of ground-truth trajectory files, or a run folder (files mode)")
    parser.add_argument("--pred", action="append", default=[], metavar="[NAME=]DIR[#METHOD]",
                        help="folder of predicted trajectory files (<seq>.txt/.kitti/.tum, kiss-icp's "
                             "<seq>_poses_kitti.txt), or a run folder whose method NAME (or #METHOD) is read; "
                             "repeat for several methods")
    parser.add_argument("--format", choices=["auto", "kitti", "tum"], default="auto", help="trajectory file format")
    parser.add_argument("--data", help="data (model mode): a View-of-Delft or .npz-clips folder (detected), or KIND:PATH (vod:, npz:)")
    parser.add_argument("--checkpoint", help="model checkpoint (model mode)")
    parser.add_argument("--loader", default=DEFAULT_LOADER,
                        help=f"module:callable building a predictor from (checkpoint, device) (default {DEFAULT_LOADER})")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--refine", choices=["none", "map", "both"], default="none",
                        help="model mode: 'map' refines each network pose by scan-to-local-map registration "
                             "(KISS-ICP's voxel map, the kiss-icp baseline's settings; method '<name>+map'); "
                             "'both' reports the network and the refined network (default none)")
    parser.add_argument("--bidirectional", action="store_true",
                        help="model mode: average each pair's pose with its time-reversed estimate (method "
                             "'4drvo-net-bi'; for a network trained with aug_reverse, fourdrvo.data.pairs)")
    parser.add_argument("--confidence-frames", default="0",
                        help="comma-separated frame indices for the point-confidence overlay (model mode)")
    add_common_arguments(parser, "runs/eval")


def sequences_arg(args):
    return [s for s in args.sequences.split(",") if s] if args.sequences else None


def run(args) -> int:
    from fourdrvo.data.sources import open_frame_source
    from fourdrvo.eval.pipeline import (evaluate_prediction_dirs, evaluate_source, load_checkpoint_predictor,
                                        with_refinement)

    apply_threads(args.threads)
    lengths = parse_lengths(args.lengths)
    if args.pred:
        if not args.gt:
            raise ValueError("--gt: required with --pred")
        if args.checkpoint:
            raise ValueError("--checkpoint: use either --pred (files) or --checkpoint (model), not both")
        run_dir = evaluate_prediction_dirs(args.gt, parse_pred(args.pred), args.out, args.format,
                                           sequences_arg(args), lengths, args.step, not args.no_plots,
                                           reference={"command": " ".join(sys.argv)})
    elif args.checkpoint:
        if not args.data:
            raise ValueError("--data: required with --checkpoint")
        loader = args.loader
        if args.bidirectional:
            if loader != DEFAULT_LOADER:
                raise ValueError(f"--bidirectional: works with the default loader only, got --loader {loader}")
            loader = BIDIRECTIONAL_LOADER
        predictor = load_checkpoint_predictor(args.checkpoint, loader, args.device)
        frames = [int(x) for x in args.confidence_frames.split(",") if x.strip()]
        run_dir = evaluate_source(open_frame_source(args.data, sequences_arg(args)),
                                  with_refinement(predictor, args.refine), args.out,
                                  lengths, args.step, not args.no_plots, frames, not args.no_progress,
                                  reference={"command": " ".join(sys.argv), "checkpoint": str(args.checkpoint),
                                             "data": args.data, "refine": args.refine,
                                             "bidirectional": args.bidirectional})
    else:
        raise ValueError("nothing to evaluate: give --gt DIR --pred DIR, or --data SPEC --checkpoint CKPT")
    print((run_dir / "table.md").read_text())
    print(f"results: {run_dir}")
    return 0
