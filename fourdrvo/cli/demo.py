"""``fourdrvo demo``: 4DRVO-Net on a synthetic clip, end to end, on a fresh machine.

Generates (once; cached under ``--data``) a short View-of-Delft-format clip with a seed the bundled
model never saw in training, runs the bundled model and the classical baselines on it, and writes
under ``--out/<timestamp>`` (``--out/latest`` points there):

    table.md / table.json               t_rel / r_rel (paper Table I), KITTI, per-frame errors, runtime
    plots/trajectory_<clip>.png         bird's-eye trajectories (Fig. 6)
    plots/errors_vs_length.png          relative errors over segment length (Fig. 7)
    plots/confidence_4drvo-net_*.png    the predicted point confidences on the image (Fig. 11)
    trajectories/<clip>/<method>.{kitti,tum}  (evo names each after its method)

Uses the first CUDA device when there is one (``--device``). The clip is cached with a manifest
(``demo.json``: the parameters that made it and the size and SHA-256 of every file): other
parameters or a changed, missing or truncated file regenerate it (removing only the files it
lists); a file it did not write is an error naming that file.
"""
from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path
from typing import List, Optional

from fourdrvo.cli.threads import add_threads_argument, apply_threads, available_cores
from fourdrvo.io import atomic_write_json, read_json, sha256_file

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
    parser.add_argument("--refine", choices=["none", "map", "both"], default="both",
                        help="also report the network's poses refined by scan-to-local-map registration "
                             "(KISS-ICP's voxel map; method '4drvo-net+map'): both (default) | map | none")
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


MANIFEST = "demo.json"


def _files(root: str) -> List[str]:
    """Every file under ``root`` but the manifest, as sorted '/'-separated relative paths."""
    out = []
    for d, _, names in os.walk(root):
        for n in names:
            rel = os.path.relpath(os.path.join(d, n), root).replace(os.sep, "/")
            if rel != MANIFEST:
                out.append(rel)
    return sorted(out)


def write_manifest(root: str, params: dict) -> None:
    """``<root>/demo.json``: the parameters of the clip and the size and SHA-256 of every file."""
    files = {rel: {"size": os.path.getsize(os.path.join(root, rel)), "sha256": sha256_file(os.path.join(root, rel))}
             for rel in _files(root)}
    atomic_write_json(os.path.join(root, MANIFEST), {"params": params, "files": files}, indent=1, sort_keys=True)


def cache_problem(root: str, manifest: dict) -> Optional[str]:
    """Why the cache at ``root`` does not hold exactly the files of ``manifest`` (None: it does)."""
    files = manifest.get("files")
    if not isinstance(files, dict):
        return f"{os.path.join(root, MANIFEST)} lists no files"
    for rel, want in sorted(files.items()):
        path = os.path.join(root, rel)
        if not os.path.isfile(path) or os.path.islink(path):
            return f"{path} is missing"
        if os.path.getsize(path) != want.get("size") or sha256_file(path) != want.get("sha256"):
            return f"{path} differs from what was generated"
    return None


def _foreign_files(root: str, manifest: dict) -> List[str]:
    return [rel for rel in _files(root) if rel not in (manifest.get("files") or {})]


def _remove_cache(root: str, manifest: dict) -> None:
    """Delete the files the manifest lists (and folders left empty), then the manifest: nothing else."""
    for rel in manifest.get("files") or {}:
        path = os.path.join(root, rel)
        if os.path.lexists(path) and not os.path.isdir(path):
            os.remove(path)
    for d, _, _ in sorted(os.walk(root), key=lambda t: -len(t[0])):
        if d != root and not os.listdir(d):
            os.rmdir(d)
    os.remove(os.path.join(root, MANIFEST))
    os.rmdir(root)


def ensure_clip(root: str, frames: int, seed: int, progress: bool) -> str:
    """Generate the demo clip under ``root`` unless a clip with the same parameters is cached there,
    complete and unchanged (every file of its manifest ``demo.json`` with its size and SHA-256).

    A changed or incomplete cache is regenerated; only the files the manifest lists are removed.
    A file the cache did not write (it could add a clip) is an error naming it, and so is a
    non-empty folder without a manifest."""
    from fourdrvo.data.synthetic.generate import SynthConfig, generate_dataset

    if frames < 20:
        raise ValueError(f"--frames: need at least 20 frames for a 20 m segment, got {frames}")
    params = {"frames": frames, "seed": seed, "image_size": [640, 400], "clips": 1, "format": 2}
    stamp = os.path.join(root, MANIFEST)
    if os.path.isfile(stamp):
        manifest = read_json(stamp, "demo cache manifest")
        if isinstance(manifest, dict) and manifest.get("format") == 1 and "files" not in manifest:
            # A cache of the version before manifests: its demo.json marked the whole folder as the
            # cache, which that version replaced whole.
            print(f"regenerating the demo clip: {stamp} is of an older cache without a manifest")
            shutil.rmtree(root)
            manifest = None
        elif not isinstance(manifest, dict) or "files" not in manifest:
            raise ValueError(f"--data: {stamp} is not a demo cache manifest; choose another folder")
    else:
        manifest = None
    if manifest is not None:
        foreign = _foreign_files(root, manifest)
        if foreign:
            raise ValueError(f"--data: {os.path.join(root, foreign[0])} was not written by the demo cache "
                             f"({len(foreign)} such file(s)); remove it or choose another folder")
        problem = cache_problem(root, manifest)
        if problem is None and manifest.get("params") == params:
            return root
        print(f"regenerating the demo clip: {problem or 'other parameters'}")
        _remove_cache(root, manifest)
    elif os.path.lexists(root):
        if not os.path.isdir(root) or os.listdir(root):
            raise ValueError(f"--data: {root} exists and is not a demo clip cache (no {MANIFEST}); "
                             "choose another folder")
        os.rmdir(root)
    tmp = root.rstrip("/") + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    t0 = time.perf_counter()
    # The network's input size (the loader then does not resize), the bundled model's training size.
    cfg = SynthConfig(n_clips=1, n_frames=frames, seed=seed, image_size=(640, 400), lidar_points=0,
                      split=(1.0, 0.0, 0.0))
    generate_dataset(tmp, cfg, workers=min(2, available_cores()), progress=progress)
    write_manifest(tmp, params)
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
    from fourdrvo.eval.pipeline import BaselinePredictor, evaluate_source, with_refinement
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
    run_dir = evaluate_source(open_frame_source(spec or f"vod:{root}"), with_refinement(model, args.refine) + baselines,
                                args.out,
                                plots=not args.no_plots, confidence_frames=(0, args.frames // 2),
                                progress=not args.no_progress,
                                reference={"command": " ".join(sys.argv), "checkpoint": args.checkpoint,
                                           "data": root, "device": device, "refine": args.refine})
    print((run_dir / "table.md").read_text())
    print(f"4DRVO-Net ({Path(args.checkpoint).name}) on {device}, {threads} CPU thread(s); {time.perf_counter() - t0:.0f} s in all")
    print(f"results: {run_dir}")
    print(f"  table      {run_dir / 'table.md'}")
    if not args.no_plots:
        print(f"  plots      {run_dir / 'plots'}  (trajectories, errors vs length, point confidence)")
    print(f"  trajectories {run_dir / 'trajectories'}  (<clip>/<method>.kitti and .tum)")
    return 0
