"""Checkpoints: safetensors weights + a JSON sidecar that carries the ``ModelConfig``.

``save_checkpoint(model, "run/best.safetensors", extra={"epoch": 3})`` writes
``run/best.safetensors`` (weights; the config JSON is also in its metadata) and ``run/best.json``
(``{"format", "version", "config", "extra", "weights_sha256", "torch"}``). Each file is written
atomically (``fourdrvo.io.atomic_write``), so a crash never leaves a half-written file; the sidecar records the SHA-256 of the weights, so a weights file and
a sidecar from different saves are detected at load time.

``load_checkpoint`` rebuilds the model from the sidecar's config, or checks a given model against
it and refuses a checkpoint of another configuration with a ``CheckpointMismatchError`` naming the
mismatching config field or parameter.
"""
from __future__ import annotations

import json
import os
from typing import Any, Dict, Optional, Tuple, Union

import torch
from safetensors.torch import load_file, save_file

from ..io import atomic_write, atomic_write_json, read_json, sha256_file
from .backend import OpBackend
from .config import ModelConfig
from .fold import is_folded

FORMAT = "fourdrvo-4drvo-net"
VERSION = 1


class CheckpointMismatchError(ValueError):
    """The checkpoint holds a network of another configuration than the one asked for."""


def resolve_pointer(path: str) -> str:
    """A ``last.json`` / ``best.json`` pointer of a training run (``{"checkpoint": "epoch_NNN"}``)
    -> the weights it names, next to it; any other path unchanged. ValueError naming the pointer
    when it is not JSON, lacks the key or names a file outside its folder."""
    path = os.fspath(path)
    if os.path.basename(path) not in ("last.json", "best.json") or not os.path.isfile(path):
        return path
    ptr = read_json(path, "checkpoint pointer")
    name = ptr.get("checkpoint") if isinstance(ptr, dict) else None
    if not isinstance(name, str) or not name:
        raise ValueError(f"{path}: the pointer has no 'checkpoint' key (expected "
                         '{"epoch": N, "checkpoint": "epoch_NNN"})')
    if os.path.basename(name) != name or name in (".", ".."):
        raise ValueError(f"{path}: 'checkpoint' is {name!r}, which is not a checkpoint of the run's "
                         "checkpoints/ folder (a pointer names a file next to it)")
    return os.path.join(os.path.dirname(path), name + ".safetensors")


def _paths(path: str) -> Tuple[str, str]:
    path = resolve_pointer(os.fspath(path))
    stem = path
    for suffix in (".safetensors", ".json"):
        if path.endswith(suffix):
            stem = path[:-len(suffix)]
            break
    return stem + ".safetensors", stem + ".json"


def save_checkpoint(model: torch.nn.Module, path: str, extra: Optional[Dict[str, Any]] = None) -> Tuple[str, str]:
    """Write weights and config of ``model`` (a ``FourDRVONet``); returns (weights_path, sidecar_path)."""
    if is_folded(model):
        raise ValueError("save_checkpoint: this model has its BatchNorms folded (an inference copy with "
                         "another state_dict layout); save the original, unfolded model")
    weights_path, meta_path = _paths(path)
    cfg_json = json.dumps(model.cfg.to_dict(), sort_keys=True)
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    # Weights first, then the sidecar with their hash: a crash between the two leaves a pair whose
    # hashes disagree, which load_checkpoint refuses.
    atomic_write(weights_path, lambda tmp: save_file(state, tmp, metadata={"format": FORMAT, "config": cfg_json}))
    meta = {"format": FORMAT, "version": VERSION, "config": model.cfg.to_dict(), "extra": extra or {},
            "weights_sha256": sha256_file(weights_path), "torch": torch.__version__}
    atomic_write_json(meta_path, meta, indent=2, sort_keys=True)
    return weights_path, meta_path


def read_checkpoint_meta(path: str) -> Dict[str, Any]:
    """The sidecar of a checkpoint (config, extra, hash); raises if it is not ours."""
    _, meta_path = _paths(path)
    if not os.path.exists(meta_path):
        raise FileNotFoundError(f"checkpoint sidecar {meta_path} not found (expected next to the weights)")
    meta = read_json(meta_path, "checkpoint sidecar")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise CheckpointMismatchError(f"{meta_path}: format {got!r}, expected {FORMAT!r}")
    for key in ("config", "weights_sha256"):
        if key not in meta:
            raise ValueError(f"checkpoint sidecar {meta_path} lacks the key {key!r} (damaged or hand-edited)")
    return meta


def load_checkpoint(path: str, model: Optional[torch.nn.Module] = None, device: Union[str, torch.device] = "cpu",
                    backend: Union[str, OpBackend] = "custom") -> Tuple[torch.nn.Module, Dict[str, Any]]:
    """Load a checkpoint into ``model`` (checked against its config) or into a new ``FourDRVONet``.

    Returns ``(model, meta)`` with ``meta["extra"]`` as saved. Raises ``CheckpointMismatchError``
    naming the first differing config field, or the missing / unexpected / wrongly shaped
    parameter, and ``ValueError`` when the weights do not belong to the sidecar (hash mismatch).
    """
    from .net import FourDRVONet

    weights_path, meta_path = _paths(path)
    meta = read_checkpoint_meta(path)
    if not os.path.isfile(weights_path):
        raise FileNotFoundError(f"checkpoint weights {weights_path} not found (next to {meta_path})")
    if sha256_file(weights_path) != meta["weights_sha256"]:
        raise ValueError(f"{weights_path} does not match its sidecar {meta_path} (SHA-256 differs): "
                         "the two files come from different saves")
    ckpt_cfg = ModelConfig.from_dict(meta["config"])
    if model is None:
        model = FourDRVONet(ckpt_cfg, backend)
    else:
        diff = model.cfg.diff(ckpt_cfg)
        if diff:
            name, (mine, theirs) = next(iter(diff.items()))
            raise CheckpointMismatchError(
                f"checkpoint {weights_path} was saved from another config: field {name!r} is {theirs!r} in the "
                f"checkpoint but {mine!r} in the model" + (f" (and {len(diff) - 1} more field(s): "
                                                            f"{sorted(diff)[:8]})" if len(diff) > 1 else ""))
    try:
        state = load_file(weights_path, device="cpu")
    except Exception as e:  # safetensors raises its own SafetensorError (no OSError / ValueError)
        raise ValueError(f"{weights_path}: not a readable safetensors file ({e})") from None
    own = model.state_dict()
    for k, v in own.items():
        if k not in state:
            raise CheckpointMismatchError(f"checkpoint {weights_path} lacks parameter/buffer {k!r}")
        if tuple(state[k].shape) != tuple(v.shape):
            raise CheckpointMismatchError(f"parameter {k!r}: shape {tuple(state[k].shape)} in the checkpoint, "
                                          f"{tuple(v.shape)} in the model")
    extra_keys = sorted(set(state) - set(own))
    if extra_keys:
        raise CheckpointMismatchError(f"checkpoint {weights_path} has unexpected parameter(s) {extra_keys[:5]}")
    model.load_state_dict(state, strict=True)
    return model.to(device), meta


__all__ = ["save_checkpoint", "load_checkpoint", "read_checkpoint_meta", "resolve_pointer", "CheckpointMismatchError"]
