"""``fourdrvo demo``: 4DRVO-Net on a synthetic clip, end to end, on a fresh machine.

Generates (once; cached under ``--data``) a short View-of-Delft-format clip with a seed the bundled
model never saw in training, runs the bundled model and the classical baselines on it, and writes
under ``--out/<timestamp>`` (``--out/latest`` points there):

    table.md / table.json               t_rel / r_rel (paper Table I), KITTI, per-frame errors, runtime
    plots/trajectory_<clip>.png         bird's-eye trajectories (Fig. 6)
    plots/errors_vs_length.png          relative errors over segment length (Fig. 7)
    plots/confidence_4drvo-net_*.png    the predicted point confidences on the image (Fig. 11)
    trajectories/<clip>/<method>.{kitti,tum}  (evo names each after its method)

Uses the first CUDA device when there is one (``--device``). The clip is cached with the parameters
that made it (``demo.json``): other parameters regenerate it.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

from fourdrvo.cli.threads import add_threads_argument, apply_threads, available_cores

BUNDLED = Path(__file__).resolve().parents[1] / "assets" / "weights" / "4drvo-net-synthetic.safetensors"
DEFAULT_BASELINES = "gicp,kiss-icp"
# A dataset seed no training run uses (training data: seed 1; the test set has its own seed space):
# its clip drives 24 m in the first 50 frames and turns, so even a short demo has a 20 m segment.
DEMO_SEED = 4


def add_arguments(parser) -> None:
    parser.add_argument("--data", default="data/demo-clip",
                        help="cache folder of the generated clip (default data/demo-clip); or a data set to run "
                             "on instead: a View-of-Delft or .npz-clips folder, or KIND:PATH (vod:, npz:)")
    parser.add_argument("--out", default="runs/demo", help="results root (default runs/demo)")
    parser.add_argument("--checkpoint", default=str(BUNDLED), help="model checkpoint (default: the bundled model)")
    parser.add_argument("--baselines", default=DEFAULT_BASELINES,
                        help=f"comma-separated classical methods to compare (default {DEFAULT_BASELINES}; '' for none)")
    parser.add_argument("--frames", type=int, default=150, help="frames of the clip (default 150, 15 s at 10 Hz)")
    parser.add_argument("--seed", type=int, default=DEMO_SEED, help=f"clip seed (default {DEMO_SEED})")
    parser.add_argument("--device", default="auto", help="auto (CUDA when available) | cpu | cuda[:N]")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_threads_argument(parser)


def resolve_device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device: {name} asked for, but torch sees no CUDA device")
    return name


def ensure_clip(root: str, frames: int, seed: int, progress: bool) -> str:
    """Generate the demo clip under ``root`` unless a clip with the same parameters is cached there."""
    from fourdrvo.data.synthetic.generate import SynthConfig, generate_dataset

    if frames < 20:
        raise ValueError(f"--frames: need at least 20 frames for a 20 m segment, got {frames}")
    params = {"frames": frames, "seed": seed, "image_size": [640, 400], "clips": 1, "format": 1}
    stamp = os.path.join(root, "demo.json")
    if os.path.isfile(stamp):
        with open(stamp) as f:
            if json.load(f) == params:
                return root
    if os.path.isdir(root):
        # only a folder this command made (it has demo.json or is empty) is replaced
        if os.listdir(root) and not os.path.isfile(stamp):
            raise ValueError(f"--data: {root} exists and is not a demo clip cache; choose another folder")
        shutil.rmtree(root)
    tmp = root.rstrip("/") + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    t0 = time.perf_counter()
    # The network's input size (the loader then does not resize), the bundled model's training size.
    cfg = SynthConfig(n_clips=1, n_frames=frames, seed=seed, image_size=(640, 400), lidar_points=0,
                      split=(1.0, 0.0, 0.0))
    generate_dataset(tmp, cfg, workers=min(2, available_cores()), progress=progress)
    with open(os.path.join(tmp, "demo.json"), "w") as f:
        json.dump(params, f)
    os.replace(tmp, root)  # a cache is complete or absent, never half-written
    print(f"generated a {frames}-frame synthetic clip (seed {seed}) in {time.perf_counter() - t0:.1f} s: {root}")
    return root


def user_data(data: str):
    """``--data`` when it names a data set to run on (``KIND:PATH``, or a folder of a detected
    format that is not a demo cache), else None: the folder caches the generated clip."""
    from fourdrvo.data.sources import FRAME_SOURCES, detect_format

    kind, sep, _ = data.partition(":")
    if sep and kind in FRAME_SOURCES and not os.path.exists(data):
        return data
    if not os.path.isdir(data) or os.path.isfile(os.path.join(data, "demo.json")) or not os.listdir(data):
        return None
    try:
        detect_format(data)
    except ValueError:
        return None  # ensure_clip refuses to replace a folder that is no demo cache
    return data


def run(args) -> int:
    from fourdrvo.baselines import make_baseline
    from fourdrvo.data.sources import open_frame_source
    from fourdrvo.eval.pipeline import BaselinePredictor, evaluate_source
    from fourdrvo.inference import load_predictor

    threads = apply_threads(args.threads)
    if not os.path.isfile(args.checkpoint):
        raise FileNotFoundError(f"--checkpoint: {args.checkpoint} does not exist")
    device = resolve_device(args.device)
    names = [m for m in args.baselines.split(",") if m]
    baselines = [BaselinePredictor(make_baseline(m)) for m in names]  # unknown names fail before any work
    t0 = time.perf_counter()
    spec = user_data(args.data)
    root = spec or ensure_clip(args.data, args.frames, args.seed, not args.no_progress)
    model = load_predictor(args.checkpoint, device)
    run_dir = evaluate_source(open_frame_source(spec or f"vod:{root}"), [model] + baselines, args.out,
                                plots=not args.no_plots, confidence_frames=(0, args.frames // 2),
                                progress=not args.no_progress,
                                reference={"command": " ".join(sys.argv), "checkpoint": args.checkpoint,
                                           "data": root, "device": device})
    print((run_dir / "table.md").read_text())
    print(f"4DRVO-Net ({Path(args.checkpoint).name}) on {device}, {threads} CPU thread(s); {time.perf_counter() - t0:.0f} s in all")
    print(f"results: {run_dir}")
    print(f"  table      {run_dir / 'table.md'}")
    if not args.no_plots:
        print(f"  plots      {run_dir / 'plots'}  (trajectories, errors vs length, point confidence)")
    print(f"  trajectories {run_dir / 'trajectories'}  (<clip>/<method>.kitti and .tum)")
    return 0
