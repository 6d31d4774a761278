"""Classical radar odometry baselines: ICP (point-to-point, point-to-plane), GICP, KISS-ICP, Doppler.

Every baseline implements :class:`Baseline`::

    T = baseline.estimate(prev_points, cur_points, prev_vr, cur_vr, dt, init)

with ``prev_points[N, >=3]`` / ``cur_points[M, >=3]`` radar-frame xyz (m; x forward, y left, z up;
extra columns are ignored), ``prev_vr[N]`` / ``cur_vr[M]`` radial velocities (m/s, positive when
the target moves away; may be ``None`` for the geometric methods), ``dt`` the frame interval (s)
and ``init`` a 4x4 initial guess; it returns ``T_{k<-k+1}`` (frame k+1 into frame k, float64
4x4), i.e. small_gicp's ``T_target_source`` with target = frame k and source = frame k+1.

:func:`run_baseline` walks a sequence of frames ``[N_k, 5] = (x, y, z, v_r, RCS)`` and feeds each
pair the previous estimate as a constant-velocity initial guess, timing every call with
``time.perf_counter``.

Settings for 150-350-point 4D radar scans (typical motion 0.3-1.5 m and <= 5 deg per frame):

* small_gicp ICP / PLANE_ICP / GICP: ``downsampling_resolution=0.1`` m (radar points are sparser
  than that, so nothing is merged but exact duplicates), ``num_neighbors=8`` for normals and
  covariances (the library's one-shot API hard-codes 10, too many for ~200 points spread over
  tens of metres), ``max_correspondence_distance=1.0`` m (radar noise at 30-50 m is ~0.5 m and a
  constant-velocity guess is off by well under 1 m at 10 Hz; on the synthetic street of the tests
  0.5 m was more accurate and 2 m clearly worse, because wrong matches between unrelated sparse
  scatterers dominate), ``max_iterations=50``, one thread.
* KISS-ICP: scan-to-local-map with ``deskew=False`` (no per-point times), ``voxel_size=0.5`` m
  (the library would default to ``max_range/100``), ``min_range=1``, ``max_range=100`` m, its
  adaptive threshold (initial 2 m); our constant-velocity guess replaces its own (they agree).
* Doppler: RANSAC on ``v_r = -(d_i . v)`` over the static points (threshold 0.25 m/s, 3-point
  samples, 100 iterations), planar by default (a car's vertical speed is ~0 and radar elevation is
  too coarse to observe it); the motion is a constant twist with body velocity ``(v_k + v_{k+1})/2``
  over ``dt``. **Doppler alone observes no rotation** (the radial component of ``w x p`` vanishes
  for a rotation about the sensor), so the rotation comes from a GICP match of the Doppler-static
  points (``rotation='gicp'``, default) or from the Ackermann constraint ``w_z = v_y / lever_arm``
  (``rotation='ackermann'``; valid only for a sensor mounted ``lever_arm`` metres ahead of the rear
  axle of a non-skidding car).
"""
from __future__ import annotations

import abc
import math
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from fourdrvo.geometry import make_pose

DEFAULT_DT = 0.1


