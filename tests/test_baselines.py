"""Baselines on synthetic radar-like scans (planes + poles, 150-350 points) with known motion."""
from __future__ import annotations

import math

import numpy as np
import pytest

from fourdrvo import baselines as B
from fourdrvo.eval import metrics as M
from fourdrvo.geometry import (constant_twist_pose, euler_to_matrix, invert_pose, make_pose, relative_to_absolute,
                               rotation_angle, so3_exp, so3_log, transform_points)


# ------------------------------------------------------------------------------------------------
# a tiny synthetic street (independent of the data generator)
# ------------------------------------------------------------------------------------------------
def make_world(seed: int = 0, length: float = 260.0) -> np.ndarray:
    """Fixed radar scatterers [M, 3] (world frame): two facades, poles, parked-car boxes, ground."""
    rng = np.random.default_rng(seed)
    pts = []
    for y0 in (-9.0, 11.0):                              # building fronts with recesses and side walls
        x0 = -30.0
        while x0 < length:
            w = rng.uniform(8.0, 20.0)
            depth = np.sign(y0) * rng.uniform(0.0, 1.5)
            n = int(w * 3)
            pts.append(np.stack([rng.uniform(x0, x0 + w, n), np.full(n, y0 + depth), rng.uniform(-1.0, 6.0, n)], 1))
            m = 12                                          # side wall at the gap to the next building
            pts.append(np.stack([np.full(m, x0 + w), y0 + depth + np.sign(y0) * rng.uniform(0, 4, m),
                                 rng.uniform(-1.0, 6.0, m)], 1))
            x0 += w + rng.uniform(1.0, 4.0)
    for x0 in np.arange(-30, length, 9.0):              # poles on both kerbs
        for y0 in (-6.5, 8.0):
            z = rng.uniform(-1.0, 4.0, 6)
            pts.append(np.stack([np.full(6, x0 + rng.normal(0, 0.3)), np.full(6, y0), z], 1))
    for x0 in np.arange(-20, length, 13.0):             # boxes (parked cars) with three faces
        y0 = -5.0 if rng.random() < 0.5 else 6.0
        u = rng.uniform(0, 1, (30, 2))
        pts.append(np.stack([x0 + 4.2 * u[:10, 0], np.full(10, y0), -1.0 + 1.4 * u[:10, 1]], 1))
        pts.append(np.stack([np.full(10, x0), y0 + 1.8 * u[10:20, 0] * np.sign(y0), -1.0 + 1.4 * u[10:20, 1]], 1))
        pts.append(np.stack([x0 + 4.2 * u[20:, 0], y0 + 1.8 * u[20:, 1] * np.sign(y0), np.full(10, 0.4)], 1))
    g = int(length * 1.5)
    pts.append(np.stack([rng.uniform(-30, length, g), rng.uniform(-8, 10, g), np.full(g, -1.5)], 1))
    return np.concatenate(pts)


def observe(world: np.ndarray, T_w_s: np.ndarray, v_s: np.ndarray, rng, noise: float = 0.03,
            keep: float = 0.85, max_points: int = 300, n_dynamic: int = 20, vr_noise: float = 0.03) -> np.ndarray:
    """One radar scan [N, 5] = (x, y, z, v_r, RCS) from pose T_w_s moving with body velocity v_s.

    Field of view +-60 deg azimuth, 1-60 m; static v_r = -(d . v_s); a few dynamic targets with
    unrelated v_r; Gaussian position noise."""
    p = transform_points(invert_pose(T_w_s), world)
    r = np.linalg.norm(p, axis=1)
    az = np.arctan2(p[:, 1], p[:, 0])
    vis = (p[:, 0] > 0) & (np.abs(az) < math.radians(60)) & (r > 1.0) & (r < 60.0)
    vis &= rng.random(len(p)) < keep
    p = p[vis]
    if len(p) > max_points:
        p = p[rng.choice(len(p), max_points, replace=False)]
    d = p / np.linalg.norm(p, axis=1, keepdims=True)
    vr = -(d @ v_s) + rng.normal(0, vr_noise, len(p))
    dyn = np.column_stack([rng.uniform(5, 30, n_dynamic), rng.uniform(-4, 4, n_dynamic), rng.uniform(-1, 1, n_dynamic)])
    dyn_vr = rng.uniform(-12, 12, n_dynamic)
    xyz = np.concatenate([p, dyn]) + rng.normal(0, noise, (len(p) + n_dynamic, 3))
    vr = np.concatenate([vr, dyn_vr])
    rcs = rng.uniform(-10, 20, len(xyz))
    return np.column_stack([xyz, vr, rcs])


def twist_pose(v, w, dt=0.1):
    """T_{k<-k+1} of a constant body twist (v m/s, w rad/s)."""
    return constant_twist_pose(so3_exp(np.asarray(w, float) * dt), np.asarray(v, float), dt)


