"""Training checkpoints: weights (``fourdrvo.model.checkpoint``) plus the optimizer, scheduler, RNG
and loop state, the ``last.json`` / ``best.json`` pointers and the epoch log.

Files of a run directory::

    log.jsonl, log.csv             one row per epoch (columns: LOG_COLUMNS, the same from epoch 1)
    checkpoints/
      epoch_NNN.{safetensors,json} weights + config; the sidecar's extra.metrics is the epoch's row
      epoch_NNN.state.pt           optimizer, scheduler, RNG and loop state
                                   (plain tensors/containers: loaded with weights_only=True)
      best.json, last.json         pointers to the best-on-validation / the latest epoch

The protocol of one epoch (:func:`save_epoch`), every file written by ``fourdrvo.io.atomic_write``
(temporary file, fsync, rename, directory fsync):

    1. the epoch's own files: weights, sidecar (with the row), state
    2. log.jsonl and log.csv, rewritten whole from the rows of epochs 1..N
    3. best.json (the lowest val_score among those rows)
    4. last.json, last: the epoch counts as done only once it moves
    5. the state files of epochs older than the last ``keep_states`` (TrainConfig; 0 keeps all)
       deleted: only a resume needs one, and only the latest; every epoch keeps its weights and
       sidecar, which model selection and evaluation read (a full-model state is twice its
       weights: 100 epochs of states would take 1.1 GB).

A crash before step 4 leaves last.json at the previous epoch with all of that epoch's files
intact (step 5 of the previous epoch kept its state: ``keep_states`` >= 1 keeps the latest); the
log and best.json may already name the new epoch. A crash in step 5 leaves an old state file
more, which the next epoch's step 5 deletes. :func:`reconcile` (run on every resume) therefore
rebuilds the log and best.json from the per-epoch rows up to the resumed epoch and deletes
temporary files, so every crash point resumes to a complete, right state (tested by
killing the process at each step: ``FOURDRVO_FAULT``, :func:`fourdrvo.io.fault_point`).
"""
from __future__ import annotations

import csv
import io
import json
import os
import pickle
import random
import re
from typing import Any, Dict, List, Optional

import numpy as np
import torch

from fourdrvo.io import atomic_write, atomic_write_json, atomic_write_text, fault_point, read_json, remove_temp_files
from fourdrvo.train.config import TrainConfig

STATE_FORMAT = "fourdrvo-train-state-v1"

# Every column a row can have; rows of epochs without validation leave the val_* cells empty.
LOG_COLUMNS = ("epoch", "lr", "steps", "time_s", "samples_per_s", "graph_steps", "train_loss", "train_L_e", "train_L_t",
               "val_L_e", "val_L_t", "val_rte", "val_rae", "val_t_rel", "val_r_rel", "val_turn_gain", "val_rae_still",
               "val_yaw_bias", "val_step_gain", "val_score")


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


def _check_rng_state(st: Any, path: str) -> None:
    """ValueError naming ``path`` unless ``st`` has the layout :func:`_rng_state` writes."""
    def bad(what: str) -> ValueError:
        return ValueError(f"resume: {path}: the RNG state is damaged ({what})")

    if not isinstance(st, dict):
        raise bad(f"a {type(st).__name__}, not a mapping")
    t = st.get("torch")
    if not isinstance(t, torch.Tensor) or t.dtype != torch.uint8 or t.dim() != 1:
        raise bad("'torch' is not a uint8 tensor")
    k = st.get("numpy_keys")
    if not isinstance(k, torch.Tensor) or k.shape != (624,):
        raise bad("'numpy_keys' is not a tensor of 624 keys")
    if not isinstance(st.get("numpy_pos"), int):
        raise bad("'numpy_pos' is not an integer")
    g = st.get("numpy_gauss")
    if not (isinstance(g, (list, tuple)) and len(g) == 2):
        raise bad("'numpy_gauss' is not a pair")
    py = st.get("python")
    if not (isinstance(py, (list, tuple)) and len(py) == 3 and isinstance(py[1], (list, tuple))):
        raise bad("'python' is not a (version, state, gauss) triple")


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


def _stem(run_dir: str, epoch: int) -> str:
    return os.path.join(run_dir, "checkpoints", f"epoch_{epoch:03d}")


