"""How much of a checkpoint's validation score is its BatchNorm statistics of the moment?

    python benchmarks/validation_bn_sensitivity.py --data DIR [--batches 100] [--batch-size 16]
                                                   CHECKPOINT [CHECKPOINT ...]

For every checkpoint: the validation metrics of ``fourdrvo train`` (``fourdrvo.train.loop.validate``
on the data's validation split) as saved, then again after the BatchNorm running statistics were
re-estimated from ``--batches`` augmented training batches (cumulative average: ``momentum=None``,
no gradients, weights untouched; the batches and their augmentation are seeded, so a rerun gives
the same numbers). During training the statistics are an exponential average of the
last few batches, and they keep moving at any learning rate. If re-estimating them moves the score
by more than the gap between two late checkpoints, the ranking of those checkpoints is noise.
"""
from __future__ import annotations

import argparse
import itertools
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402
from torch.optim.swa_utils import update_bn  # noqa: E402
from torch.utils.data import DataLoader  # noqa: E402


def reestimate_batchnorm(model: torch.nn.Module, dataset, batches: int, batch_size: int, seed: int = 123) -> int:
    """Replace the running statistics of every BatchNorm in ``model`` by their average over
    ``batches`` shuffled batches of ``dataset`` (``torch.optim.swa_utils.update_bn``: train mode,
    ``momentum=None``, no gradients); the model is left in eval mode. Returns the number of batches
    used (fewer when the dataset is smaller)."""
    from fourdrvo.data.pairs import collate_pairs
    from fourdrvo.train.loop import to_device

    if not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules()):
        raise ValueError("the model has no BatchNorm layer")
    device = next(model.parameters()).device
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, drop_last=True, collate_fn=collate_pairs,
                        generator=torch.Generator().manual_seed(seed))
    used = min(batches, len(loader))
    if used == 0:
        raise ValueError(f"the training split has fewer than --batch-size {batch_size} pairs")
    # the training augmentation draws from torch's global generator (RadarPairDataset, train=True)
    torch.manual_seed(seed)
    with torch.no_grad():
        update_bn((to_device(b, device) for b in itertools.islice(loader, used)), model)
    model.eval()
    return used


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", help="checkpoint files (.safetensors with their .json sidecars)")
    ap.add_argument("--data", required=True, help="the training data (train and val splits)")
    ap.add_argument("--batches", type=int, default=100, help="training batches for the re-estimate")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's)")
    args = ap.parse_args(argv)
    if args.batches < 1 or args.batch_size < 1:
        ap.error("--batches and --batch-size must be at least 1")
    if args.threads:
        torch.set_num_threads(args.threads)

    from fourdrvo.model import load_checkpoint
    from fourdrvo.train.config import TrainConfig
    from fourdrvo.train.loop import build_datasets, validate

    cfg = TrainConfig(data=args.data, batch_size=args.batch_size, workers=0, augment=True)
    cpu = torch.device("cpu")
    print("| checkpoint | BN statistics | val t_rel | val r_rel | val_score | s |")
    print("|---|---|---|---|---|---|")
    for path in args.checkpoints:
        name = os.path.basename(path)
        for reestimate in (False, True):
            model, _ = load_checkpoint(path)
            train_ds, val_ds = build_datasets(cfg, model.cfg)
            if val_ds is None:
                raise SystemExit(f"--data {args.data}: no validation split")
            t = time.perf_counter()
            label = "as saved"
            if reestimate:
                used = reestimate_batchnorm(model, train_ds, args.batches, args.batch_size)
                label = f"re-estimated ({used} batches)"
            v = validate(model, val_ds, cpu, cfg, False)
            fmt = lambda x: "n/a" if x is None else f"{x:.4f}"  # noqa: E731
            print(f"| {name} | {label} | {fmt(v['val_t_rel'])} | {fmt(v['val_r_rel'])} | {v['val_score']:.4f} | "
                  f"{time.perf_counter() - t:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
