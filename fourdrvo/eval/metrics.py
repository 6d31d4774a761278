"""Odometry error metrics (pure numpy): the paper's relative errors, KITTI 100-800 m, per frame.

The paper's metric (DESIGN.md section 6; notes/model-and-data.md section 3) is the KITTI devkit
procedure (``evaluate_odometry.cpp``) with shorter segments:

* ``dist[i]`` = cumulative ground-truth path length up to frame ``i``;
* for every start frame ``f = 0, step, 2*step, ...`` and every length ``L``: the segment ends at the
  first frame ``l`` with ``dist[l] > dist[f] + L`` (strict); if no frame gets that far the segment is
  skipped;
* error pose ``E = inv(inv(P_f) P_l) @ (inv(G_f) G_l)`` (P predicted, G ground truth);
  ``t_err = ||t(E)|| / L`` (m/m, divided by the *nominal* L) and ``r_err = angle(R(E)) / L``;
* per sequence: the mean over all of its segments; a table "Mean" is the plain mean of the
  per-sequence values.

Units returned everywhere: ``t_rel`` as a **fraction** (m/m; multiply by 100 for KITTI's %),
``r_rel`` in **deg/m**. Paper lengths are 20, 40, ..., 160 m with a start every 10 frames; the
standard KITTI numbers use 100, ..., 800 m.

Rotations of both trajectories are orthonormalised before use: with non-orthonormal matrices the
devkit's ``acos(clip(0.5 (tr R - 1)))`` silently clamps small angles to 0 and hides rotation error.
The angle itself is computed with ``atan2(sin, cos)`` (:func:`fourdrvo.geometry.rotation_angle`),
which equals the devkit's ``acos`` on SO(3) and is accurate near 0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from fourdrvo.geometry import as_poses, invert_pose, orthonormalize_poses, rotation_angle, rotation_vectors

PAPER_LENGTHS: Tuple[float, ...] = (20.0, 40.0, 60.0, 80.0, 100.0, 120.0, 140.0, 160.0)
KITTI_LENGTHS: Tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
DEFAULT_STEP = 10  # start a segment every 10 frames (KITTI devkit; 1 s at 10 Hz)

RAD2DEG = 180.0 / math.pi


# ----------------------------------------------------------------------------------------------
# input checks
# ----------------------------------------------------------------------------------------------
def check_pair(gt, pred, gt_name: str = "gt", pred_name: str = "pred") -> Tuple[np.ndarray, np.ndarray]:
    """Validate two absolute trajectories ``[n, 4, 4]`` of equal length; return orthonormalised copies.

    Raises ``ValueError`` naming the argument for a wrong shape, an empty trajectory, NaN/Inf, or
    different lengths.
    """
    G = as_poses(gt, gt_name)
    P = as_poses(pred, pred_name)
    if len(G) != len(P):
        raise ValueError(f"{pred_name}: has {len(P)} poses but {gt_name} has {len(G)}; "
                         "trajectories must cover the same frames")
    return orthonormalize_poses(G), orthonormalize_poses(P)


def _check_lengths(lengths: Sequence[float]) -> Tuple[float, ...]:
    ls = tuple(float(x) for x in lengths)
    if not ls or any(not math.isfinite(x) or x <= 0 for x in ls):
        raise ValueError(f"lengths: need a non-empty list of positive segment lengths (m), got {lengths!r}")
    return ls


def _check_step(step: int) -> int:
    if int(step) != step or step < 1:
        raise ValueError(f"step: must be a positive integer number of frames, got {step!r}")
    return int(step)


# ----------------------------------------------------------------------------------------------
# building blocks
# ----------------------------------------------------------------------------------------------
def trajectory_distances(P: np.ndarray) -> np.ndarray:
    """Cumulative path length ``dist[n]`` (m) of the positions ``P[:, :3, 3]``; ``dist[0] = 0``."""
    t = np.asarray(P)[:, :3, 3]
    steps = np.linalg.norm(np.diff(t, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def last_frame_from_segment_length(dist: np.ndarray, first_frame: int, length: float) -> int:
    """First frame ``l >= first_frame`` with ``dist[l] > dist[first_frame] + length``; -1 if none."""
    idx = np.flatnonzero(dist[first_frame:] > dist[first_frame] + length)
    return int(first_frame + idx[0]) if idx.size else -1


@dataclass
class Segment:
    """One evaluated segment: start/end frame, nominal length (m), errors per metre."""
    first_frame: int
    last_frame: int
    length: float
    t_err: float   # m/m (||t(E)|| / L)
    r_err: float   # deg/m (angle(E) / L)


def segment_errors(gt, pred, lengths: Sequence[float] = PAPER_LENGTHS,
                   step: int = DEFAULT_STEP) -> List[Segment]:
    """All KITTI-devkit segments of one sequence (see module docstring).

    Args:
        gt, pred: absolute trajectories ``[n, 4, 4]`` (``T_0_k``), same ``n``; any common start pose.
        lengths: segment lengths in metres.
        step: start a segment every ``step`` frames.
    Returns:
        the list of :class:`Segment` (empty if no segment reaches its length).
    """
    G, P = check_pair(gt, pred)
    lengths = _check_lengths(lengths)
    step = _check_step(step)
    dist = trajectory_distances(G)
    out: List[Segment] = []
    for first in range(0, len(G), step):
        for L in lengths:
            last = last_frame_from_segment_length(dist, first, L)
            if last < 0:
                continue
            dG = invert_pose(G[first]) @ G[last]
            dP = invert_pose(P[first]) @ P[last]
            E = invert_pose(dP) @ dG
            out.append(Segment(first, last, L, float(np.linalg.norm(E[:3, 3]) / L),
                               float(rotation_angle(E[:3, :3]) * RAD2DEG / L)))
    return out


@dataclass
class RelativeErrors:
    """Relative errors of one sequence (or a pool of sequences).

    ``t_rel`` fraction (m/m), ``r_rel`` deg/m, both the mean over all segments (NaN when there
    are none: the trajectory never gets as long as the shortest ``L``). ``per_length`` maps each
    L (m) to ``(t_rel, r_rel, n_segments)`` for Fig.-7 style plots.
    """
    t_rel: float
    r_rel: float
    n_segments: int
    lengths: Tuple[float, ...]
    step: int
    per_length: Dict[float, Tuple[float, float, int]] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"t_rel": _nan_to_none(self.t_rel), "r_rel": _nan_to_none(self.r_rel),
                "n_segments": self.n_segments, "lengths": list(self.lengths), "step": self.step,
                "per_length": {str(k): {"t_rel": _nan_to_none(v[0]), "r_rel": _nan_to_none(v[1]), "n": v[2]}
                               for k, v in self.per_length.items()}}


def _nan_to_none(x: float) -> Optional[float]:
    return None if x is None or not math.isfinite(x) else float(x)


def summarize_segments(segments: Sequence[Segment], lengths: Sequence[float], step: int) -> RelativeErrors:
    """Mean over ``segments`` (overall and per length) -> :class:`RelativeErrors`."""
    lengths = _check_lengths(lengths)
    per = {}
    for L in lengths:
        sel = [s for s in segments if s.length == L]
        per[L] = (float(np.mean([s.t_err for s in sel])) if sel else float("nan"),
                  float(np.mean([s.r_err for s in sel])) if sel else float("nan"), len(sel))
    if segments:
        t = float(np.mean([s.t_err for s in segments]))
        r = float(np.mean([s.r_err for s in segments]))
    else:
        t = r = float("nan")
    return RelativeErrors(t, r, len(segments), lengths, step, per)


# ----------------------------------------------------------------------------------------------
# the metrics
# ----------------------------------------------------------------------------------------------
def relative_errors(gt, pred, lengths: Sequence[float] = PAPER_LENGTHS,
                    step: int = DEFAULT_STEP) -> RelativeErrors:
    """The paper's per-sequence ``t_rel`` (m/m) and ``r_rel`` (deg/m); defaults 20..160 m, step 10."""
    return summarize_segments(segment_errors(gt, pred, lengths, step), lengths, step)


