"""The training configuration: :class:`TrainConfig` (every setting of ``fourdrvo train``), the
YAML / JSON config file and the ``--set key=value`` overrides (``--set model.fusion=none``).

Paper defaults (section IV-D): Adam, lr 1e-3 decayed x0.1 every 10 epochs, 40 epochs, batch 8,
N = 256.
"""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from typing import Any, Dict, Sequence


@dataclass
class TrainConfig:
    data: str = ""                      # VoD root (real or synthetic)
    out: str = "runs/train"
    train_split: str = "train"
    val_split: str = "val"
    epochs: int = 40
    batch_size: int = 8                 # global batch
    optimizer: str = "adam"             # adam (the paper) | sgd (momentum 0.9)
    lr: float = 1e-3
    lr_step: int = 10                   # epochs between decays
    lr_gamma: float = 0.1
    weight_decay: float = 0.0
    grad_clip: float = 0.0              # 0 = off
    workers: int = 2
    seed: int = 0
    device: str = "auto"                # auto | cpu | cuda
    backend: str = "custom"             # op backend: custom | reference
    bf16: bool = False                  # autocast to bfloat16 on CUDA
    sync_bn: bool = False
    augment: bool = True
    max_steps_per_epoch: int = 0        # 0 = full epoch (small values for smoke runs)
    max_val_pairs: int = 0              # 0 = all validation pairs
    time_limit_min: float = 0.0         # 0 = none; else stop at the last epoch boundary that fits
    init: str = ""                      # start from these weights (.safetensors; fresh optimizer / schedule)
    val_every: int = 1
    progress: bool = True
    model: Dict[str, Any] = field(default_factory=dict)  # ModelConfig overrides

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"train config: unknown field(s) {unknown}; known: {sorted(names)}")
        return cls(**d)


def load_config_file(path: str) -> Dict[str, Any]:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"config: {path} does not exist")
    with open(path) as f:
        text = f.read()
    if path.endswith((".yaml", ".yml")):
        import yaml

        d = yaml.safe_load(text) or {}
    else:
        try:
            d = json.loads(text)
        except ValueError as e:
            raise ValueError(f"config: {path} is not valid JSON ({e})") from None
    if not isinstance(d, dict):
        raise ValueError(f"config: {path} must hold a mapping, got {type(d).__name__}")
    return d


def _parse_value(text: str) -> Any:
    """``2`` -> int, ``5e-4`` -> float, ``true`` -> bool, ``[1, 2]`` -> list, else the string."""
    import yaml

    try:
        return json.loads(text)
    except ValueError:
        pass
    try:
        return float(text)  # YAML 1.1 reads "5e-4" as a string
    except ValueError:
        return yaml.safe_load(text)


def apply_overrides(d: Dict[str, Any], overrides: Sequence[str]) -> Dict[str, Any]:
    """``["epochs=2", "model.fusion=none"]`` applied to a nested dict (a copy)."""
    out = json.loads(json.dumps(d))
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set: expected key=value, got {item!r}")
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"--set {item!r}: {p!r} is not a section")
        node[parts[-1]] = _parse_value(value)
    return out


def model_config(cfg: TrainConfig):
    """The ``ModelConfig`` of a training run: the defaults with ``cfg.model`` applied."""
    from fourdrvo.model.config import ModelConfig

    return ModelConfig.from_dict({**ModelConfig().to_dict(), **cfg.model})
