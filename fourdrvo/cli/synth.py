"""``fourdrvo synth``: generate a synthetic View-of-Delft-format dataset.

Training / validation sets come from ``--seed`` (below the test-set seed space); the held-out
test set from ``--testset configs/synthetic_testset.json``. The output folder must be empty unless
``--overwrite`` (which removes only the files of an earlier run's manifest).
"""
from __future__ import annotations

import time

from fourdrvo.cli.threads import add_threads_argument, apply_threads


def add_arguments(parser) -> None:
    parser.add_argument("--out", required=True, help="output root (gets radar/, lidar/, clips/)")
    parser.add_argument("--clips", type=int, default=4, help="number of clips (default 4)")
    parser.add_argument("--frames", type=int, default=100, help="frames per clip (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; output is a function of it")
    parser.add_argument("--profile", default="vod", choices=["vod", "dense"],
                        help="radar profile: vod (150-350 pts/frame) or dense (~512, the paper's in-house set)")
    parser.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"), default=None,
                        help="image size (default VoD's 1936 1216); P2 is scaled to it")
    parser.add_argument("--workers", type=int, default=1, help="processes (clips are split into chunks)")
    parser.add_argument("--missing-start-poses", type=int, default=0,
                        help="empty pose files at each clip start (reproduces a VoD quirk)")
    parser.add_argument("--lidar-points", type=int, default=4096, help="size of the LiDAR stand-in scans")
    parser.add_argument("--split", type=float, nargs=3, metavar=("TRAIN", "VAL", "TEST"), default=None,
                        help="fractions of the clips in clips/split.json (default 0.6 0.15 0.25; the "
                             "held-out test set is --testset, so training data can use e.g. 0.85 0.15 0)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a dataset an earlier fourdrvo synth wrote in --out (only the files its "
                             "synth_manifest.json lists are removed; anything else there makes it refuse)")
    parser.add_argument("--no-randomize", action="store_true",
                        help="VoD's rig, the 'street' scene and fixed noise levels for every clip (default: drawn "
                             "per clip)")
    parser.add_argument("--testset", default=None, metavar="JSON",
                        help="write the held-out test clips of this seeds file (configs/synthetic_testset.json) "
                             "instead of --clips/--frames/--seed")
    parser.add_argument("--allow-test-seeds", action="store_true",
                        help="permit a --seed in the test-set seed space (never for training data)")
    add_threads_argument(parser)


def run(args) -> int:
    apply_threads(args.threads)
    from fourdrvo.data.synthetic import SynthConfig, generate_dataset
    from fourdrvo.data.synthetic.generate import load_clip_specs
    from fourdrvo.data.vod import VOD_IMAGE_SIZE

    # bad arguments and disk errors go to the one error handler of fourdrvo.cli (one line, exit 2)
    if args.workers < 1:
        raise ValueError(f"--workers: expected a positive integer, got {args.workers}")
    specs = load_clip_specs(args.testset) if args.testset else None
    cfg = SynthConfig(n_clips=args.clips, n_frames=args.frames, seed=args.seed, profile=args.profile,
                      image_size=tuple(args.image_size) if args.image_size else VOD_IMAGE_SIZE,
                      missing_start_poses=args.missing_start_poses, lidar_points=args.lidar_points,
                      randomize=not args.no_randomize, clip_specs=specs,
                      allow_test_seeds=args.allow_test_seeds,
                      **({"split": tuple(args.split)} if args.split else {}))
    t0 = time.perf_counter()
    generate_dataset(args.out, cfg, workers=args.workers, progress=not args.no_progress,
                     overwrite=args.overwrite)
    dt = time.perf_counter() - t0
    n = cfg.total_frames()
    split = cfg.split_table()
    print(f"wrote {cfg.n_clips} clips x {cfg.frames_of(0)} frames to {args.out} in {dt:.1f} s "
          f"({n / dt:.1f} frames/s); split: " + ", ".join(f"{k} {len(v)}" for k, v in split.items()))
    return 0
