"""What every baseline shares: the :class:`Baseline` interface and the input checks.

Conventions of ``Baseline.estimate`` (see the package docstring, :mod:`fourdrvo.baselines`):
``prev_points[N, >=3]`` / ``cur_points[M, >=3]`` radar-frame xyz (m), radial velocities ``v_r``
(m/s, positive when the target moves away), ``dt`` (s), ``init`` a 4x4 guess; the result is
``T_{k<-k+1}`` (frame k+1 into frame k), float64 4x4.
"""
from __future__ import annotations

import abc
from typing import Mapping, Optional, Tuple

import numpy as np

from fourdrvo.io import DEFAULT_DT
from fourdrvo.records import check_points  # noqa: F401  (re-exported: the baselines' input check)

__all__ = ["DEFAULT_DT", "Baseline", "check_init", "check_points", "check_vr", "split_frame"]


def check_vr(vr, n: int, name: str) -> np.ndarray:
    """``vr[n]`` radial velocities (m/s) -> float64; ValueError naming ``name`` if missing/malformed."""
    if vr is None:
        raise ValueError(f"{name}: the Doppler baseline needs radial velocities (got None)")
    v = np.asarray(vr, dtype=np.float64).reshape(-1)
    if v.shape[0] != n:
        raise ValueError(f"{name}: expected {n} radial velocities (one per point), got {v.shape[0]}")
    if not np.isfinite(v).all():
        raise ValueError(f"{name}: contains NaN/Inf")
    return v


def check_init(init) -> np.ndarray:
    """``init`` (None = identity) -> float64 4x4; ValueError naming ``init`` if malformed."""
    if init is None:
        return np.eye(4)
    T = np.asarray(init, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"init: expected a finite 4x4 pose, got shape {T.shape}")
    return T


def split_frame(frame, name: str) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """``frame[N, >=3]`` -> (xyz ``[N, 3]``, v_r ``[N]`` from column 3 if present)."""
    arr = np.asarray(frame, dtype=np.float64)
    xyz = check_points(arr, name)
    return xyz, (arr[:, 3].copy() if arr.shape[1] >= 4 else None)


class Baseline(abc.ABC):
    """Common interface; see the package docstring for the conventions of ``estimate``."""

    name: str = "baseline"
    needs_velocity: bool = False

    def reset(self) -> None:
        """Forget any state (call at the start of a sequence)."""

    def configure_rig(self, rig: Optional[Mapping[str, float]]) -> None:
        """Take the sensor-rig facts of the next sequence, e.g. ``{"lever_arm": 1.2}`` (m).

        Call after :meth:`reset` and before the first ``estimate`` of a sequence; ``None`` or ``{}``
        restores the constructor's settings. Methods that use no rig fact ignore it (the default).
        """

    @abc.abstractmethod
    def estimate(self, prev_points, cur_points, prev_vr=None, cur_vr=None, dt: float = DEFAULT_DT,
                 init=None) -> np.ndarray:
        """Return ``T_{k<-k+1}`` (4x4 float64) between frame k (``prev``) and k+1 (``cur``)."""

    def settings(self) -> dict:
        """The parameters used (for the results JSON): public attributes, minus per-call state."""
        out = {}
        for k, v in vars(self).items():
            if k.startswith("_") or k.startswith("last_"):
                continue
            out[k] = v.item() if isinstance(v, np.generic) else v
        return out
