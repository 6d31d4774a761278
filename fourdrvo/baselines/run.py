"""Running a baseline over a sequence: :func:`run_baseline`, its :class:`BaselineRun`, and
:func:`runtime_summary`.

Each pair gets the previous estimate as a constant-velocity initial guess (identity for the first
pair; ``initial_guess="identity"`` gives every pair the identity, the protocol of scan-matching
results that assume no motion prior); every ``estimate`` call is timed with ``time.perf_counter``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Dict, Mapping, Optional, Sequence, Union

import numpy as np

from fourdrvo.baselines.common import DEFAULT_DT, Baseline, split_frame

__all__ = ["BaselineRun", "run_baseline", "runtime_summary"]


@dataclass
class BaselineRun:
    """Output of :func:`run_baseline` for one sequence: ``rel[n-1, 4, 4]`` (``T_{k<-k+1}``),
    ``runtime_s[n-1]`` (per pair, perf_counter seconds) and ``converged[n-1]``."""
    name: str
    rel: np.ndarray
    runtime_s: np.ndarray
    converged: np.ndarray
    settings: dict = field(default_factory=dict)


def run_baseline(baseline: Baseline, frames: Sequence[np.ndarray], dt: Union[float, Sequence[float]] = DEFAULT_DT,
                 progress: bool = False, desc: Optional[str] = None,
                 rig: Optional[Mapping[str, float]] = None,
                 initial_guess: str = "constant-velocity") -> BaselineRun:
    """Run ``baseline`` over consecutive pairs of ``frames`` (each ``[N_k, 5] = x, y, z, v_r, RCS``).

    The initial guess of pair k is the estimate of pair k-1 (constant velocity; identity for the
    first pair). ``dt`` is one interval (s) or ``n-1`` of them. ``rig`` holds the sequence's
    sensor-rig facts (e.g. ``{"lever_arm": 1.2}`` for ``doppler-ackermann``), handed to
    :meth:`Baseline.configure_rig` after ``reset``; None restores the baseline's own settings.
    ``initial_guess``: ``"constant-velocity"`` (the default, above) or ``"identity"`` (every pair).
    Raises ``ValueError`` for fewer than two frames or a malformed frame (the message names
    ``frames[i]``).
    """
    if initial_guess not in ("constant-velocity", "identity"):
        raise ValueError(f"initial_guess: expected 'constant-velocity' or 'identity', got {initial_guess!r}")
    n = len(frames)
    if n < 2:
        raise ValueError(f"frames: need at least 2 frames to estimate motion, got {n}")
    dts = np.full(n - 1, float(dt)) if np.isscalar(dt) else np.asarray(dt, np.float64)
    if dts.shape != (n - 1,) or not (np.isfinite(dts).all() and (dts > 0).all()):
        raise ValueError(f"dt: expected a positive scalar or {n - 1} positive intervals")
    parsed = [split_frame(f, f"frames[{i}]") for i, f in enumerate(frames)]
    baseline.reset()
    baseline.configure_rig(rig)
    rel = np.empty((n - 1, 4, 4))
    times = np.empty(n - 1)
    conv = np.ones(n - 1, bool)
    init = np.eye(4)
    pairs = range(n - 1)
    if progress:
        from tqdm import tqdm
        pairs = tqdm(pairs, desc=desc or baseline.name, unit="frame", leave=False)
    for k in pairs:
        (xa, va), (xb, vb) = parsed[k], parsed[k + 1]
        t0 = time.perf_counter()
        T = baseline.estimate(xa, xb, va, vb, float(dts[k]), init)
        times[k] = time.perf_counter() - t0
        rel[k] = T
        conv[k] = bool(getattr(baseline, "last_converged", True))
        init = T if initial_guess == "constant-velocity" else np.eye(4)
    return BaselineRun(baseline.name, rel, times, conv, baseline.settings())


def runtime_summary(runtime_s: np.ndarray) -> Dict[str, float]:
    """Mean / median / max per-frame runtime in milliseconds."""
    r = np.asarray(runtime_s, np.float64) * 1e3
    if r.size == 0:
        return {"mean_ms": float("nan"), "median_ms": float("nan"), "max_ms": float("nan")}
    return {"mean_ms": float(r.mean()), "median_ms": float(np.median(r)), "max_ms": float(r.max())}
