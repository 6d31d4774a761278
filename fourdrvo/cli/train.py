"""``fourdrvo train``: supervised training of 4DRVO-Net (``fourdrvo.train``): a config file, the
options below and ``--set key=value`` overrides build the :class:`~fourdrvo.train.config.TrainConfig`.

Resuming (``--resume RUN_DIR`` or a checkpoint path) restores weights, optimizer, scheduler, the
epoch counter, every RNG and the run's settings (its ``config.json``; ``--set`` changes one, a
``--config`` file is refused), and the data order is a pure function of (seed, epoch), so the loss
curve continues exactly as an uninterrupted run would (tested). Multi-GPU: ``torchrun
--nproc_per_node=G -m fourdrvo train ...`` (``fourdrvo.train.distributed``).
"""
from __future__ import annotations

import os

import torch

from fourdrvo.cli.threads import add_threads_argument, apply_threads
from fourdrvo.train.config import FIELDS_ADDED_LATER, TrainConfig, apply_overrides, load_config_file
from fourdrvo.train.loop import train
from fourdrvo.train.state import find_checkpoint, run_dir_of


def add_arguments(parser) -> None:
    parser.add_argument("--config", help="YAML or JSON file with TrainConfig fields (model: {...} for ModelConfig); "
                                         "not with --resume")
    parser.add_argument("--data", help="dataset: a View-of-Delft-layout folder (real or fourdrvo synth), or vod:PATH")
    parser.add_argument("--out", help="run directory (default runs/train)")
    parser.add_argument("--epochs", type=int)
    parser.add_argument("--batch-size", type=int, dest="batch_size")
    parser.add_argument("--lr", type=float)
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--backend", choices=["custom", "reference"])
    parser.add_argument("--bf16", action="store_true", default=None, help="bfloat16 autocast (CUDA)")
    parser.add_argument("--workers", type=int)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override any field, e.g. --set model.fusion=none --set max_steps_per_epoch=10")
    parser.add_argument("--resume", help="run directory or checkpoint to continue from (exactly, with the run's "
                                         "own settings; change one with --set, e.g. --set epochs=N)")
    parser.add_argument("--init", help="fine-tune from a checkpoint's weights (e.g. the bundled model), "
                                       "with a fresh optimizer and schedule")
    parser.add_argument("--cuda-graph", dest="cuda_graph", choices=["auto", "on", "off"],
                        help="replay the training step from a CUDA graph (default auto: on CUDA, eager "
                             "with a warning where capture fails)")
    parser.add_argument("--no-progress", action="store_true")
    add_threads_argument(parser)


def config_from_args(args) -> TrainConfig:
    d = TrainConfig().to_dict()
    if args.config and args.resume:
        # The file would silently replace the run's own settings (epochs, schedule, model), and a
        # resume is only exact with those.
        raise ValueError("--config: a resumed run keeps the settings in its config.json; "
                         "change one with --set KEY=VALUE (e.g. --set epochs=N)")
    if args.config:
        file_d = load_config_file(args.config)
        model_over = file_d.pop("model", {}) or {}
        d.update(file_d)
        d["model"] = {**d["model"], **model_over}
    if args.resume:
        run = run_dir_of(find_checkpoint(args.resume))
        run_cfg = os.path.join(run, "config.json")
        if os.path.isfile(run_cfg):
            # The stored out path is the directory the run was started in: a copied run continues in
            # the copy.
            stored = {**FIELDS_ADDED_LATER, **load_config_file(run_cfg)}
            d.update({k: v for k, v in stored.items() if k != "out"})
        d["out"] = run
    for name in ("data", "out", "epochs", "batch_size", "lr", "device", "backend", "bf16", "workers", "seed", "init",
                 "cuda_graph"):
        v = getattr(args, name, None)
        if v is not None:
            d[name] = v
    if args.no_progress:
        d["progress"] = False
    d = apply_overrides(d, args.set)
    if d.get("data"):
        d["data"] = training_data_root(d["data"])
    return TrainConfig.from_dict(d)


def training_data_root(spec: str) -> str:
    """The dataset root of ``--data`` (a bare folder or ``vod:PATH``): training reads the
    View-of-Delft layout only (the frame-pair dataset needs images and calibration per frame)."""
    from fourdrvo.data.sources import parse_data_spec

    kind, path = parse_data_spec(spec)
    if kind != "vod":
        raise ValueError(f"--data: training reads the View-of-Delft layout (a folder or vod:PATH); {spec} is {kind}")
    return path


def run(args) -> int:
    apply_threads(args.threads)
    cfg = config_from_args(args)
    res = train(cfg, resume=args.resume)
    if res["history"]:
        last = res["history"][-1]
        print(f"trained to epoch {last['epoch']}: " + ", ".join(
            f"{k}={v:.4g}" for k, v in last.items() if isinstance(v, float)))
    if res["log"]:
        from fourdrvo.eval.plots import plot_training_curves

        plot_training_curves(res["log"], os.path.join(res["run_dir"], "curves.png"),
                             title=os.path.basename(os.path.normpath(res["run_dir"])))
    print(f"run directory: {res['run_dir']} (checkpoints/last.json, best.json, log.csv, curves.png)")
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
    return 0
