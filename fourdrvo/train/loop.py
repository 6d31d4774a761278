"""The training loop of ``fourdrvo train``: supervised training of 4DRVO-Net on View-of-Delft-format
data. Settings: :class:`fourdrvo.train.config.TrainConfig`; checkpoints and resume state:
:mod:`fourdrvo.train.state`; DDP: :mod:`fourdrvo.train.distributed`.

Run directory ``<out>/``:
    config.json                 the resolved TrainConfig
    log.csv, log.jsonl          one row per epoch (train loss terms, lr, validation metrics, time)
    checkpoints/                one set of files per epoch and the last / best pointers
                                (fourdrvo.train.state: the write order that survives a crash at
                                any point)

A resumed run writes into the run directory it resumes (``cfg.out`` must be that directory or
empty), so a copied run (``cp -a run run2; --resume run2``) continues in its copy.

Resuming (``--resume RUN_DIR`` or a checkpoint path) restores weights, optimizer, scheduler, the
epoch counter and every RNG, and the data order is a pure function of (seed, epoch), so the loss
curve continues exactly as an uninterrupted run would (tested).

Multi-GPU / multi-node: see :mod:`fourdrvo.train.distributed`.
"""
from __future__ import annotations

import math
import os
import random
import time
from typing import Any, Dict, List, Optional

import numpy as np
import torch
import torch.distributed as dist

from fourdrvo.records import PairBatch
from fourdrvo.train.captured_step import make_train_step
from fourdrvo.train.config import TrainConfig, model_config
from fourdrvo.train.distributed import DistInfo, init_distributed, resolve_device
from fourdrvo.train.state import (find_checkpoint, load_training_state, reconcile, run_dir_of, save_epoch,
                                  set_rng_state, write_json)


def build_datasets(cfg: TrainConfig, mcfg):
    from fourdrvo.data.pairs import RadarPairDataset

    if not cfg.data:
        raise ValueError("data: give the dataset root (a View-of-Delft download or a synthetic set)")
    H, W = mcfg.image_size
    common = dict(num_points=mcfg.num_points, image=mcfg.uses_images, image_size=(W, H), seed=cfg.seed,
                  image_uint8=True)
    train = RadarPairDataset(cfg.data, split=cfg.train_split, train=True, augment=cfg.augment,
                             aug_rot_deg=tuple(cfg.aug_rot_deg), aug_trans=tuple(cfg.aug_trans),
                             aug_still_m=cfg.aug_still_m, aug_reverse=cfg.aug_reverse, **common)
    val = None
    if cfg.val_split:
        # Without val_data a dataset without that split trains without validation; a val_data
        # given for validation must have it.
        root = cfg.val_data or cfg.data
        try:
            val = RadarPairDataset(root, split=cfg.val_split, train=False, **common)
        except KeyError:
            if cfg.val_data:
                raise ValueError(f"val_data: {cfg.val_data} has no split {cfg.val_split!r}") from None
            val = None
        if val is not None and len(val) == 0:
            if cfg.val_data:
                raise ValueError(f"val_data: split {cfg.val_split!r} of {cfg.val_data} has no frame pairs")
            val = None
    if len(train) == 0:
        raise ValueError(f"data: split {cfg.train_split!r} of {cfg.data} has no frame pairs")
    return train, val


def epoch_loader(ds, cfg: TrainConfig, info: DistInfo, epoch: int, device: torch.device):
    """The loader of one epoch. Its order and the augmentation draws depend only on (seed, epoch),
    which is what makes ``--resume`` reproduce an uninterrupted run exactly."""
    from torch.utils.data import DataLoader
    from torch.utils.data.distributed import DistributedSampler

    from fourdrvo.data.pairs import collate_pairs, worker_init

    per_rank = cfg.batch_size // info.world
    g = torch.Generator().manual_seed(cfg.seed * 100003 + epoch)
    sampler = None
    if info.world > 1:
        sampler = DistributedSampler(ds, num_replicas=info.world, rank=info.rank, shuffle=True, seed=cfg.seed,
                                     drop_last=True)
        sampler.set_epoch(epoch)
    return DataLoader(ds, batch_size=per_rank, shuffle=sampler is None, sampler=sampler, generator=g,
                      num_workers=cfg.workers, collate_fn=collate_pairs, drop_last=True, worker_init_fn=worker_init,
                      pin_memory=device.type == "cuda", persistent_workers=False)


def to_device(batch: PairBatch, device: torch.device) -> PairBatch:
    """Copy the tensors of a batch to ``device``; uint8 images become float32 in [0, 1] there."""
    from fourdrvo.data.pairs import images_to_float

    return images_to_float({k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v)
                            for k, v in batch.items()})


