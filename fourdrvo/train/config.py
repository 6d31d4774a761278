"""The training configuration: :class:`TrainConfig` (every setting of ``fourdrvo train``), the
YAML / JSON config file and the ``--set key=value`` overrides (``--set model.fusion=none``).

Paper defaults (section IV-D): Adam, lr 1e-3 decayed x0.1 every 10 epochs, 40 epochs, batch 8,
N = 256.
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
import typing
from dataclasses import dataclass, field
from typing import Any, Dict, Sequence, Tuple


@dataclass
class TrainConfig:
    data: str = ""                      # VoD root (real or synthetic)
    out: str = "runs/train"
    train_split: str = "train"
    val_split: str = "val"
    val_data: str = ""                  # validation from this root's val_split (default: data's); e.g. long clips of their own seed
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
    aug_rot_deg: Tuple[float, float, float] = (0.5, 0.5, 3.0)  # roll, pitch, yaw of frame k+1 (fourdrvo.data.pairs)
    aug_trans: Tuple[float, float, float] = (0.0, 0.0, 0.0)    # m; non-zero contradicts the Doppler (fourdrvo.data.pairs)
    aug_still_m: float = 0.0            # m per frame: pairs moving less are not augmented (a standing car does not turn)
    aug_reverse: float = 0.0            # probability of a pair played backwards (v_r negated; fourdrvo.data.pairs)
    max_steps_per_epoch: int = 0        # 0 = full epoch (small values for smoke runs)
    max_val_pairs: int = 0              # 0 = all validation pairs
    time_limit_min: float = 0.0         # 0 = none; else stop at the last epoch boundary that fits
    init: str = ""                      # start from these weights (.safetensors; fresh optimizer / schedule)
    val_every: int = 1
    progress: bool = True
    cuda_graph: str = "auto"            # auto | on | off: the step replayed from a CUDA graph (captured_step)
    keep_states: int = 2                # optimizer/RNG state files kept for the last N epochs (0 = every epoch;
                                        # weights and sidecars stay for every epoch: fourdrvo.train.state)
    model: Dict[str, Any] = field(default_factory=dict)  # ModelConfig overrides

    def __post_init__(self) -> None:
        """ValueError naming the field for a number training cannot use (a config file or
        ``--set`` value): counts below their minimum, non-positive rates, non-finite values."""
        for name, lo in _INT_MIN.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"train config: {name} must be an integer >= {lo}, got {v!r}")
        for name, positive in _FLOAT_RANGE.items():
            v = getattr(self, name)
            ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and \
                (v > 0 if positive else v >= 0)
            if not ok:
                raise ValueError(f"train config: {name} must be a finite number {'> 0' if positive else '>= 0'}, "
                                 f"got {v!r}")

        v = self.aug_reverse
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
            raise ValueError(f"train config: aug_reverse must be a probability in [0, 1], got {v!r}")
        for name in ("aug_rot_deg", "aug_trans"):
            v = getattr(self, name)
            ok = isinstance(v, (list, tuple)) and len(v) == 3 and all(
                not isinstance(x, bool) and isinstance(x, (int, float)) and math.isfinite(x) and x >= 0 for x in v)
            if not ok:
                raise ValueError(f"train config: {name} must be 3 finite numbers >= 0 (x, y, z), got {v!r}")

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"train config: unknown field(s) {unknown}; known: {sorted(names)}")
        return cls(**d)


#: The values a run's config.json means by a field it lacks because the field came later: a run
#: started before aug_trans existed trained with a translation augmentation, and a resume that
#: silently switched it off would not continue that run exactly.
FIELDS_ADDED_LATER = {"aug_rot_deg": [0.5, 0.5, 3.0], "aug_trans": [0.5, 0.3, 0.1]}

#: TrainConfig's counts and their minimum; its rates (True: must be > 0, False: >= 0)
_INT_MIN = {"epochs": 1, "batch_size": 1, "lr_step": 1, "val_every": 1, "workers": 0, "seed": 0,
            "max_steps_per_epoch": 0, "max_val_pairs": 0, "keep_states": 0}
_FLOAT_RANGE = {"lr": False, "lr_gamma": True, "weight_decay": False, "grad_clip": False, "time_limit_min": False,
                "aug_still_m": False}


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


def settable_fields() -> Dict[str, Any]:
    """Every key ``--set`` accepts -> its type: the :class:`TrainConfig` fields and, as
    ``model.<name>``, the :class:`~fourdrvo.model.config.ModelConfig` fields (the dataclass
    annotations, resolved)."""
    from fourdrvo.model.config import ModelConfig

    keys = {k: v for k, v in typing.get_type_hints(TrainConfig).items() if k != "model"}
    keys.update({f"model.{k}": v for k, v in typing.get_type_hints(ModelConfig).items()})
    return keys


_TRUE = ("true", "yes", "on", "1")
_FALSE = ("false", "no", "off", "0")


def _scalar(text: str, tp: Any) -> Any:
    """``text`` as a value of the scalar type ``tp``; ValueError when it is not one."""
    t = text.strip()
    if tp is bool:
        if t.lower() in _TRUE + _FALSE:
            return t.lower() in _TRUE
        raise ValueError
    if tp is int:
        return int(t)  # "2.5", "1e3", "two" are refused
    if tp is float:
        v = float(t)
        if not math.isfinite(v):
            raise ValueError
        return v
    return text


_EXAMPLE = {bool: "true", int: 64, float: 0.5, str: "x"}


def _type_words(tp: Any) -> str:
    """What a value of ``tp`` is, for the error message: "an integer", "3 integers"..."""
    one = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        many = {bool: "booleans", int: "integers", float: "numbers", str: "strings"}[args[0]]
        count = "a list of" if args[-1] is Ellipsis else str(len(args))
        example = ",".join(str(_EXAMPLE[args[0]]) for _ in range(2 if args[-1] is Ellipsis else len(args)))
        return f"{count} {many} (e.g. {example})"
    return one[tp]


def parse_setting(key: str, text: str, tp: Any) -> Any:
    """The value of ``--set key=text`` for a field of type ``tp`` (int, float, bool, str, or a tuple
    of one of them, given as ``a,b,c`` or ``[a, b, c]``; tuples come back as lists, as in JSON).
    ValueError "--set key=text: key takes an integer" (etc.) when the text is not such a value."""
    try:
        if typing.get_origin(tp) is tuple:
            args = typing.get_args(tp)
            items = [x for x in text.strip().strip("[]()").split(",") if x.strip()]
            if args[-1] is not Ellipsis and len(items) != len(args):
                raise ValueError
            return [_scalar(x, args[0]) for x in items]
        return _scalar(text, tp)
    except ValueError:
        raise ValueError(f"--set {key}={text}: {key} takes {_type_words(tp)}") from None


def unknown_key_message(key: str, known: Sequence[str]) -> str:
    close = difflib.get_close_matches(key, known, n=3, cutoff=0.6)
    hint = f"closest: {', '.join(close)}" if close else \
        "the keys are the TrainConfig fields and model.<ModelConfig field> (fourdrvo.train.config.settable_fields)"
    return f"--set {key}: unknown key {key}; {hint}"


def apply_overrides(d: Dict[str, Any], overrides: Sequence[str]) -> Dict[str, Any]:
    """``["epochs=2", "model.fusion=none"]`` applied to a nested config dict (a copy).

    Each value is parsed as the type of its field (:func:`settable_fields`, :func:`parse_setting`);
    an unknown key is a ValueError naming it and the closest valid keys.
    """
    fields = settable_fields()
    out = json.loads(json.dumps(d))
    for item in overrides:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set: expected key=value, got {item!r}")
        if key not in fields:
            raise ValueError(unknown_key_message(key, list(fields)))
        parsed = parse_setting(key, value, fields[key])
        if key.startswith("model."):
            model = out.get("model")
            out["model"] = model = dict(model) if isinstance(model, dict) else {}
            model[key[len("model."):]] = parsed
        else:
            out[key] = parsed
    return out


def model_config(cfg: TrainConfig):
    """The ``ModelConfig`` of a training run: the defaults with ``cfg.model`` applied."""
    from fourdrvo.model.config import ModelConfig

    return ModelConfig.from_dict({**ModelConfig().to_dict(), **cfg.model})