# ----------------------------------------------------------------------------------------------
# input checks and small SE(3) helpers
# ----------------------------------------------------------------------------------------------
def check_points(points, name: str, min_points: int = 1) -> np.ndarray:
    """``points[N, >=3]`` -> float64 ``[N, 3]`` xyz; ValueError naming ``name`` if malformed/NaN."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"{name}: expected an array of shape [N, >=3] (x, y, z, ...), got {arr.shape}")
    if arr.shape[0] < min_points:
        raise ValueError(f"{name}: need at least {min_points} points, got {arr.shape[0]}")
    xyz = np.ascontiguousarray(arr[:, :3])
    if not np.isfinite(xyz).all():
        raise ValueError(f"{name}: contains NaN/Inf coordinates")
    return xyz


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
    if init is None:
        return np.eye(4)
    T = np.asarray(init, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"init: expected a finite 4x4 pose, got shape {T.shape}")
    return T


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``phi[3]`` (rad), Rodrigues."""
    th = float(np.linalg.norm(phi))
    K = _hat(phi)
    if th < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th ** 2 * K @ K


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector ``phi[3]`` (rad) of ``R[3, 3]`` (angle < pi)."""
    c = max(min(0.5 * (np.trace(R) - 1.0), 1.0), -1.0)
    th = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) * 0.5
    if th < 1e-9:
        return w
    return w * th / math.sin(th)


def so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    """``V(phi)`` with ``t = V(phi) @ (v * dt)`` for a constant body twist (SE(3) exponential)."""
    th = float(np.linalg.norm(phi))
    K = _hat(phi)
    if th < 1e-6:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return np.eye(3) + (1 - math.cos(th)) / th ** 2 * K + (th - math.sin(th)) / th ** 3 * K @ K


def constant_twist_pose(R: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
    """``T_{k<-k+1}`` of a constant body twist with rotation ``R`` over the interval and body velocity
    ``v[3]`` (m/s, sensor frame): ``t = V(log R) v dt``."""
    return make_pose(R, so3_left_jacobian(so3_log(R)) @ (np.asarray(v, np.float64) * dt))


# ----------------------------------------------------------------------------------------------
# Doppler ego-velocity fit
# ----------------------------------------------------------------------------------------------
@dataclass
class EgoVelocity:
    """Result of :func:`fit_ego_velocity`: sensor velocity ``v[3]`` (m/s, sensor frame), the
    static-point mask ``inliers[N]`` and the RMS residual (m/s) over the inliers."""
    v: np.ndarray
    inliers: np.ndarray
    rms: float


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
    return EgoVelocity(v3, best, rms)


# ----------------------------------------------------------------------------------------------
# the baselines
# ----------------------------------------------------------------------------------------------
class Baseline(abc.ABC):
    """Common interface; see the module docstring for the conventions of ``estimate``."""

    name: str = "baseline"
    needs_velocity: bool = False

    def reset(self) -> None:
        """Forget any state (call at the start of a sequence)."""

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


class SmallGicpBaseline(Baseline):
    """small_gicp scan-to-scan registration (``'ICP'``, ``'PLANE_ICP'`` or ``'GICP'``).

    Uses the two-step API (``preprocess_points`` then ``align``) so the neighbour count for normals
    and covariances can be chosen. A scan with fewer than ``min_points`` points is not registered:
    the initial guess is returned and :attr:`last_converged` is False.
    """

    _NAMES = {"ICP": "icp-po2po", "PLANE_ICP": "icp-po2pl", "GICP": "gicp"}

    def __init__(self, registration_type: str = "GICP", downsampling_resolution: float = 0.1,
                 num_neighbors: int = 8, max_correspondence_distance: float = 1.0,
                 max_iterations: int = 50, num_threads: int = 1, min_points: int = 10):
        if registration_type not in self._NAMES:
            raise ValueError(f"registration_type: expected one of {sorted(self._NAMES)}, got {registration_type!r}")
        self.registration_type = registration_type
        self.downsampling_resolution = float(downsampling_resolution)
        self.num_neighbors = int(num_neighbors)
        self.max_correspondence_distance = float(max_correspondence_distance)
        self.max_iterations = int(max_iterations)
        self.num_threads = int(num_threads)
        self.min_points = int(min_points)
        self.name = self._NAMES[registration_type]
        self.last_converged = True

    def estimate(self, prev_points, cur_points, prev_vr=None, cur_vr=None, dt: float = DEFAULT_DT,
                 init=None) -> np.ndarray:
        import small_gicp

        target = check_points(prev_points, "prev_points")
        source = check_points(cur_points, "cur_points")
        T0 = check_init(init)
        if len(target) < self.min_points or len(source) < self.min_points:
            self.last_converged = False
            return T0.copy()
        tgt, tree = small_gicp.preprocess_points(target, self.downsampling_resolution,
                                                 num_neighbors=self.num_neighbors, num_threads=self.num_threads)
        src, _ = small_gicp.preprocess_points(source, self.downsampling_resolution,
                                              num_neighbors=self.num_neighbors, num_threads=self.num_threads)
        res = small_gicp.align(tgt, src, tree, init_T_target_source=T0,
                               registration_type=self.registration_type,
                               max_correspondence_distance=self.max_correspondence_distance,
                               num_threads=self.num_threads, max_iterations=self.max_iterations)
        T = np.asarray(res.T_target_source, dtype=np.float64)
        self.last_converged = bool(res.converged) and np.isfinite(T).all()
        return T if np.isfinite(T).all() else T0.copy()


class KissIcpBaseline(Baseline):
    """KISS-ICP (scan-to-local-map point-to-point ICP with an adaptive threshold).

    Stateful: the first call registers ``prev_points`` to start the map; later calls assume
    ``prev_points`` is the scan of the previous call and only register ``cur_points``. The returned
    pose is ``inv(pose_k) @ pose_{k+1}`` of KISS-ICP's odometry, which is ``T_{k<-k+1}``.
    """

    name = "kiss-icp"

    def __init__(self, voxel_size: float = 0.5, min_range: float = 1.0, max_range: float = 100.0,
                 max_points_per_voxel: int = 20, initial_threshold: float = 2.0, min_motion_th: float = 0.1,
                 fixed_threshold: Optional[float] = None, max_num_iterations: int = 500):
        self.voxel_size = float(voxel_size)
        self.min_range = float(min_range)
        self.max_range = float(max_range)
        self.max_points_per_voxel = int(max_points_per_voxel)
        self.initial_threshold = float(initial_threshold)
        self.min_motion_th = float(min_motion_th)
        self.fixed_threshold = fixed_threshold
        self.max_num_iterations = int(max_num_iterations)
        self._odom = None
        self.last_converged = True

    def _make(self):
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        cfg = KISSConfig()
        cfg.data.deskew = False                 # radar scans carry no per-point timestamps
        cfg.data.min_range = self.min_range
        cfg.data.max_range = self.max_range
        cfg.mapping.voxel_size = self.voxel_size
        cfg.mapping.max_points_per_voxel = self.max_points_per_voxel
        cfg.adaptive_threshold.initial_threshold = self.initial_threshold
        cfg.adaptive_threshold.min_motion_th = self.min_motion_th
        cfg.adaptive_threshold.fixed_threshold = self.fixed_threshold
        cfg.registration.max_num_iterations = self.max_num_iterations
        cfg.registration.max_num_threads = 1
        return KissICP(cfg)

    def reset(self) -> None:
        self._odom = None

    def estimate(self, prev_points, cur_points, prev_vr=None, cur_vr=None, dt: float = DEFAULT_DT,
                 init=None) -> np.ndarray:
        prev = check_points(prev_points, "prev_points")
        cur = check_points(cur_points, "cur_points")
        T0 = check_init(init)
        if self._odom is None:
            self._odom = self._make()
            self._odom.register_frame(prev, np.zeros(0))
        before = self._odom.last_pose.copy()
        # KISS-ICP predicts last_pose @ last_delta; setting last_delta makes our guess its guess
        self._odom.last_delta = T0.copy()
        self._odom.register_frame(cur, np.zeros(0))
        T = np.linalg.inv(before) @ self._odom.last_pose
        self.last_converged = bool(np.isfinite(T).all())
        return T if self.last_converged else T0.copy()


class DopplerBaseline(Baseline):
    """Ego velocity from a RANSAC fit of the Doppler velocities, integrated over ``dt``.

    Translation: constant body twist with velocity ``(v_k + v_{k+1}) / 2`` (each fitted in its own
    frame). Rotation (Doppler does not observe it): ``'gicp'`` registers the Doppler-static points
    of the two scans with small_gicp GICP seeded by ``init``'s rotation and the Doppler translation,
    and keeps the rotation only; ``'ackermann'`` uses ``w_z = v_y / lever_arm`` (roll = pitch = 0).
    """

    name = "doppler"
    needs_velocity = True

    def __init__(self, rotation: str = "gicp", threshold: float = 0.25, iterations: int = 100,
                 planar: bool = True, lever_arm: float = 3.5, vr_sign: float = 1.0,
                 gicp: Optional[SmallGicpBaseline] = None, seed: int = 0):
        if rotation not in ("gicp", "ackermann"):
            raise ValueError(f"rotation: expected 'gicp' or 'ackermann', got {rotation!r}")
        if vr_sign not in (1.0, -1.0, 1, -1):
            raise ValueError(f"vr_sign: expected +1 (positive = receding) or -1, got {vr_sign!r}")
        if lever_arm <= 0:
            raise ValueError(f"lever_arm: must be > 0 m, got {lever_arm!r}")
        self.rotation = rotation
        self.threshold = float(threshold)
        self.iterations = int(iterations)
        self.planar = bool(planar)
        self.lever_arm = float(lever_arm)
        self.vr_sign = float(vr_sign)
        self.seed = int(seed)
        self._gicp = gicp or SmallGicpBaseline("GICP")
        self.name = "doppler" if rotation == "gicp" else "doppler-ackermann"
        self.last_converged = True
        self.last_velocity = np.zeros(3)

    def settings(self) -> dict:
        s = super().settings()
        if self.rotation == "gicp":
            s["gicp"] = self._gicp.settings()
        return s

    def _fit(self, xyz, vr, name):
        return fit_ego_velocity(xyz, self.vr_sign * check_vr(vr, len(xyz), name), self.threshold,
                                self.iterations, self.planar, seed=self.seed)

    def estimate(self, prev_points, cur_points, prev_vr=None, cur_vr=None, dt: float = DEFAULT_DT,
                 init=None) -> np.ndarray:
        prev = check_points(prev_points, "prev_points")
        cur = check_points(cur_points, "cur_points")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: must be a positive number of seconds, got {dt!r}")
        T0 = check_init(init)
        ev_prev = self._fit(prev, prev_vr, "prev_vr")
        ev_cur = self._fit(cur, cur_vr, "cur_vr")
        v = 0.5 * (ev_prev.v + ev_cur.v)
        self.last_velocity = v
        if self.rotation == "ackermann":
            wz = v[1] / self.lever_arm
            R = so3_exp(np.array([0.0, 0.0, wz * dt]))
            self.last_converged = True
        else:
            seed_T = constant_twist_pose(T0[:3, :3], v, dt)
            T_icp = self._gicp.estimate(prev[ev_prev.inliers], cur[ev_cur.inliers], init=seed_T)
            self.last_converged = self._gicp.last_converged
            R = T_icp[:3, :3]
        return constant_twist_pose(R, v, dt)


# ----------------------------------------------------------------------------------------------
# registry and runner
# ----------------------------------------------------------------------------------------------
BASELINES = ("icp-po2po", "icp-po2pl", "gicp", "kiss-icp", "doppler")


def make_baseline(name: str) -> Baseline:
    """Baseline by name: one of :data:`BASELINES` or ``'doppler-ackermann'``, with the default settings."""
    if name == "icp-po2po":
        return SmallGicpBaseline("ICP")
    if name == "icp-po2pl":
        return SmallGicpBaseline("PLANE_ICP")
    if name == "gicp":
        return SmallGicpBaseline("GICP")
    if name == "kiss-icp":
        return KissIcpBaseline()
    if name == "doppler":
        return DopplerBaseline("gicp")
    if name == "doppler-ackermann":
        return DopplerBaseline("ackermann")
    raise ValueError(f"name: unknown baseline {name!r}; choose from {list(BASELINES) + ['doppler-ackermann']}")


@dataclass
class BaselineRun:
    """Output of :func:`run_baseline` for one sequence: ``rel[n-1, 4, 4]`` (``T_{k<-k+1}``),
    ``runtime_s[n-1]`` (per pair, perf_counter seconds) and ``converged[n-1]``."""
    name: str
    rel: np.ndarray
    runtime_s: np.ndarray
    converged: np.ndarray
    settings: dict = field(default_factory=dict)


def split_frame(frame, name: str) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """``frame[N, >=3]`` -> (xyz ``[N, 3]``, v_r ``[N]`` from column 3 if present)."""
    arr = np.asarray(frame, dtype=np.float64)
    xyz = check_points(arr, name)
    return xyz, (arr[:, 3].copy() if arr.shape[1] >= 4 else None)


def run_baseline(baseline: Baseline, frames: Sequence[np.ndarray], dt: Union[float, Sequence[float]] = DEFAULT_DT,
                 progress: bool = False, desc: Optional[str] = None) -> BaselineRun:
    """Run ``baseline`` over consecutive pairs of ``frames`` (each ``[N_k, 5] = x, y, z, v_r, RCS``).

    The initial guess of pair k is the estimate of pair k-1 (constant velocity; identity for the
    first pair). ``dt`` is one interval (s) or ``n-1`` of them. Raises ``ValueError`` for fewer than
    two frames or a malformed frame (the message names ``frames[i]``).
    """
    n = len(frames)
    if n < 2:
        raise ValueError(f"frames: need at least 2 frames to estimate motion, got {n}")
    dts = np.full(n - 1, float(dt)) if np.isscalar(dt) else np.asarray(dt, np.float64)
    if dts.shape != (n - 1,) or not (np.isfinite(dts).all() and (dts > 0).all()):
        raise ValueError(f"dt: expected a positive scalar or {n - 1} positive intervals")
    parsed = [split_frame(f, f"frames[{i}]") for i, f in enumerate(frames)]
    baseline.reset()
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
        init = T
    return BaselineRun(baseline.name, rel, times, conv, baseline.settings())


def runtime_summary(runtime_s: np.ndarray) -> Dict[str, float]:
    """Mean / median / max per-frame runtime in milliseconds."""
    r = np.asarray(runtime_s, np.float64) * 1e3
    if r.size == 0:
        return {"mean_ms": float("nan"), "median_ms": float("nan"), "max_ms": float("nan")}
    return {"mean_ms": float(r.mean()), "median_ms": float(np.median(r)), "max_ms": float(r.max())}
