"""Training checkpoints: weights (``fourdrvo.model.checkpoint``) plus the optimizer, scheduler, RNG
and loop state, and the ``last.json`` / ``best.json`` pointers.

Files under ``<run>/checkpoints/``::

    epoch_NNN.{safetensors,json}   weights + config (fourdrvo.model.checkpoint)
    epoch_NNN.state.pt             optimizer, scheduler, RNG and loop state
                                   (plain tensors/containers: loaded with weights_only=True)
    last.json, best.json           pointers to the latest / best-on-validation epoch, replaced
                                   atomically after all files of an epoch exist, so an interrupted
                                   write never damages a previous checkpoint
"""
from __future__ import annotations

import json
import os
import random
from typing import Any, Dict, Optional

import numpy as np
import torch

from fourdrvo.io import atomic_write, atomic_write_json
from fourdrvo.train.config import TrainConfig

STATE_FORMAT = "fourdrvo-train-state-v1"


def _rng_state() -> Dict[str, Any]:
    py = random.getstate()
    npst = np.random.get_state()
    st = {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np.asarray(npst[1], dtype=np.int64)),
        "numpy_pos": int(npst[2]),
        "numpy_gauss": [int(npst[3]), float(npst[4])],
        "python": [py[0], list(py[1]), py[2]],
    }
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def set_rng_state(st: Dict[str, Any]) -> None:
    torch.set_rng_state(st["torch"])
    np.random.set_state(("MT19937", st["numpy_keys"].numpy().astype(np.uint32), st["numpy_pos"],
                         st["numpy_gauss"][0], st["numpy_gauss"][1]))
    v, internal, gauss = st["python"]
    random.setstate((v, tuple(internal), gauss))
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def write_json(path: str, obj: Any) -> None:
    """``obj`` as sorted, indented JSON at ``path``, atomically (config.json, the epoch pointers)."""
    atomic_write_json(path, obj, indent=2, sort_keys=True)


def save_training_checkpoint(run_dir: str, model, optimizer, scheduler, epoch: int, metrics: Dict[str, Any],
                             cfg: TrainConfig, best: Optional[Dict[str, Any]]) -> str:
    from fourdrvo.model.checkpoint import save_checkpoint

    ck = os.path.join(run_dir, "checkpoints")
    os.makedirs(ck, exist_ok=True)
    stem = os.path.join(ck, f"epoch_{epoch:03d}")
    save_checkpoint(model, stem + ".safetensors", extra={"epoch": epoch, "metrics": metrics,
                                                          "train_config": cfg.to_dict()})
    atomic_write(stem + ".state.pt", lambda tmp: torch.save({
        "format": STATE_FORMAT, "epoch": epoch, "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(), "rng": _rng_state(), "best": best or {}}, tmp))
    # The pointer moves only after every file of this epoch is complete.
    write_json(os.path.join(ck, "last.json"), {"epoch": epoch, "checkpoint": os.path.basename(stem)})
    return stem


def find_checkpoint(path: str) -> str:
    """A run directory, its checkpoints/ folder, ``last.json`` / ``best.json`` or a checkpoint stem/file
    -> the checkpoint stem (without extension)."""
    if os.path.isdir(path):
        ck = path if os.path.basename(path.rstrip("/")) == "checkpoints" else os.path.join(path, "checkpoints")
        path = os.path.join(ck, "last.json")
    if path.endswith(".json") and os.path.basename(path) in ("last.json", "best.json"):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"resume: {path} not found (no completed epoch in that run?)")
        with open(path) as f:
            return os.path.join(os.path.dirname(path), json.load(f)["checkpoint"])
    for suffix in (".safetensors", ".state.pt", ".json"):
        if path.endswith(suffix):
            return path[: -len(suffix)]
    return path




def load_training_state(stem: str) -> Dict[str, Any]:
    """The ``<stem>.state.pt`` written by :func:`save_training_checkpoint` (``weights_only=True``);
    FileNotFoundError / ValueError naming the file when it is missing or not ours."""
    path = stem + ".state.pt"
    if not os.path.isfile(path):
        raise FileNotFoundError(f"resume: {path} (optimizer/scheduler state) is missing")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if state.get("format") != STATE_FORMAT:
        raise ValueError(f"resume: {path} is not a {STATE_FORMAT} file")
    return state