def best_row(rows: List[Dict[str, Any]]) -> Optional[Dict[str, Any]]:
    """The row with the lowest ``val_score`` (the earliest of equal ones); None without validation."""
    scored = [r for r in rows if r.get("val_score") is not None]
    return min(scored, key=lambda r: r["val_score"]) if scored else None


def write_log(run_dir: str, rows: List[Dict[str, Any]]) -> None:
    """log.jsonl and log.csv of ``rows``, each replaced whole (atomically); ValueError for a row
    with a column outside :data:`LOG_COLUMNS`."""
    for r in rows:
        extra = sorted(set(r) - set(LOG_COLUMNS))
        if extra:
            raise ValueError(f"log row of epoch {r.get('epoch')}: column(s) {extra} are not in LOG_COLUMNS")
    atomic_write_text(os.path.join(run_dir, "log.jsonl"), "".join(json.dumps(r) + "\n" for r in rows))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(LOG_COLUMNS), restval="", lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(os.path.join(run_dir, "log.csv"), buf.getvalue())


def _write_best(run_dir: str, rows: List[Dict[str, Any]]) -> None:
    path = os.path.join(run_dir, "checkpoints", "best.json")
    best = best_row(rows)
    if best is None:
        if os.path.exists(path):
            os.remove(path)
        return
    e = int(best["epoch"])
    write_json(path, {"epoch": e, "checkpoint": os.path.basename(_stem(run_dir, e)), "val_score": best["val_score"]})


def save_epoch(run_dir: str, model, optimizer, scheduler, epoch: int, rows: List[Dict[str, Any]],
               cfg: TrainConfig) -> str:
    """Write epoch ``epoch`` (whose row is ``rows[-1]``; ``rows`` are the rows of epochs 1..epoch)
    in the order of the module docstring; returns the checkpoint stem. Fault steps
    (:func:`fourdrvo.io.fault_point`): ``epoch_NNN:files``, ``:log``, ``:best``, ``:last``, ``:pruned``
    after each step, and the ``write:<name>`` / ``replace:<name>`` steps of every file."""
    from fourdrvo.model.checkpoint import save_checkpoint

    row = rows[-1]
    if row.get("epoch") != epoch:
        raise ValueError(f"save_epoch: the last row is of epoch {row.get('epoch')}, not {epoch}")
    stem = _stem(run_dir, epoch)
    tag = os.path.basename(stem)
    best = best_row(rows)
    save_checkpoint(model, stem + ".safetensors", extra={"epoch": epoch, "metrics": row,
                                                          "train_config": cfg.to_dict()})
    atomic_write(stem + ".state.pt", lambda tmp: torch.save({
        "format": STATE_FORMAT, "epoch": epoch, "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(), "rng": _rng_state(),
        "best": {"epoch": best["epoch"], "val_score": best["val_score"]} if best else {}}, tmp))
    fault_point(f"{tag}:files")
    write_log(run_dir, rows)
    fault_point(f"{tag}:log")
    _write_best(run_dir, rows)
    fault_point(f"{tag}:best")
    write_json(os.path.join(run_dir, "checkpoints", "last.json"), {"epoch": epoch,
                                                                    "checkpoint": os.path.basename(stem)})
    fault_point(f"{tag}:last")
    prune_states(run_dir, epoch, cfg.keep_states)
    fault_point(f"{tag}:pruned")
    return stem


_STATE_FILE = re.compile(r"^epoch_(\d+)\.state\.pt$")


def prune_states(run_dir: str, epoch: int, keep: int) -> None:
    """Delete ``epoch_NNN.state.pt`` of every epoch NNN <= ``epoch - keep`` (``keep`` 0: none).
    The weights and sidecars stay."""
    if keep <= 0:
        return
    ck = os.path.join(run_dir, "checkpoints")
    for name in os.listdir(ck):
        m = _STATE_FILE.match(name)
        if m and int(m.group(1)) <= epoch - keep:
            os.remove(os.path.join(ck, name))


def _logged_rows(run_dir: str) -> Dict[int, Dict[str, Any]]:
    p = os.path.join(run_dir, "log.jsonl")
    rows: Dict[int, Dict[str, Any]] = {}
    if not os.path.isfile(p):
        return rows
    with open(p, encoding="utf-8") as f:
        for line in f:
            try:
                r = json.loads(line)
            except ValueError:
                continue  # a row cut by a crash of an older version; the sidecars are the record
            if isinstance(r, dict) and isinstance(r.get("epoch"), int):
                rows[r["epoch"]] = r
    return rows


