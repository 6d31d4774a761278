"""``autocast_off(t)``: a context that switches autocast off for ``t``'s device, and a no-op one when
autocast is not on (constructing ``torch.autocast`` costs ~10 us of Python per call, which shows in a
dispatch-bound eager forward). Shared by the reference ops and the model's ``full_precision``."""
from __future__ import annotations

import contextlib

import torch

_AUTOCAST_DEVICES = ("cuda", "cpu", "xpu", "mps", "hpu")


def autocast_off(t: torch.Tensor):
    kind = t.device.type
    if kind in _AUTOCAST_DEVICES and torch.is_autocast_enabled(kind):
        return torch.autocast(device_type=kind, enabled=False)
    return contextlib.nullcontext()
