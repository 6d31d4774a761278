"""Scan-to-local-map refinement of given relative poses (e.g. the network's): :class:`MapRefiner`.

The hybrid of a learned front-end and a classical back-end: each pair's initial guess
``T_{k<-k+1}`` (from 4DRVO-Net or any other predictor) seeds KISS-ICP's scan-to-local-map
registration, so the result keeps the guess's robustness where the map is ambiguous and gains the
map's low drift where it is not. The registration is the ``kiss-icp`` baseline itself
(:class:`~fourdrvo.baselines.kiss.KissIcpBaseline`, same settings): its ``estimate`` takes the
``init`` as KISS-ICP's own prediction (``last_delta``), and KISS-ICP then aligns the new scan to
its voxel map of the scans registered before (points within ``max_range``, ``voxel_size`` 0.5 m,
adaptive correspondence threshold).

Use::

    rel = refine_sequence(frames, initial_rel_poses)            # [n-1, 4, 4], T_{k<-k+1}

or, one pair at a time in sequence order (what an evaluation loop does)::

    refiner = MapRefiner(); refiner.reset()
    T_k = refiner.refine(frames[k], frames[k + 1], network_T_k)

:class:`MapRefinedPredictor` wraps any ``predict(seq, k, init) -> PairPrediction`` predictor of the
evaluation pipeline (``fourdrvo eval``) so that its pose is refined before it is returned.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Optional, Sequence

import numpy as np

from fourdrvo.baselines.common import DEFAULT_DT, check_init, check_points, split_frame
from fourdrvo.baselines.doppler import fit_ego_velocity
from fourdrvo.baselines.kiss import KissIcpBaseline
from fourdrvo.geometry import orthonormalize

__all__ = ["MapRefinedPredictor", "MapRefiner", "refine_sequence"]


class MapRefiner:
    """Refines per-pair initial guesses by KISS-ICP scan-to-local-map registration.

    Stateful like KISS-ICP: call :meth:`reset` at the start of a sequence, then :meth:`refine` for
    pairs (0, 1), (1, 2), ... in order; the first call starts the map with ``prev_points``.

    A zero-velocity update: where the car stands, the pose is the identity, with no registration
    (the scan still goes into the map, at that pose: the map gains the detections a standing radar
    draws anew). Two scans of a standing radar are two draws of different detections, so a
    scan-to-map registration there only fits that noise (the tables' "RAE standing" column: every
    scan matcher turns there; the Doppler fit, which sees no motion, does not). A car does not turn
    in place. The radar says itself whether it stands: where both scans carry v_r (a 4th column)
    and have a usable Doppler fit (:func:`~fourdrvo.baselines.doppler.fit_ego_velocity`, at least
    ``min_inliers`` static points), the car stands when both fits move less than ``still_m`` per
    frame, or when the guess does and both fits less than twice that (braking to a stop and
    starting, where a registration turns as much as at a standstill, and a network underestimates
    the motion). The guess alone never holds a pair the radar sees moving faster. Without v_r, or
    without a usable fit, the guess's translation decides.

    Args:
        kiss: the registration (default: the ``kiss-icp`` baseline with its default settings).
        still_m: the zero-velocity threshold (m per frame; default 0.03 m, i.e. 0.3 m/s at 10 Hz);
            0 turns the update off.
        dt: the frame interval (s) that turns a Doppler velocity into a motion per frame.
        min_inliers: the fewest static points of a Doppler fit that may decide.
    """

    def __init__(self, kiss: Optional[KissIcpBaseline] = None, still_m: float = 0.03, dt: float = DEFAULT_DT,
                 min_inliers: int = 10):
        self.kiss = kiss if kiss is not None else KissIcpBaseline()
        if not (math.isfinite(still_m) and still_m >= 0):
            raise ValueError(f"still_m: expected a finite number >= 0 (m per frame), got {still_m!r}")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: expected a finite number > 0 (s), got {dt!r}")
        if isinstance(min_inliers, bool) or not isinstance(min_inliers, int) or min_inliers < 2:
            raise ValueError(f"min_inliers: expected an integer >= 2, got {min_inliers!r}")
        self.still_m, self.dt, self.min_inliers = float(still_m), float(dt), min_inliers
        self.last_converged = True
        self.last_held = False
        self._last_scan = None             # (xyz, vr, Doppler motion) of the last scan fitted

    def _doppler_motion(self, xyz: np.ndarray, vr: Optional[np.ndarray]) -> Optional[float]:
        """The scan's Doppler fit as a motion per frame (m); None without v_r or without a usable
        fit. Pairs come in order, so a scan is fitted once: as the second scan of one pair, and
        the first of the next reuses that fit when its points are the same (compared by value:
        a caller may refill one buffer)."""
        if vr is None:
            return None
        last = self._last_scan
        if last is not None and np.array_equal(last[0], xyz) and np.array_equal(last[1], vr):
            return last[2]
        motion = None
        if np.isfinite(vr).all():
            try:
                fit = fit_ego_velocity(xyz, vr)
                if int(fit.inliers.sum()) >= self.min_inliers:
                    motion = float(np.linalg.norm(fit.v) * self.dt)
            except ValueError:             # too few points for a fit
                pass
        self._last_scan = (xyz.copy(), vr.copy(), motion)
        return motion

    def _stands(self, prev, cur, guess: np.ndarray) -> bool:
        """The zero-velocity test of one pair (see the class); ``prev`` / ``cur`` are ``(xyz, vr)``."""
        if self.still_m == 0:
            return False
        moves = [self._doppler_motion(*prev), self._doppler_motion(*cur)]
        slow_guess = bool(np.linalg.norm(guess[:3, 3]) < self.still_m)
        if None in moves:
            return slow_guess
        fastest = max(moves)
        return fastest < self.still_m or (slow_guess and fastest < 2 * self.still_m)

    def stands(self, prev_points, cur_points, guess) -> bool:
        """Whether the pair (``prev_points``, ``cur_points``, ``[N, >=3]``, v_r in column 3 where
        present) with the guess ``guess[4, 4]`` is taken to stand (see the class)."""
        return self._stands(split_frame(prev_points, "prev_points"), split_frame(cur_points, "cur_points"),
                            check_init(guess))

    def reset(self) -> None:
        """Forget the map (start of a sequence)."""
        self.kiss.reset()
        self._last_scan = None

    def settings(self) -> dict:
        return {"registration": "kiss-icp scan-to-local-map", "kiss": self.kiss.settings(),
                "zero_velocity_below_m": self.still_m, "zero_velocity_test": "doppler of both scans < still_m, or guess < still_m and doppler < 2 still_m; "
                                      "without doppler the guess",
                "dt_s": self.dt, "doppler_min_inliers": self.min_inliers}

    def refine(self, prev_points, cur_points, initial) -> np.ndarray:
        """Refined ``T_{k<-k+1}`` (float64 4x4) of frames k (``prev_points``) and k+1
        (``cur_points``, ``[N, >=3]``; v_r in column 3, where present, for the zero-velocity test,
        further columns ignored) from the guess ``initial[4, 4]`` (its rotation is orthonormalised
        first: network poses are float32). ValueError naming the argument for malformed input.
        Where the registration gives a non-finite pose, the guess is returned and
        :attr:`last_converged` is False; where the car stands (:meth:`stands`), the identity is,
        and :attr:`last_held` is True."""
        if initial is None:
            raise ValueError("initial: expected a finite 4x4 pose, got None")
        T0 = check_init(initial).copy()
        T0[:3, :3] = orthonormalize(T0[:3, :3])
        (prev, prev_vr), (cur, cur_vr) = split_frame(prev_points, "prev_points"), split_frame(cur_points, "cur_points")
        self.last_held = self._stands((prev, prev_vr), (cur, cur_vr), T0)
        if self.last_held:
            self.kiss.hold(prev, cur, np.eye(4))
            self.last_converged = True
            return np.eye(4)
        T = self.kiss.estimate(prev, cur, init=T0)
        self.last_converged = self.kiss.last_converged
        return T


def refine_sequence(frames: Sequence[np.ndarray], initial_rel_poses, refiner: Optional[MapRefiner] = None) -> np.ndarray:
    """Refine the relative poses of one sequence by scan-to-local-map registration.

    Args:
        frames: ``n`` radar scans ``[N_k, >=3]`` (x, y, z in the radar frame, m; v_r in column 3,
            where present, decides the zero-velocity update).
        initial_rel_poses: ``[n-1, 4, 4]`` initial ``T_{k<-k+1}`` (e.g. the network's poses).
        refiner: a :class:`MapRefiner` (default: a new one with the ``kiss-icp`` settings); it is
            reset first.
    Returns:
        float64 ``[n-1, 4, 4]`` refined ``T_{k<-k+1}``.
    Raises:
        ValueError naming ``frames[i]`` / ``initial_rel_poses`` for malformed input.
    """
    n = len(frames)
    if n < 2:
        raise ValueError(f"frames: need at least 2 frames to refine motion, got {n}")
    init = np.asarray(initial_rel_poses, dtype=np.float64)
    if init.shape != (n - 1, 4, 4):
        raise ValueError(f"initial_rel_poses: expected shape ({n - 1}, 4, 4) for {n} frames, got {init.shape}")
    if not np.isfinite(init).all():
        raise ValueError("initial_rel_poses: contains NaN/Inf")
    scans = [np.asarray(f, dtype=np.float64) for f in frames]
    for i, f in enumerate(scans):
        check_points(f, f"frames[{i}]")
    refiner = refiner if refiner is not None else MapRefiner()
    refiner.reset()
    return np.stack([refiner.refine(scans[k], scans[k + 1], init[k]) for k in range(n - 1)])


class MapRefinedPredictor:
    """A predictor of the evaluation pipeline whose poses are refined by a :class:`MapRefiner`.

    ``predict(seq, k, init)`` calls the wrapped predictor, then refines its ``T`` against the map
    built from ``seq.frames[0..k]``; the other fields of its prediction (confidences, points) are
    kept. Pairs must come in order within a sequence, as the pipeline runs them. ``name`` is the
    wrapped predictor's plus ``"+map"``.
    """

    def __init__(self, predictor: Any, refiner: Optional[MapRefiner] = None):
        self.predictor = predictor
        self.refiner = refiner if refiner is not None else MapRefiner()
        self.name = f"{predictor.name}+map"

    def reset(self) -> None:
        self.predictor.reset()
        self.refiner.reset()

    def predict(self, seq: Any, k: int, init: np.ndarray):
        pred = self.predictor.predict(seq, k, init)
        T = self.refiner.refine(seq.frames[k], seq.frames[k + 1], pred.T)
        return dataclasses.replace(pred, T=T)

    def settings(self) -> dict:
        inner = getattr(self.predictor, "settings", None)
        return {"predictor": inner() if callable(inner) else {}, "refine": self.refiner.settings()}