@torch.inference_mode()
def validate(model, ds, device: torch.device, cfg: TrainConfig, bf16: bool) -> Dict[str, Any]:
    """Per-frame errors and the paper's t_rel / r_rel over the validation clips (model.eval())."""
    from torch.utils.data import DataLoader

    from fourdrvo.data.pairs import collate_pairs, worker_init
    from fourdrvo.eval import metrics as M
    from fourdrvo.geometry import relative_to_absolute

    n = len(ds) if not cfg.max_val_pairs else min(len(ds), cfg.max_val_pairs)
    subset = torch.utils.data.Subset(ds, list(range(n)))
    loader = DataLoader(subset, batch_size=max(1, cfg.batch_size), shuffle=False, num_workers=cfg.workers,
                        collate_fn=collate_pairs, worker_init_fn=worker_init)
    was_training = model.training
    model.eval()
    pred: Dict[str, List[np.ndarray]] = {}
    gt: Dict[str, List[np.ndarray]] = {}
    le, lt = [], []
    for batch in loader:
        b = to_device(batch, device)
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16):
            out = model(b)
        terms = model.loss(out, b)
        le.append(float(terms["L_e_final"]))
        lt.append(float(terms["L_t_final"]))
        T = out["T"].double().cpu().numpy()
        Tg = b["T_gt"].double().cpu().numpy()
        for i, seq in enumerate(batch["sequence"]):
            pred.setdefault(seq, []).append(T[i])
            gt.setdefault(seq, []).append(Tg[i])
    model.train(was_training)
    res: Dict[str, Any] = {"val_L_e": float(np.mean(le)), "val_L_t": float(np.mean(lt))}
    t_rel, r_rel, rte, rae, gain, still, yaw_bias, step = [], [], [], [], [], [], [], []
    for seq in pred:
        fe = M.frame_errors_relative(np.stack(gt[seq]), np.stack(pred[seq]))
        rte.append(fe.rte)
        rae.append(fe.rae)
        gain.append(fe.turn_gain)
        still.append(fe.rae_still)
        yaw_bias.append(abs(fe.yaw_bias))
        step.append(fe.step_gain)
        re = M.relative_errors(relative_to_absolute(np.stack(gt[seq])), relative_to_absolute(np.stack(pred[seq])))
        if math.isfinite(re.t_rel):
            t_rel.append(re.t_rel)
            r_rel.append(re.r_rel)
    res["val_rte"] = float(np.mean(rte))
    res["val_rae"] = float(np.mean(rae))
    res["val_t_rel"] = float(np.mean(t_rel)) if t_rel else None
    res["val_r_rel"] = float(np.mean(r_rel)) if r_rel else None
    # Straight frames dominate most clips, so RAE and r_rel stay low for a model that never turns
    # ... and a small yaw bias, which the long segments of a test clip add up, hides in the means,
    # as steps a few per cent short hide in t_rel beside the heading's drift
    for key, vals in (("val_turn_gain", gain), ("val_rae_still", still), ("val_yaw_bias", yaw_bias),
                      ("val_step_gain", step)):
        m = M.mean_over_sequences(vals)
        res[key] = m if math.isfinite(m) else None
    # Model selection: the paper's metrics when the clips are long enough, per-frame errors otherwise
    # (t in m, r in deg; a 1 deg/frame rotation error weighs like 0.1 m of translation error).
    res["val_score"] = (res["val_t_rel"] + res["val_r_rel"] if t_rel
                        else res["val_rte"] + 0.1 * res["val_rae"])
    return res


_READBACK_EVERY = 10


def make_optimizer(cfg: TrainConfig, model: torch.nn.Module) -> torch.optim.Optimizer:
    if cfg.optimizer == "adam":
        # The fused CUDA Adam is one launch per step instead of a dozen foreach launches: the
        # training step at batch 8 is launch-bound on a GPU.
        fused = all(p.is_cuda for p in model.parameters())
        return torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=fused or None)
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=0.9, weight_decay=cfg.weight_decay)
    raise ValueError(f"optimizer: expected 'adam' or 'sgd', got {cfg.optimizer!r}")


