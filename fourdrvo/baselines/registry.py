"""Baselines by name: :data:`BASELINES` (the default set of ``fourdrvo baselines``) and
:func:`make_baseline`.

Every name is built with its documented default settings, the same for every data set; keyword
options are for facts about the data (``vr_sign``, the ``lever_arm`` of ``doppler-ackermann``),
not for tuning a method to a data set.
"""
from __future__ import annotations

import inspect
from typing import Callable, Dict, Tuple

from fourdrvo.baselines.common import Baseline
from fourdrvo.baselines.doppler import DopplerBaseline
from fourdrvo.baselines.icp import SmallGicpBaseline
from fourdrvo.baselines.kiss import KissIcpBaseline

__all__ = ["BASELINES", "BASELINE_NAMES", "make_baseline"]

BASELINES = ("icp-po2po", "icp-po2pl", "gicp", "kiss-icp", "doppler")

# name -> (class, constructor arguments the name fixes)
_REGISTRY: Dict[str, Tuple[Callable[..., Baseline], dict]] = {
    "icp-po2po": (SmallGicpBaseline, {"registration_type": "ICP"}),
    "icp-po2pl": (SmallGicpBaseline, {"registration_type": "PLANE_ICP"}),
    "gicp": (SmallGicpBaseline, {"registration_type": "GICP"}),
    "kiss-icp": (KissIcpBaseline, {}),
    "doppler": (DopplerBaseline, {"rotation": "gicp"}),
    "doppler-ackermann": (DopplerBaseline, {"rotation": "ackermann"}),
}
BASELINE_NAMES = tuple(_REGISTRY)


def make_baseline(name: str, **options) -> Baseline:
    """Baseline by name: one of :data:`BASELINE_NAMES` with its default settings, except for the
    constructor arguments in ``options``, e.g. ``make_baseline("doppler-ackermann", lever_arm=1.2)``.

    Raises ``ValueError`` for an unknown name or an option the method does not take (or one its
    name fixes, such as ``registration_type`` of ``gicp``).
    """
    if name not in _REGISTRY:
        raise ValueError(f"name: unknown baseline {name!r}; choose from {list(BASELINE_NAMES)}")
    cls, fixed = _REGISTRY[name]
    params = inspect.signature(cls).parameters
    bad = sorted(k for k in options if k not in params or k in fixed)
    if bad:
        allowed = sorted(k for k in params if k not in fixed)
        raise ValueError(f"options: {name!r} takes no option {', '.join(map(repr, bad))}; it takes {allowed}")
    return cls(**fixed, **options)