def kitti_errors(gt, pred, step: int = DEFAULT_STEP) -> RelativeErrors:
    """Standard KITTI odometry numbers (100..800 m). Same units: t fraction (x100 for %), r deg/m."""
    return relative_errors(gt, pred, KITTI_LENGTHS, step)


def pooled_relative_errors(pairs: Iterable[Tuple[np.ndarray, np.ndarray]],
                           lengths: Sequence[float] = PAPER_LENGTHS, step: int = DEFAULT_STEP) -> RelativeErrors:
    """Mean over the segments of *all* sequences pooled (KITTI ``stats.txt``, paper Fig. 7)."""
    segs: List[Segment] = []
    for i, (g, p) in enumerate(pairs):
        segs.extend(segment_errors(g, p, lengths, step))
    return summarize_segments(segs, lengths, step)


def mean_over_sequences(values: Iterable[float]) -> float:
    """The table's "Mean": plain mean of per-sequence values, ignoring NaN (sequences too short)."""
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


#: A frame "turns" when its true rotation is at least this (deg per frame; 5 deg/s at 10 Hz: a
#: clear turn, far above the yaw of straight driving) and "stands" when its true translation is
#: below STILL_M (m per frame; 0.1 m/s at 10 Hz).
TURN_DEG = 0.5
STILL_M = 0.01