def train(cfg: TrainConfig, resume: Optional[str] = None) -> Dict[str, Any]:
    """Run training; returns the history (this call's per-epoch rows), the log (every epoch's row, also
    those before a resume), the run directory and the model."""
    from tqdm import tqdm

    from fourdrvo.model.checkpoint import load_checkpoint
    from fourdrvo.model.net import build_model

    device_type = "cuda" if (cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())) else "cpu"
    info = init_distributed(device_type)
    device = resolve_device(cfg, info)
    if cfg.batch_size % info.world:
        raise ValueError(f"batch_size: {cfg.batch_size} is not divisible by the {info.world} processes")
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)
    mcfg = model_config(cfg)
    train_ds, val_ds = build_datasets(cfg, mcfg)
    model = build_model(mcfg, cfg.backend).to(device)
    start_epoch = 0
    state = None
    run_dir = cfg.out
    if cfg.init and resume:
        raise ValueError("init: give either init (fine-tune from weights) or --resume (continue a run), not both")
    if cfg.init:
        # Fine-tuning: the weights only; the config must match (load_checkpoint names the first
        # differing field) and optimizer, schedule and epochs start afresh.
        if not os.path.isfile(cfg.init):
            raise FileNotFoundError(f"init: {cfg.init} does not exist")
        load_checkpoint(cfg.init, model=model, device=device)
    if resume:
        stem = find_checkpoint(resume)
        load_checkpoint(stem + ".safetensors", model=model, device=device)
        state = load_training_state(stem)
        start_epoch = int(state["epoch"])
        if start_epoch >= cfg.epochs:
            raise ValueError(f"epochs: the resumed run is already at epoch {start_epoch} of {cfg.epochs}; "
                             f"nothing to train (--set epochs=N with N > {start_epoch} continues it)")
        run_dir = run_dir_of(stem)
        if cfg.out and os.path.abspath(cfg.out) != run_dir:
            raise ValueError(f"out: a resumed run continues in its own directory {run_dir}, not {cfg.out} "
                             "(copy the run there first to branch it)")
    if cfg.sync_bn and device.type == "cuda" and info.world > 1:
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    optimizer = make_optimizer(cfg, model)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        set_rng_state(state["rng"])
    net = model
    if info.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)
    rows: List[Dict[str, Any]] = []   # the log rows of epochs 1..current
    if info.main:
        os.makedirs(run_dir, exist_ok=True)
        # A resume ignores the stored out path and takes the directory it resumes (a copied run too).
        write_json(os.path.join(run_dir, "config.json"), cfg.to_dict())
        if resume:
            rows = reconcile(run_dir, start_epoch)
    bf16 = cfg.bf16 and device.type == "cuda"
    # The step per batch: eager, or replayed from a CUDA graph (captured_step).
    train_step = make_train_step(cfg.cuda_graph, net, model, optimizer, device, lambda b: to_device(b, device),
                                 grad_clip=cfg.grad_clip, bf16=bf16, distributed=info.world > 1)
    history: List[Dict[str, Any]] = []
    t_run = time.perf_counter()
    for epoch in range(start_epoch + 1, cfg.epochs + 1):
        t_epoch = time.perf_counter()
        net.train()
        loader = epoch_loader(train_ds, cfg, info, epoch, device)
        steps = len(loader) if not cfg.max_steps_per_epoch else min(len(loader), cfg.max_steps_per_epoch)
        lr = optimizer.param_groups[0]["lr"]
        bar = tqdm(total=steps, desc=f"epoch {epoch}/{cfg.epochs}", unit="batch", disable=not (cfg.progress and info.main),
                   dynamic_ncols=True)
        sums = {"loss": 0.0, "L_e": 0.0, "L_t": 0.0}
        pending: List[torch.Tensor] = []   # per-step [loss, L_e, L_t], read back in groups (one sync each)
        t0 = time.perf_counter()
        samples = 0
        graph_steps0 = train_step.graph_steps
        for step, batch in enumerate(loader):
            if step >= steps:
                break
            pending.append(train_step(batch))  # this step's [loss, L_e_final, L_t_final], on the device
            samples += cfg.batch_size
            if len(pending) == _READBACK_EVERY or step == steps - 1:
                # Reading the loss back every step would stall the launch queue of a GPU each step.
                vals = torch.stack(pending).cpu().numpy()
                pending.clear()
                for j, k in enumerate(("loss", "L_e", "L_t")):
                    sums[k] += float(vals[:, j].sum())
                if not np.isfinite(vals).all():
                    raise FloatingPointError(f"epoch {epoch}, step {step + 1}: the loss is not finite "
                                             f"({vals[-1].tolist()}); lower the learning rate or turn on grad_clip")
                bar.set_postfix(loss=f"{vals[-1, 0]:.4f}", L_t=f"{vals[-1, 2]:.4f}", lr=f"{lr:.2e}")
            bar.update(1)
        bar.close()
        scheduler.step()
        elapsed = time.perf_counter() - t0
        row: Dict[str, Any] = {"epoch": epoch, "lr": lr, "steps": steps, "time_s": round(elapsed, 3),
                               "samples_per_s": round(samples / max(elapsed, 1e-9), 3),
                               "graph_steps": train_step.graph_steps - graph_steps0}
        row.update({f"train_{k}": v / max(steps, 1) for k, v in sums.items()})
        if val_ds is not None and info.main and (epoch % cfg.val_every == 0 or epoch == cfg.epochs):
            row.update(validate(model, val_ds, device, cfg, bf16))
        if info.main:
            rows.append(row)
            save_epoch(run_dir, model, optimizer, scheduler, epoch, rows, cfg)
            history.append(row)
        if info.world > 1:
            dist.barrier()
        if cfg.time_limit_min > 0 and epoch < cfg.epochs:
            # Stop at an epoch boundary (so --resume stays exact) when one more epoch like the last
            # would overrun the budget.
            spent = time.perf_counter() - t_run
            if spent + (time.perf_counter() - t_epoch) > cfg.time_limit_min * 60:
                if info.main:
                    print(f"time limit: stopping after epoch {epoch} of {cfg.epochs} ({spent / 60:.1f} of "
                          f"{cfg.time_limit_min:g} min spent); continue with --resume {run_dir}", flush=True)
                break
    # log: every epoch row of the run (also those before a resume), on the main process only
    return {"history": history, "log": list(rows) if info.main else [], "run_dir": run_dir, "model": model}
