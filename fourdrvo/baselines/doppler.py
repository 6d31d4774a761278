"""Doppler baselines: the ego velocity from the radial velocities of static points, integrated over dt.

Translation: RANSAC on ``v_r = -(d_i . v)`` over the static points (threshold 0.25 m/s, 2-point
planar samples, 100 iterations; planar by default because a car's vertical speed is ~0 and radar
elevation is too coarse to observe it), and a constant body twist with velocity
``(v_k + v_{k+1}) / 2`` over ``dt``. **Doppler alone observes no rotation** (the radial component
of ``w x p`` vanishes for a rotation about the sensor), so the rotation comes from a GICP match of
the Doppler-static points (``rotation='gicp'``, ``doppler``) or from the Ackermann constraint
``w_z = v_y / lever_arm`` (``rotation='ackermann'``, ``doppler-ackermann``; valid for a sensor
mounted ``lever_arm`` metres ahead of the rear axle of a non-skidding car, facing forward).

Robustness (a fit that goes wrong once must not poison the following frames through the
constant-velocity guess):

* **Degenerate fits are rejected**: fewer than ``min_inliers`` static points, fewer than
  ``min_inlier_fraction`` of the usable points (a consensus that small is as likely one moving
  object as the static world), or an ill-conditioned inlier geometry (singular-value ratio of the
  direction matrix above ``max_condition``: all inliers inside a narrow cone, so the velocity
  across it is unobserved). If one of the two scans fails, the other's velocity is used; if both
  fail, the result is the constant-velocity guess ``init`` (its rotation bounded as below).
* **Standstill**: a fitted speed below ``standstill_speed`` returns the identity. At standstill
  Doppler observes nothing but ``v ~ 0``, and a car that does not move cannot turn.
* **Rotation bound**: the rotation of one frame is at most
  ``dt * min(max_rotation_rate, speed / min_turn_radius)``. At full lock a passenger car's rear
  axle centre moves on a circle of radius ~3.5 m (kerb-to-kerb turning circle ~10-11 m,
  wheelbase ~2.7 m), so its yaw rate is at most speed / 3.5 m; ``min_turn_radius`` = 3 m leaves a
  margin. The fitted speed is the sensor's, which is never below the rear axle's, so the bound
  holds for any lever arm. ``max_rotation_rate`` (60 deg/s) caps it above the largest measured
  rates: View-of-Delft's ground truth peaks at ~5 deg per 10-Hz frame (50 deg/s) and the
  synthetic generator's limit is 0.85 rad/s (48.7 deg/s); 30-40 deg/s, typical of urban turns,
  would clip real frames. A rotation estimate beyond the bound is rejected and replaced by the
  constant-velocity guess's rotation, scaled down to the bound if it exceeds it. This is what
  stops a GICP match that jumped to a 180-degree roll after a stop from being fed back as the
  next frame's guess.

Why the default thresholds: ``min_inliers`` = 10 is five times the 2-point minimal sample.
``max_condition`` = 10: inliers over +-60 deg of azimuth give ~1.5, and 10 is reached near
+-10 deg, where the lateral velocity is ten times less certain than the longitudinal one.
``standstill_speed`` = 0.1 m/s is 1 cm per 10-Hz frame, and about ten standard deviations of the
speed fitted from 200 points with 0.08 m/s Doppler noise (~0.01 m/s), so a moving car is not
taken for a standing one. ``min_lever_arm`` = 0.5 m: the yaw-rate error is the ``v_y`` error over
the lever arm, ~0.01 m/s / 0.5 m = 0.02 rad/s or 0.1 deg per frame, already as large as
View-of-Delft's median per-frame yaw (0.09 deg).

``last_status`` tells what happened in the last call: ``"ok"``, ``"standstill"``,
``"fallback-velocity"`` (no usable Doppler fit: the guess was returned), ``"fallback-rotation"``
(the rotation estimate was rejected) or ``"ackermann-unobservable"`` (lever arm below
``min_lever_arm``: the yaw rate ``v_y / lever_arm`` would be noise; the guess's rotation is used).
``last_converged`` is False for the fallbacks.

The lever arm of ``doppler-ackermann``: ``make_baseline("doppler-ackermann", lever_arm=1.2)``
fixes it for every sequence; :meth:`DopplerBaseline.configure_rig` (``{"lever_arm": m}``) sets it
for the next sequence (a per-clip rig file; ``run_baseline(..., rig=...)`` passes it). The default
3.5 m is View-of-Delft's: the radar sits in the front bumper of a Toyota Prius (2.7 m wheelbase,
~0.9 m front overhang).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Optional

import numpy as np

from fourdrvo.baselines.common import DEFAULT_DT, Baseline, check_init, check_points, check_vr
from fourdrvo.baselines.icp import SmallGicpBaseline
from fourdrvo.geometry import constant_twist_pose, rotation_angle, so3_exp, so3_log

__all__ = ["DopplerBaseline", "EgoVelocity", "bound_rotation", "fit_ego_velocity", "VOD_LEVER_ARM"]

VOD_LEVER_ARM = 3.5   # m, View-of-Delft radar ahead of the rear axle (see the module docstring)


@dataclass
class EgoVelocity:
    """Result of :func:`fit_ego_velocity`: sensor velocity ``v[3]`` (m/s, sensor frame), the
    static-point mask ``inliers[N]``, the RMS residual (m/s) over the inliers, the number of
    usable points (beyond ``min_range``) and the singular-value ratio of the inliers' direction
    matrix (``inf`` when rank-deficient; ~1.5 for points spread over +-60 deg of azimuth)."""
    v: np.ndarray
    inliers: np.ndarray
    rms: float
    n_usable: int = 0
    condition: float = float("inf")


def _condition(A: np.ndarray) -> float:
    if len(A) < A.shape[1]:
        return float("inf")
    s = np.linalg.svd(A, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def fit_ego_velocity(xyz, vr, threshold: float = 0.25, iterations: int = 100, planar: bool = True,
                     min_range: float = 0.5, seed: int = 0) -> EgoVelocity:
    """RANSAC fit of the sensor's own velocity from the radial velocities of static points.

    Model: a static point at unit direction ``d_i`` seen from a sensor moving with ``v`` has a
    relative velocity ``-v``, so ``v_r,i = -(d_i . v)``; a point straight ahead of a forward-moving
    sensor has ``v_r < 0`` (approaching). Moving objects and clutter are outliers.

    Args:
        xyz: ``[N, 3]`` radar-frame positions (m).
        vr: ``[N]`` radial velocities (m/s, positive away from the sensor).
        threshold: inlier residual (m/s).
        iterations: RANSAC samples (minimal sets of 2 points if ``planar`` else 3).
        planar: fit ``(v_x, v_y)`` only, ``v_z = 0``.
        min_range: points closer than this (m) are ignored (direction undefined).
        seed: RNG seed (results are deterministic).
    Returns:
        :class:`EgoVelocity`. Raises ``ValueError`` if fewer usable points than a minimal sample.
        Judging whether the fit is usable (inlier count, conditioning) is the caller's.
    """
    xyz = check_points(xyz, "xyz")
    vr = check_vr(vr, len(xyz), "vr")
    rng_ = np.linalg.norm(xyz, axis=1)
    usable = rng_ > min_range
    dims = 2 if planar else 3
    if usable.sum() < dims:
        raise ValueError(f"xyz: need at least {dims} points beyond {min_range} m for a Doppler fit, "
                         f"got {int(usable.sum())}")
    D = xyz / np.maximum(rng_, 1e-12)[:, None]
    A = -D[:, :dims]                      # v_r = A @ v
    idx = np.flatnonzero(usable)
    rng = np.random.default_rng(seed)
    best = np.zeros(len(xyz), bool)
    best_count = -1
    for _ in range(iterations):
        s = rng.choice(idx, size=dims, replace=False)
        As = A[s]
        if abs(np.linalg.det(As)) < 1e-3:   # near-parallel directions: velocity ill-determined
            continue
        v = np.linalg.solve(As, vr[s])
        inl = usable & (np.abs(A @ v - vr) < threshold)
        c = int(inl.sum())
        if c > best_count:
            best, best_count = inl, c
    if best_count < dims:
        best = usable
    v, *_ = np.linalg.lstsq(A[best], vr[best], rcond=None)
    # one re-selection with the refined model, as in LO-RANSAC
    inl = usable & (np.abs(A @ v - vr) < threshold)
    if inl.sum() >= dims:
        best = inl
        v, *_ = np.linalg.lstsq(A[best], vr[best], rcond=None)
    v3 = np.zeros(3)
    v3[:dims] = v
    rms = float(np.sqrt(np.mean((A[best] @ v - vr[best]) ** 2))) if best.any() else float("nan")
    return EgoVelocity(v3, best, rms, int(usable.sum()), _condition(A[best]))


def bound_rotation(R: np.ndarray, max_angle: float) -> np.ndarray:
    """``R[3, 3]`` if its angle is at most ``max_angle`` (rad), else the rotation about the same
    axis by ``max_angle`` (the identity for ``max_angle <= 0``). A rotation of ~pi, whose axis is
    ill-defined, becomes the identity."""
    ang = float(rotation_angle(R))
    if ang <= max_angle:
        return R
    if max_angle <= 0 or ang > math.pi - 1e-3:
        return np.eye(3)
    phi = so3_log(R)
    return so3_exp(phi * (max_angle / ang))


class DopplerBaseline(Baseline):
    """Ego velocity from a RANSAC fit of the Doppler velocities, integrated over ``dt``.

    Translation: constant body twist with velocity ``(v_k + v_{k+1}) / 2`` (each fitted in its own
    frame). Rotation (Doppler does not observe it): ``'gicp'`` registers the Doppler-static points
    of the two scans with small_gicp GICP seeded by ``init``'s rotation and the Doppler translation,
    and keeps the rotation only; ``'ackermann'`` uses ``w_z = v_y / lever_arm`` (roll = pitch = 0).
    The module docstring gives the rejection rules, the rotation bound and their reasons.

    Args:
        rotation: ``'gicp'`` or ``'ackermann'``.
        threshold, iterations, planar, seed: the RANSAC fit (:func:`fit_ego_velocity`).
        lever_arm: m, radar ahead of the rear axle (``'ackermann'``); >= 0.
        vr_sign: +1 if the data's ``v_r`` is positive for receding targets, -1 otherwise.
        gicp: the GICP used for ``'gicp'`` (default: the ``gicp`` baseline's settings).
        min_inliers, min_inlier_fraction, max_condition: a fit is degenerate below / above these.
        standstill_speed: m/s; below it the motion is the identity.
        max_rotation_rate: rad/s; min_turn_radius: m (rotation bound, see the module docstring).
        min_lever_arm: m; a shorter lever arm makes the Ackermann yaw unobservable.
    """

    name = "doppler"
    needs_velocity = True

    def __init__(self, rotation: str = "gicp", threshold: float = 0.25, iterations: int = 100,
                 planar: bool = True, lever_arm: float = VOD_LEVER_ARM, vr_sign: float = 1.0,
                 gicp: Optional[SmallGicpBaseline] = None, seed: int = 0, min_inliers: int = 10,
                 min_inlier_fraction: float = 0.2, max_condition: float = 10.0, standstill_speed: float = 0.1,
                 max_rotation_rate: float = math.radians(60.0), min_turn_radius: float = 3.0,
                 min_lever_arm: float = 0.5):
        if rotation not in ("gicp", "ackermann"):
            raise ValueError(f"rotation: expected 'gicp' or 'ackermann', got {rotation!r}")
        if vr_sign not in (1.0, -1.0, 1, -1):
            raise ValueError(f"vr_sign: expected +1 (positive = receding) or -1, got {vr_sign!r}")
        for arg, val, lo in (("min_inliers", min_inliers, 2), ("max_condition", max_condition, 1.0),
                             ("min_turn_radius", min_turn_radius, 1e-9), ("max_rotation_rate", max_rotation_rate, 0.0),
                             ("standstill_speed", standstill_speed, 0.0), ("min_lever_arm", min_lever_arm, 0.0)):
            if not (math.isfinite(val) and val >= lo):
                raise ValueError(f"{arg}: must be a finite number >= {lo}, got {val!r}")
        if not 0.0 <= min_inlier_fraction <= 1.0:
            raise ValueError(f"min_inlier_fraction: must be in [0, 1], got {min_inlier_fraction!r}")
        self.rotation = rotation
        self.threshold = float(threshold)
        self.iterations = int(iterations)
        self.planar = bool(planar)
        self.lever_arm = self._checked_lever_arm(lever_arm, "lever_arm")
        self.vr_sign = float(vr_sign)
        self.seed = int(seed)
        self.min_inliers = int(min_inliers)
        self.min_inlier_fraction = float(min_inlier_fraction)
        self.max_condition = float(max_condition)
        self.standstill_speed = float(standstill_speed)
        self.max_rotation_rate = float(max_rotation_rate)
        self.min_turn_radius = float(min_turn_radius)
        self.min_lever_arm = float(min_lever_arm)
        self._gicp = gicp or SmallGicpBaseline("GICP")
        self._lever_arm = self.lever_arm          # this sequence's (configure_rig), else the default
        self.name = "doppler" if rotation == "gicp" else "doppler-ackermann"
        self.last_converged = True
        self.last_status = "ok"
        self.last_velocity = np.zeros(3)

    @staticmethod
    def _checked_lever_arm(value, name: str) -> float:
        try:
            x = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{name}: expected a number of metres, got {value!r}") from None
        if not (math.isfinite(x) and x >= 0):
            raise ValueError(f"{name}: must be a finite distance >= 0 m, got {value!r}")
        return x

    @property
    def sequence_lever_arm(self) -> float:
        """The lever arm (m) used for the current sequence."""
        return self._lever_arm

    def configure_rig(self, rig: Optional[Mapping[str, float]]) -> None:
        """``rig["lever_arm"]`` (m, radar ahead of the rear axle) for the next sequence; ``None``,
        ``{}`` or a rig without the key restores the constructor's ``lever_arm``."""
        if rig is not None and not isinstance(rig, Mapping):
            raise ValueError(f"rig: expected a mapping such as {{'lever_arm': 1.2}}, got {type(rig).__name__}")
        value = (rig or {}).get("lever_arm")
        self._lever_arm = self.lever_arm if value is None else self._checked_lever_arm(value, "rig['lever_arm']")

    def settings(self) -> dict:
        s = super().settings()
        if self.rotation == "gicp":
            s["gicp"] = self._gicp.settings()
        return s

    def max_rotation(self, speed: float, dt: float) -> float:
        """Largest physical rotation (rad) over ``dt`` at sensor speed ``speed`` (m/s)."""
        return dt * min(self.max_rotation_rate, abs(speed) / self.min_turn_radius)

    def fit(self, xyz: np.ndarray, vr, name: str) -> Optional[EgoVelocity]:
        """The Doppler fit of one scan, or None if it is degenerate (see the module docstring)."""
        v = self.vr_sign * check_vr(vr, len(xyz), name)
        dims = 2 if self.planar else 3
        if len(xyz) < max(dims, self.min_inliers):
            return None
        try:
            ev = fit_ego_velocity(xyz, v, self.threshold, self.iterations, self.planar, seed=self.seed)
        except ValueError:          # fewer usable points than a minimal sample
            return None
        n_in = int(ev.inliers.sum())
        if (n_in < self.min_inliers or n_in < self.min_inlier_fraction * ev.n_usable
                or not ev.condition <= self.max_condition or not np.isfinite(ev.v).all()):
            return None
        return ev

    def _guess(self, T0: np.ndarray, dt: float) -> np.ndarray:
        """The constant-velocity guess with its rotation bounded by its own speed."""
        R = bound_rotation(T0[:3, :3], self.max_rotation(np.linalg.norm(T0[:3, 3]) / dt, dt))
        T = T0.copy()
        T[:3, :3] = R
        return T

    def estimate(self, prev_points, cur_points, prev_vr=None, cur_vr=None, dt: float = DEFAULT_DT,
                 init=None) -> np.ndarray:
        prev = check_points(prev_points, "prev_points")
        cur = check_points(cur_points, "cur_points")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: must be a positive number of seconds, got {dt!r}")
        T0 = check_init(init)
        ev_prev = self.fit(prev, prev_vr, "prev_vr")
        ev_cur = self.fit(cur, cur_vr, "cur_vr")
        good = [ev for ev in (ev_prev, ev_cur) if ev is not None]
        if not good:
            self.last_status, self.last_converged = "fallback-velocity", False
            T = self._guess(T0, dt)
            self.last_velocity = T[:3, 3] / dt
            return T
        v = np.mean([ev.v for ev in good], axis=0)
        self.last_velocity = v
        speed = float(np.linalg.norm(v))
        if speed < self.standstill_speed:
            self.last_status, self.last_converged = "standstill", True
            return np.eye(4)
        max_angle = self.max_rotation(speed, dt)
        R_guess = bound_rotation(T0[:3, :3], max_angle)
        self.last_status, self.last_converged = "ok", True
        if self.rotation == "ackermann":
            if self._lever_arm < self.min_lever_arm:
                self.last_status, self.last_converged = "ackermann-unobservable", False
                R = R_guess
            else:
                R = so3_exp(np.array([0.0, 0.0, v[1] / self._lever_arm * dt]))
        else:
            if ev_prev is None or ev_cur is None:     # no static-point mask for one of the scans
                self.last_status, self.last_converged = "fallback-rotation", False
                R = R_guess
            else:
                T_icp = self._gicp.estimate(prev[ev_prev.inliers], cur[ev_cur.inliers],
                                            init=constant_twist_pose(R_guess, v, dt))
                self.last_converged = self._gicp.last_converged
                R = T_icp[:3, :3]
        if self.last_status == "ok" and float(rotation_angle(R)) > max_angle:
            self.last_status, self.last_converged = "fallback-rotation", False
            R = R_guess
        return constant_twist_pose(R, v, dt)