def _gain(gt: np.ndarray, pred: np.ndarray, mask: Optional[np.ndarray]) -> float:
    """The least-squares scale ``sum <pred, gt> / sum |gt|^2`` of the vectors ``[m, 3]`` where
    ``mask``; NaN without a mask or a selected row."""
    if mask is None or not mask.any():
        return float("nan")
    g, p = gt[mask], pred[mask]
    return float((p * g).sum() / (g * g).sum())


@dataclass
class FrameErrors:
    """Per-frame errors of the relative motions ``T_{k<-k+1}``, ``k = 0..n-2``.

    ``t_err[n-1]`` metres (``||t(E_k)||``), ``r_err[n-1]`` degrees (``angle(E_k)``) with
    ``E_k = inv(P_rel_k) @ G_rel_k``; ``rte``/``rae`` are their means (CMFlow's RTE/RAE).
    ``gt_t[n-1]`` (m), ``gt_rotvec`` / ``pred_rotvec`` ``[n-1, 3]`` (deg): the true and the
    estimated motion of each frame, for the errors split by motion (``turn_gain``, ``rae_turn``,
    ``rae_still``); without them those are NaN. ``excess_rotvec[n-1, 3]`` (deg): the rotation
    vector of ``R_gt^T R_est``, what the estimate turns beyond the truth, for ``rot_bias``.
    ``gt_tvec`` / ``pred_tvec`` ``[n-1, 3]`` (m): the true and the estimated translation of each
    frame, for ``step_gain``.

    The means hide what a model does in turns when most frames are straight: a model that never
    turns keeps a low RAE on such data. ``turn_gain`` measures it directly. They also hide a bias:
    a random rotation error of 0.4 deg per frame mostly cancels over a 100 m segment, a 0.05 deg
    per frame bias adds up (``rot_bias``, ``yaw_bias``).
    """
    t_err: np.ndarray
    r_err: np.ndarray
    gt_t: Optional[np.ndarray] = None
    gt_rotvec: Optional[np.ndarray] = None
    pred_rotvec: Optional[np.ndarray] = None
    excess_rotvec: Optional[np.ndarray] = None
    gt_tvec: Optional[np.ndarray] = None
    pred_tvec: Optional[np.ndarray] = None

    @property
    def rte(self) -> float:
        return float(self.t_err.mean()) if self.t_err.size else float("nan")

    @property
    def rae(self) -> float:
        return float(self.r_err.mean()) if self.r_err.size else float("nan")

    def _turning(self) -> Optional[np.ndarray]:
        if self.gt_rotvec is None:
            return None
        return np.linalg.norm(self.gt_rotvec, axis=-1) >= TURN_DEG

    @property
    def turn_gain(self) -> float:
        """How much of the true rotation the estimate turns, on the frames that turn: the
        least-squares scale ``sum <w_est, w_gt> / sum |w_gt|^2`` of the rotation vectors. 1: the
        right amount, 0: no turn, below 0: the wrong way. NaN without turning frames."""
        return _gain(self.gt_rotvec, self.pred_rotvec, self._turning())

    @property
    def step_gain(self) -> float:
        """How far the estimate travels of the true translation, on the frames that move (true step
        at least ``STILL_M``): the least-squares scale ``sum <t_est, t_gt> / sum |t_gt|^2``. 1: the
        right length, below 1: steps too short (a scale drift that t_rel shows only mixed with the
        heading's). NaN without moving frames."""
        if self.gt_tvec is None or self.pred_tvec is None:
            return float("nan")
        return _gain(self.gt_tvec, self.pred_tvec, np.linalg.norm(self.gt_tvec, axis=-1) >= STILL_M)

    @property
    def rae_turn(self) -> float:
        """Mean rotation error (deg/frame) of the frames that turn; NaN without any."""
        m = self._turning()
        return float(self.r_err[m].mean()) if m is not None and m.any() else float("nan")

    @property
    def rae_still(self) -> float:
        """Mean rotation error (deg/frame) of the frames that stand (a car at a standstill does not
        turn: this is the estimate's own rotation there); NaN without any."""
        if self.gt_t is None or not (self.gt_t < STILL_M).any():
            return float("nan")
        return float(self.r_err[self.gt_t < STILL_M].mean())

    @property
    def rot_bias(self) -> np.ndarray:
        """The mean rotation the estimate adds to the truth per frame, ``[3]`` deg about the
        trajectory frame's x, y and z axes. In the radar frame (x forward, y left, z up), which every
        trajectory fourdrvo writes uses, these are roll, pitch and yaw, and a positive yaw means
        the estimate turns further left; for trajectories in a camera frame (y down) z is not the
        yaw. NaN without ``excess_rotvec`` or frames."""
        if self.excess_rotvec is None or not len(self.excess_rotvec):
            return np.full(3, np.nan)
        return self.excess_rotvec.mean(axis=0)

    @property
    def yaw_bias(self) -> float:
        """``rot_bias`` about z (deg per frame, signed; the yaw in the radar frame): the part that
        turns into drift on a car."""
        return float(self.rot_bias[2])


