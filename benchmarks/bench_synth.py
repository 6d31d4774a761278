"""Synthetic data generation speed, end to end: trajectory, scene, radar, rendering, JPEG encoding
and writing every file of both sensor folders; at full VoD resolution (1936 x 1216) by default, or
at the training data's settings (``--image-size 640 400 --lidar-points 0``, what the GPU
machine's training calls generate).

    python benchmarks/bench_synth.py [--clips 2] [--frames 50] [--workers 1 2 4 8 16] [--out DIR]
                                     [--image-size W H] [--lidar-points N]

Target (issue 19): >= 5 frames/s on 2 CPU cores. Prints a per-stage breakdown of one process and
frames/s (and frames/s per worker) for every worker count of ``--workers``. Worker processes run
with one thread each (``generate.THREAD_ENV`` = 1 before they start, ``cv2.setNumThreads(1)``,
``torch.set_num_threads(1)`` where torch is loaded): one OpenCV / BLAS / OpenMP pool per core in
every worker oversubscribed the cores of the GPU machine (16 workers: 14.7 frames/s before).
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from fourdrvo.data.synthetic import ClipSimulator, SynthConfig, generate_dataset  # noqa: E402
from fourdrvo.data.vod import VOD_IMAGE_SIZE  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clips", type=int, default=2)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--profile", default="vod")
    ap.add_argument("--out", default=None, help="scratch folder (default: a temporary one, removed)")
    ap.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"), default=list(VOD_IMAGE_SIZE))
    ap.add_argument("--lidar-points", type=int, default=SynthConfig.lidar_points)
    args = ap.parse_args()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"python {platform.python_version()}, opencv {cv2.__version__}, numpy {np.__version__}, "
          f"cpus {os.cpu_count()} (usable {cores}), image {args.image_size[0]}x{args.image_size[1]}, "
          f"lidar points {args.lidar_points}, profile {args.profile}")

    sizes = dict(image_size=tuple(args.image_size), lidar_points=args.lidar_points, profile=args.profile)
    cfg = SynthConfig(n_clips=args.clips, n_frames=args.frames, seed=0, **sizes)
    # per-stage breakdown, one process
    sim = ClipSimulator(SynthConfig(n_clips=1, n_frames=20, seed=0, **sizes), 0)
    stages = {"radar": 0.0, "render": 0.0, "jpeg": 0.0}
    for k in range(20):
        t = time.perf_counter(); sim.radar(k); stages["radar"] += time.perf_counter() - t
        t = time.perf_counter(); img = sim.image(k); stages["render"] += time.perf_counter() - t
        t = time.perf_counter(); cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90]); stages["jpeg"] += time.perf_counter() - t
    print("per frame, one process: " + ", ".join(f"{k} {1000 * v / 20:.1f} ms" for k, v in stages.items()))

    for workers in sorted(set(args.workers)):
        out = args.out or tempfile.mkdtemp(prefix="bench_synth_")
        try:
            t = time.perf_counter()
            generate_dataset(out, cfg, workers=workers, progress=False, overwrite=args.out is not None)
            dt = time.perf_counter() - t
        finally:
            if args.out is None:
                shutil.rmtree(out, ignore_errors=True)
        n = cfg.total_frames()
        print(f"workers={workers}: {n} frames in {dt:.1f} s = {n / dt:.1f} frames/s "
              f"({n / dt / workers:.2f} per worker; incl. process start, scene build and writing)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