def reconcile(run_dir: str, epoch: int) -> List[Dict[str, Any]]:
    """Bring a run directory to the complete state of epoch ``epoch`` (the one resumed from):
    temporary files deleted, the log rebuilt from the rows of epochs 1..epoch (each epoch's
    sidecar; the old log for an epoch whose sidecar was pruned) and best.json recomputed from them.
    Returns those rows; ValueError naming the epoch when neither has its row."""
    for d in (run_dir, os.path.join(run_dir, "checkpoints")):
        remove_temp_files(d)
    logged = _logged_rows(run_dir)
    rows = []
    for e in range(1, epoch + 1):
        side = _stem(run_dir, e) + ".json"
        row = None
        if os.path.isfile(side):
            meta = read_json(side, "checkpoint sidecar")
            row = (meta.get("extra") or {}).get("metrics") if isinstance(meta, dict) else None
        if row is None:
            row = logged.get(e)
        if row is None:
            raise ValueError(f"resume: no record of epoch {e} in {run_dir} (neither {side} nor a log.jsonl row)")
        rows.append(row)
    write_log(run_dir, rows)
    _write_best(run_dir, rows)
    return rows


def find_checkpoint(path: str) -> str:
    """A run directory, its checkpoints/ folder, ``last.json`` / ``best.json`` or a checkpoint stem/file
    -> the checkpoint stem (without extension). A pointer must name a checkpoint of its own folder;
    FileNotFoundError / ValueError naming the pointer otherwise."""
    path = os.fspath(path)
    if os.path.isdir(path):
        ck = path if os.path.basename(path.rstrip("/")) == "checkpoints" else os.path.join(path, "checkpoints")
        path = os.path.join(ck, "last.json")
    if path.endswith(".json") and os.path.basename(path) in ("last.json", "best.json"):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path} not found (no completed epoch in that run?)")
        from fourdrvo.model.checkpoint import resolve_pointer

        weights = resolve_pointer(path)
        if not os.path.isfile(weights):
            raise FileNotFoundError(f"{path} points at {weights}, which does not exist")
        return weights[: -len(".safetensors")]
    for suffix in (".safetensors", ".state.pt", ".json"):
        if path.endswith(suffix):
            return path[: -len(suffix)]
    return path


def run_dir_of(stem: str) -> str:
    """The run directory of a checkpoint stem ``<run>/checkpoints/epoch_NNN``."""
    return os.path.dirname(os.path.dirname(os.path.abspath(stem)))


def load_training_state(stem: str) -> Dict[str, Any]:
    """The ``<stem>.state.pt`` written by :func:`save_epoch`, always with ``weights_only=True`` (a
    pickle never runs); FileNotFoundError / ValueError naming the file when it is missing, empty,
    truncated, not loadable without running code, not ours or its RNG state is damaged."""
    path = stem + ".state.pt"
    if not os.path.isfile(path):
        raise FileNotFoundError(f"resume: {path} (optimizer/scheduler state) is missing; a run keeps it for "
                                "its last keep_states epochs (2 unless set): resume from the run folder or "
                                "its last.json, or start from these weights with init")
    if os.path.getsize(path) == 0:
        raise ValueError(f"resume: {path} is empty")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if "weights_only" in str(e):
            raise ValueError(f"resume: {path} is refused: it holds objects that only a full pickle load could "
                             "build (never done here); not a training state written by fourdrvo") from None
        raise ValueError(f"resume: {path} is not a readable training state (damaged: "
                         f"{str(e).strip().splitlines()[0] if str(e).strip() else 'unpickling failed'})") from None
    except (RuntimeError, EOFError, ValueError, OSError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"resume: {path} is not a readable training state (truncated or damaged: {first})") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise ValueError(f"resume: {path} is not a {STATE_FORMAT} file")
    for key in ("epoch", "optimizer", "scheduler", "rng"):
        if key not in state:
            raise ValueError(f"resume: {path} lacks the key {key!r}")
    if not isinstance(state["epoch"], int):
        raise ValueError(f"resume: {path}: 'epoch' is not an integer")
    _check_rng_state(state["rng"], path)
    return state