def frame_errors_relative(gt_rel, pred_rel) -> FrameErrors:
    """Per-frame errors from relative poses ``gt_rel[m, 4, 4]``, ``pred_rel[m, 4, 4]`` (``T_{k<-k+1}``)."""
    G, P = check_pair(gt_rel, pred_rel, "gt_rel", "pred_rel")
    E = invert_pose(P) @ G
    excess = np.swapaxes(G[:, :3, :3], -1, -2) @ P[:, :3, :3]
    return FrameErrors(np.linalg.norm(E[:, :3, 3], axis=1), rotation_angle(E[:, :3, :3]) * RAD2DEG,
                       np.linalg.norm(G[:, :3, 3], axis=1), rotation_vectors(G[:, :3, :3]) * RAD2DEG,
                       rotation_vectors(P[:, :3, :3]) * RAD2DEG, rotation_vectors(excess) * RAD2DEG,
                       G[:, :3, 3].copy(), P[:, :3, 3].copy())


def frame_errors(gt, pred) -> FrameErrors:
    """Per-frame errors of absolute trajectories ``[n, 4, 4]`` (their consecutive relative motions)."""
    G, P = check_pair(gt, pred)
    if len(G) < 2:
        raise ValueError("gt: need at least 2 poses for per-frame errors")
    return frame_errors_relative(invert_pose(G[:-1]) @ G[1:], invert_pose(P[:-1]) @ P[1:])


def zero_motion_floor(gt, lengths: Sequence[float] = PAPER_LENGTHS, step: int = DEFAULT_STEP) -> RelativeErrors:
    """Errors of predicting no motion at all (identity poses): the floor a method must beat.

    A method whose r_rel is at this value has learned no rotation (notes section 3.5).
    """
    G = as_poses(gt, "gt")
    return relative_errors(G, np.tile(np.eye(4), (len(G), 1, 1)), lengths, step)


@dataclass
class SequenceMetrics:
    """Everything reported for one (method, sequence)."""
    name: str
    n_frames: int
    path_length: float                 # m, ground truth
    paper: RelativeErrors              # 20..160 m
    kitti: RelativeErrors              # 100..800 m
    frames: FrameErrors

    def as_dict(self) -> dict:
        return {"name": self.name, "n_frames": self.n_frames, "path_length_m": self.path_length,
                "t_rel": _nan_to_none(self.paper.t_rel), "r_rel": _nan_to_none(self.paper.r_rel),
                "paper": self.paper.as_dict(), "kitti": self.kitti.as_dict(),
                "rte_m": _nan_to_none(self.frames.rte), "rae_deg": _nan_to_none(self.frames.rae),
                "turn_gain": _nan_to_none(self.frames.turn_gain),
                "step_gain": _nan_to_none(self.frames.step_gain),
                "rae_turn_deg": _nan_to_none(self.frames.rae_turn),
                "rae_still_deg": _nan_to_none(self.frames.rae_still),
                "yaw_bias_deg": _nan_to_none(self.frames.yaw_bias),
                "rot_bias_deg": [_nan_to_none(float(x)) for x in self.frames.rot_bias]}


def evaluate_sequence(name: str, gt, pred, lengths: Sequence[float] = PAPER_LENGTHS,
                      step: int = DEFAULT_STEP) -> SequenceMetrics:
    """All metrics for one sequence: paper relative errors, KITTI 100-800 m, per-frame errors."""
    G, P = check_pair(gt, pred)
    fe = frame_errors(G, P) if len(G) >= 2 else FrameErrors(np.zeros(0), np.zeros(0))
    return SequenceMetrics(name, len(G), float(trajectory_distances(G)[-1]),
                           relative_errors(G, P, lengths, step), kitti_errors(G, P, step), fe)
