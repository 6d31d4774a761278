"""small_gicp scan-to-scan registration: point-to-point ICP, point-to-plane ICP and GICP.

Settings for 150-350-point 4D radar scans (typical motion 0.3-1.5 m and <= 5 deg per frame):
``downsampling_resolution=0.1`` m (radar points are sparser than that, so nothing is merged but
exact duplicates), ``num_neighbors=8`` for normals and covariances (the library's one-shot API
hard-codes 10, too many for ~200 points spread over tens of metres),
``max_correspondence_distance=1.0`` m (radar noise at 30-50 m is ~0.5 m and a constant-velocity
guess is off by well under 1 m at 10 Hz; on the synthetic street of the tests 0.5 m was more
accurate and 2 m clearly worse, because wrong matches between unrelated sparse scatterers
dominate), ``max_iterations=50``, one thread. These are the settings of every data set alike.
"""
from __future__ import annotations

import numpy as np

from fourdrvo.baselines.common import DEFAULT_DT, Baseline, check_init, check_points

__all__ = ["SmallGicpBaseline"]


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
