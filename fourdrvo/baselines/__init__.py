"""Classical radar odometry baselines: ICP (point-to-point, point-to-plane), GICP, KISS-ICP, Doppler.

Every baseline implements :class:`Baseline`::

    T = baseline.estimate(prev_points, cur_points, prev_vr, cur_vr, dt, init)

with ``prev_points[N, >=3]`` / ``cur_points[M, >=3]`` radar-frame xyz (m; x forward, y left, z up;
extra columns are ignored), ``prev_vr[N]`` / ``cur_vr[M]`` radial velocities (m/s, positive when
the target moves away; may be ``None`` for the geometric methods), ``dt`` the frame interval (s)
and ``init`` a 4x4 initial guess; it returns ``T_{k<-k+1}`` (frame k+1 into frame k, float64
4x4), i.e. small_gicp's ``T_target_source`` with target = frame k and source = frame k+1.
``baseline.configure_rig({"lever_arm": m})`` gives a baseline the facts of the next sequence's
sensor rig (only ``doppler-ackermann`` uses one).

:func:`run_baseline` walks a sequence of frames ``[N_k, 5] = (x, y, z, v_r, RCS)`` and feeds each
pair the previous estimate as a constant-velocity initial guess, timing every call with
``time.perf_counter``.

Modules, one per method family (settings and their reasons are in each):

* :mod:`~fourdrvo.baselines.common`: the :class:`Baseline` interface and the input checks;
* :mod:`~fourdrvo.baselines.icp`: small_gicp point-to-point ICP, point-to-plane ICP, GICP;
* :mod:`~fourdrvo.baselines.kiss`: KISS-ICP;
* :mod:`~fourdrvo.baselines.doppler`: the Doppler ego-velocity fit and the two Doppler baselines,
  with their degenerate-fit rejection, standstill rule and rotation bound;
* :mod:`~fourdrvo.baselines.registry`: :func:`make_baseline` by name;
* :mod:`~fourdrvo.baselines.run`: :func:`run_baseline`, :class:`BaselineRun`, :func:`runtime_summary`;
* :mod:`~fourdrvo.baselines.map_refine`: :class:`MapRefiner` / :func:`refine_sequence`,
  scan-to-local-map refinement of given poses (e.g. the network's).

The SO(3) / SE(3) helpers (``so3_exp``, ``so3_log``, ``so3_left_jacobian``,
``constant_twist_pose``) live in :mod:`fourdrvo.geometry` and are re-exported here.
"""
from fourdrvo.baselines.common import DEFAULT_DT, Baseline, check_init, check_points, check_vr, split_frame
from fourdrvo.baselines.doppler import VOD_LEVER_ARM, DopplerBaseline, EgoVelocity, bound_rotation, fit_ego_velocity
from fourdrvo.baselines.icp import SmallGicpBaseline
from fourdrvo.baselines.kiss import KissIcpBaseline
from fourdrvo.baselines.map_refine import MapRefinedPredictor, MapRefiner, refine_sequence
from fourdrvo.baselines.registry import BASELINE_NAMES, BASELINES, make_baseline
from fourdrvo.baselines.run import BaselineRun, run_baseline, runtime_summary
from fourdrvo.geometry import constant_twist_pose, so3_exp, so3_left_jacobian, so3_log

__all__ = [
    "BASELINES", "BASELINE_NAMES", "DEFAULT_DT", "VOD_LEVER_ARM", "Baseline", "BaselineRun", "DopplerBaseline",
    "EgoVelocity", "KissIcpBaseline", "MapRefinedPredictor", "MapRefiner", "SmallGicpBaseline", "bound_rotation",
    "check_init", "check_points", "check_vr", "constant_twist_pose", "fit_ego_velocity", "make_baseline",
    "refine_sequence", "run_baseline", "runtime_summary", "so3_exp", "so3_left_jacobian", "so3_log", "split_frame",
]
