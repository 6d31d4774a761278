"""KISS-ICP (PRBonn/kiss-icp) as a baseline: scan-to-local-map point-to-point ICP.

Settings: ``deskew=False`` (no per-point times), ``voxel_size=0.5`` m (the library would default
to ``max_range/100``), ``min_range=1``, ``max_range=100`` m, its adaptive threshold (initial 2 m);
our constant-velocity guess replaces its own (they agree). These are the settings of every data
set alike.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from fourdrvo.baselines.common import DEFAULT_DT, Baseline, check_init, check_points

__all__ = ["KissIcpBaseline"]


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

    def _started(self, prev: np.ndarray):
        """KISS-ICP's odometry, its map started with ``prev`` (checked xyz) on the first call of a
        sequence."""
        if self._odom is None:
            self._odom = self._make()
            self._odom.register_frame(prev, np.zeros(0))
        return self._odom

    def hold(self, prev_points, cur_points, T) -> None:
        """Advance the odometry by ``T[4, 4]`` (``T_{k<-k+1}``) without registering ``cur_points``:
        the scan goes into the map at the pose ``T`` gives, and the adaptive threshold and KISS-ICP's
        motion model stay as they were. The first call starts the map with ``prev_points``, as
        :meth:`estimate` does."""
        prev = check_points(prev_points, "prev_points")
        cur = check_points(cur_points, "cur_points")
        T = check_init(T)
        odom = self._started(prev)
        pose = odom.last_pose @ T
        frame = odom.preprocessor.preprocess(cur, np.zeros(0), odom.last_delta)
        _, frame_downsample = odom.voxelize(frame)
        odom.local_map.update(frame_downsample, pose)
        odom.last_pose = pose

    def estimate(self, prev_points, cur_points, prev_vr=None, cur_vr=None, dt: float = DEFAULT_DT,
                 init=None) -> np.ndarray:
        prev = check_points(prev_points, "prev_points")
        cur = check_points(cur_points, "cur_points")
        T0 = check_init(init)
        self._started(prev)
        before = self._odom.last_pose.copy()
        # KISS-ICP predicts last_pose @ last_delta; setting last_delta makes our guess its guess
        self._odom.last_delta = T0.copy()
        self._odom.register_frame(cur, np.zeros(0))
        T = np.linalg.inv(before) @ self._odom.last_pose
        self.last_converged = bool(np.isfinite(T).all())
        return T if self.last_converged else T0.copy()