def make_clip(n: int = 40, seed: int = 0, speed: float = 6.0, yaw_rate_deg: float = 8.0, dt: float = 0.1):
    """Frames [n][N, 5] and GT relative poses [n-1, 4, 4] along a gently weaving drive."""
    rng = np.random.default_rng(seed)
    world = make_world(seed)
    rel, frames, T = [], [], np.eye(4)
    for k in range(n):
        w = np.array([0.0, 0.0, math.radians(yaw_rate_deg) * math.sin(k / 8.0)])
        v = np.array([speed * (1 + 0.1 * math.sin(k / 5.0)), 0.0, 0.0])
        frames.append(observe(world, T, v, rng))
        Tk = twist_pose(v, w, dt)
        if k < n - 1:
            rel.append(Tk)
            T = T @ Tk
    return frames, np.stack(rel)


def pose_error(T_est, T_gt):
    E = invert_pose(T_est) @ T_gt
    return float(np.linalg.norm(E[:3, 3])), float(math.degrees(rotation_angle(E[:3, :3])))


@pytest.fixture(scope="module")
def scan_pair():
    rng = np.random.default_rng(4)
    world = make_world(4)
    T0 = make_pose(np.eye(3), np.array([20.0, 0.0, 0.0]))
    v, w = np.array([7.0, 0.2, 0.0]), np.array([0.0, 0.0, math.radians(30.0)])   # 0.7 m, 3 deg
    T_rel = twist_pose(v, w)
    # the same scatterers seen from both poses (known T applied), independent 2 cm noise
    a = observe(world, T0, v, rng, noise=0.0, keep=1.0, max_points=260, n_dynamic=0)
    b = a.copy()
    b[:, :3] = transform_points(invert_pose(T_rel), a[:, :3])
    d = b[:, :3] / np.linalg.norm(b[:, :3], axis=1, keepdims=True)
    b[:, 3] = -(d @ v)
    a[:, :3] += rng.normal(0, 0.02, a[:, :3].shape)
    b[:, :3] += rng.normal(0, 0.02, b[:, :3].shape)
    return a, b, T_rel, v


@pytest.fixture(scope="module")
def doppler_scan():
    """A scan with 20 moving targets (the last 20 rows) for the velocity fit."""
    rng = np.random.default_rng(5)
    v = np.array([7.0, 0.2, 0.0])
    return observe(make_world(5), make_pose(np.eye(3), np.array([30.0, 0.0, 0.0])), v, rng), v


# ------------------------------------------------------------------------------------------------
# rigid motion on a scan pair
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["icp-po2po", "icp-po2pl", "gicp", "kiss-icp", "doppler"])
def test_baselines_recover_known_motion(scan_pair, name):
    a, b, T_rel, v = scan_pair
    assert 150 <= len(a) <= 350 and 150 <= len(b) <= 350
    bl = B.make_baseline(name)
    # a constant-velocity guess that is off: 20 % too slow and 1 deg too little yaw
    init = twist_pose(0.8 * v, [0, 0, math.radians(20.0)])
    T = bl.estimate(a[:, :3], b[:, :3], a[:, 3], b[:, 3], 0.1, init)
    et, er = pose_error(T, T_rel)
    et0, er0 = pose_error(init, T_rel)
    assert et < 0.03 and er < 0.1, (name, et, er)
    assert et < et0 / 3 and er < er0 / 3
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])


def test_doppler_velocity_fit_rejects_dynamic_points(doppler_scan):
    a, v = doppler_scan
    ev = B.fit_ego_velocity(a[:, :3], a[:, 3])
    assert np.abs(ev.v - v).max() < 0.05
    assert ev.inliers[:-20].mean() > 0.95           # static points kept ...
    assert ev.inliers[-20:].mean() < 0.3            # ... most dynamic ones rejected
    assert ev.rms < 0.1


def test_doppler_sign_convention():
    # a static point dead ahead of a sensor driving forward approaches: v_r < 0 ...
    pts = np.array([[10.0, 0.0, 0.0], [10.0, 5.0, 0.0], [10.0, -5.0, 0.0], [5.0, 8.0, 0.0]])
    v = np.array([5.0, 0.0, 0.0])
    vr = -(pts / np.linalg.norm(pts, axis=1, keepdims=True)) @ v
    assert vr[0] == pytest.approx(-5.0)
    ev = B.fit_ego_velocity(pts, vr, iterations=20)
    assert ev.v == pytest.approx(v, abs=1e-9)
    # ... and a dataset with the opposite sign is handled by vr_sign=-1 (on a scan with enough
    # points for the fit to count as non-degenerate)
    rng = np.random.default_rng(1)
    scan = np.column_stack([rng.uniform(5, 40, 30), rng.uniform(-15, 15, 30), rng.uniform(-1, 2, 30)])
    vr = -(scan / np.linalg.norm(scan, axis=1, keepdims=True)) @ v
    dop = B.DopplerBaseline("ackermann", vr_sign=-1)
    T = dop.estimate(scan, scan, -vr, -vr, 0.1)
    assert dop.last_status == "ok"
    assert T[:3, 3] == pytest.approx([0.5, 0, 0], abs=1e-9)


def test_doppler_ackermann_yaw_from_lateral_velocity():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(5, 40, 200), rng.uniform(-15, 15, 200), rng.uniform(-1, 2, 200)])
    wz, l = math.radians(20.0), 3.5
    v = np.array([8.0, wz * l, 0.0])                 # lateral speed of a sensor ahead of the rear axle
    vr = -(pts / np.linalg.norm(pts, axis=1, keepdims=True)) @ v
    T = B.DopplerBaseline("ackermann", lever_arm=l).estimate(pts, pts, vr, vr, 0.1)
    et, er = pose_error(T, twist_pose(v, [0, 0, wz]))
    assert et < 1e-9 and er < 1e-7


def test_se3_helpers():
    phi = np.array([0.1, -0.2, 0.3])
    assert so3_log(so3_exp(phi)) == pytest.approx(phi)
    # constant twist integrated by many small steps equals the closed form
    v, w = np.array([5.0, 0.5, 0.1]), np.array([0.2, 0.1, 0.8])
    T = np.eye(4)
    for _ in range(1000):
        T = T @ make_pose(so3_exp(w * 1e-4), so3_exp(w * 0.5e-4) @ v * 1e-4)   # midpoint rule
    assert twist_pose(v, w) == pytest.approx(T, abs=1e-8)


# ------------------------------------------------------------------------------------------------
# end to end on a clip
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def clip():
    return make_clip()


@pytest.mark.parametrize("name", ["icp-po2po", "icp-po2pl", "gicp", "kiss-icp", "doppler"])
def test_baselines_run_end_to_end_on_a_clip(clip, name):
    frames, gt_rel = clip
    run = B.run_baseline(B.make_baseline(name), frames, dt=0.1)
    assert run.rel.shape == gt_rel.shape and np.isfinite(run.rel).all()
    assert run.runtime_s.shape == (len(frames) - 1,) and (run.runtime_s > 0).all()
    fe = M.frame_errors_relative(gt_rel, run.rel)
    # scatterer dropout, 20 moving targets per scan, 3 cm noise: every baseline still tracks the
    # motion (0.6 m and up to 0.8 deg per frame) far better than standing still
    assert fe.rte < 0.2 and fe.rae < 0.6, (name, fe.rte, fe.rae)
    zero = M.frame_errors_relative(gt_rel, np.tile(np.eye(4), (len(gt_rel), 1, 1)))
    assert fe.rte < zero.rte / 4
    s = B.runtime_summary(run.runtime_s)
    assert s["mean_ms"] > 0 and s["max_ms"] >= s["median_ms"]
    gt = relative_to_absolute(gt_rel)
    assert M.relative_errors(gt, relative_to_absolute(run.rel), lengths=[20.0]).n_segments > 0


def test_runner_uses_constant_velocity_guess(clip):
    frames, _ = clip
    seen = []

    class Recorder(B.Baseline):
        name = "recorder"

        def estimate(self, prev_points, cur_points, prev_vr=None, cur_vr=None, dt=0.1, init=None):
            seen.append(np.array(init))
            return make_pose(euler_to_matrix(np.array([0, 0, 0.01 * len(seen)])), np.array([len(seen), 0, 0.0]))

    run = B.run_baseline(Recorder(), frames[:5])
    assert np.array_equal(seen[0], np.eye(4))
    for k in range(1, 4):
        assert np.array_equal(seen[k], run.rel[k - 1])
    seen.clear()
    B.run_baseline(Recorder(), frames[:5], initial_guess="identity")
    assert len(seen) == 4 and all(np.array_equal(s, np.eye(4)) for s in seen)
    with pytest.raises(ValueError, match="initial_guess"):
        B.run_baseline(Recorder(), frames[:5], initial_guess="previous")


# ------------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------------
def test_bad_input():
    good = np.random.default_rng(0).normal(size=(50, 5)) + [10, 0, 0, 0, 0]
    with pytest.raises(ValueError, match="frames: need at least 2"):
        B.run_baseline(B.make_baseline("gicp"), [good])
    bad = good.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"frames\[1\]: contains NaN"):
        B.run_baseline(B.make_baseline("gicp"), [good, bad])
    with pytest.raises(ValueError, match=r"frames\[0\]: expected an array of shape \[N, >=3\]"):
        B.run_baseline(B.make_baseline("gicp"), [good[:, :2], good])
    with pytest.raises(ValueError, match="prev_vr: the Doppler baseline needs radial velocities"):
        B.make_baseline("doppler").estimate(good[:, :3], good[:, :3], None, good[:, 3])
    with pytest.raises(ValueError, match="name: unknown baseline"):
        B.make_baseline("ndt")
    with pytest.raises(ValueError, match="dt"):
        B.run_baseline(B.make_baseline("gicp"), [good, good], dt=[0.1, 0.1])
    # too few points to register: the initial guess is returned and flagged
    g = B.make_baseline("gicp")
    init = make_pose(np.eye(3), np.array([0.5, 0, 0]))
    assert np.array_equal(g.estimate(good[:5, :3], good[:5, :3], init=init), init)
    assert g.last_converged is False
