"""Doppler baselines on a stop-and-go drive: degenerate fits, standstill, the rotation bound and the
Ackermann lever arm.

The drive is built here from a known rear-axle speed and yaw rate per frame, with the radar
``lever_arm`` metres ahead of the rear axle, so its velocity in its own frame is
``(v, w * lever_arm, 0)``; static points get ``v_r = -u . v_sensor`` (+ noise), and every scan also
holds moving targets with unrelated ``v_r`` and, during the standstill, a passing car whose points
agree on one velocity (a consensus RANSAC must not take for the ego motion).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from fourdrvo import baselines as B
from fourdrvo.eval import metrics as M
from fourdrvo.geometry import (constant_twist_pose, euler_to_matrix, invert_pose, make_pose, rotation_angle,
                               so3_exp, so3_hat)
from fourdrvo.geometry import relative_to_absolute

from test_baselines import make_world, observe

DT = 0.1


def stop_and_go(lever_arm: float = 0.0, seed: int = 0):
    """Frames [n][N, 5], GT relative poses [n-1, 4, 4], rear-axle speed [n] (m/s) and yaw rate [n]
    (rad/s) of a drive: cruise in a left curve, brake to standstill, hold 2 s, pull away in a
    right curve."""
    speed = np.concatenate([np.full(12, 6.0), np.linspace(6.0, 0.0, 14), np.zeros(20), np.linspace(0.0, 5.0, 14),
                            np.full(12, 5.0)])
    # yaw rate proportional to speed (a fixed steering angle per curve): ~14 m and ~20 m radius
    yaw = np.concatenate([speed[:26] / 14.0, np.zeros(20), -speed[46:] / 20.0])
    rng = np.random.default_rng(seed)
    world = make_world(seed)
    T = make_pose(np.eye(3), np.array([10.0, 0.0, 0.0]))
    v_s = np.column_stack([speed, yaw * lever_arm, np.zeros_like(speed)])      # sensor velocity per frame
    frames, rel = [], []
    for k in range(len(speed)):
        scan = observe(world, T, v_s[k], rng)
        if speed[k] == 0.0:                   # a car passing at 8 m/s through the standing radar's view
            c = np.array([18.0, 2.0, 0.0]) + rng.uniform(-1.0, 1.0, (15, 3)) * [2.0, 0.8, 0.6]
            u = c / np.linalg.norm(c, axis=1, keepdims=True)
            car = np.column_stack([c, u @ np.array([-8.0, 0.0, 0.0]), np.full(15, 10.0)])
            scan = np.concatenate([scan, car])
        frames.append(scan)
        if k < len(speed) - 1:             # velocities ramp linearly between frames: the mean twist
            w = 0.5 * (yaw[k] + yaw[k + 1])
            Tk = constant_twist_pose(so3_exp(np.array([0.0, 0.0, w * DT])), 0.5 * (v_s[k] + v_s[k + 1]), DT)
            rel.append(Tk)
            T = T @ Tk
    return frames, np.stack(rel), speed, yaw


@pytest.fixture(scope="module")
def drive_l0():
    return stop_and_go(lever_arm=0.0)


@pytest.fixture(scope="module")
def drive_l15():
    return stop_and_go(lever_arm=1.5, seed=1)


def _angles_deg(rel):
    return np.degrees(rotation_angle(rel[:, :3, :3]))


def _standstill_pairs(speed):
    return np.flatnonzero((speed[:-1] == 0.0) & (speed[1:] == 0.0))


class Faulty180(B.SmallGicpBaseline):
    """GICP that returns a 180-degree roll on chosen calls (what was seen after a stop)."""

    def __init__(self, bad_calls):
        super().__init__("GICP")
        self.bad_calls, self.calls = set(bad_calls), 0

    def estimate(self, prev_points, cur_points, prev_vr=None, cur_vr=None, dt=DT, init=None):
        T = super().estimate(prev_points, cur_points, prev_vr, cur_vr, dt, init)
        self.calls += 1
        if self.calls in self.bad_calls:
            T = T.copy()
            T[:3, :3] = T[:3, :3] @ euler_to_matrix(np.array([math.pi, 0.0, 0.0]))
        return T


# ------------------------------------------------------------------------------------------------
# the stop-and-go drive
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["doppler", "doppler-ackermann"])
def test_stop_and_go_stays_bounded_and_accurate(drive_l0, drive_l15, name):
    # the GICP rotation on the drive with the radar at the turning centre, the Ackermann one on the
    # drive with a 1.5 m lever arm (at the turning centre it observes no yaw, see below)
    frames, gt, speed, yaw = drive_l0 if name == "doppler" else drive_l15
    bl = B.make_baseline(name)
    run = B.run_baseline(bl, frames, dt=DT, rig={"lever_arm": 1.5} if name == "doppler-ackermann" else None)
    assert np.isfinite(run.rel).all()
    # standstill: exactly no motion, although a passing car is in view
    still = _standstill_pairs(speed)
    assert len(still) >= 15
    assert np.array_equal(run.rel[still], np.tile(np.eye(4), (len(still), 1, 1)))
    # every rotation within what a car can do at that speed (sensor speed, +0.1 m/s for the fit)
    v_sensor = np.hypot(speed, yaw * (1.5 if name == "doppler-ackermann" else 0.0))
    bound = np.array([bl.max_rotation(max(v_sensor[k], v_sensor[k + 1]) + 0.1, DT) for k in range(len(gt))])
    assert (np.radians(_angles_deg(run.rel)) <= bound + 1e-12).all()
    fe = M.frame_errors_relative(gt, run.rel)
    assert fe.rte < 0.02 and fe.rae < 0.15, (fe.rte, fe.rae)
    assert fe.r_err.max() < 0.8
    # the trajectory: end-point error small against the 20 m driven and the ~21 deg net turn (the
    # GICP rotation of "doppler" is the weaker one: GICP alone ends 4.3 deg / 0.37 m off here)
    P_gt, P = relative_to_absolute(gt), relative_to_absolute(run.rel)
    end = invert_pose(P[-1]) @ P_gt[-1]
    max_t, max_r = (0.4, 3.0) if name == "doppler" else (0.1, 0.6)
    assert np.linalg.norm(end[:3, 3]) < max_t and math.degrees(rotation_angle(end[:3, :3])) < max_r


def test_a_180_degree_gicp_jump_after_the_stop_is_rejected_and_forgotten(drive_l0):
    frames, gt, speed, _ = drive_l0
    first_moving = int(_standstill_pairs(speed)[-1]) + 1
    moving_before = int(np.sum(np.arange(first_moving) < _standstill_pairs(speed)[0]))
    # GICP runs on every moving pair; make the first pair after the stop (and the next) jump
    bad = {moving_before + 1, moving_before + 2}
    bl = B.DopplerBaseline("gicp", gicp=Faulty180(bad))
    run = B.run_baseline(bl, frames, dt=DT)
    assert bl._gicp.calls == len(gt) - len(_standstill_pairs(speed))
    ang = _angles_deg(run.rel)
    assert ang.max() <= math.degrees(bl.max_rotation_rate * DT) + 1e-9
    fe = M.frame_errors_relative(gt, run.rel)
    hit = [first_moving, first_moving + 1]
    assert not run.converged[hit].any() and fe.r_err[hit].max() < 0.5
    # and forgotten: from then on as accurate as a run without the fault
    clean = M.frame_errors_relative(gt, B.run_baseline(B.make_baseline("doppler"), frames, dt=DT).rel)
    assert fe.r_err[first_moving + 2:].mean() < clean.r_err[first_moving + 2:].mean() + 0.05
    assert fe.r_err.max() < 0.8


def test_a_180_degree_guess_does_not_survive(drive_l0):
    frames, gt, speed, _ = drive_l0
    k = 5                                      # cruising, 6 m/s
    flip = make_pose(euler_to_matrix(np.array([math.pi, 0.0, 0.0])), gt[k][:3, 3])
    bl = B.make_baseline("doppler")
    a, b = frames[k], frames[k + 1]
    T = bl.estimate(a[:, :3], b[:, :3], a[:, 3], b[:, 3], DT, flip)
    # as good as from the true guess (GICP on this pair is ~0.4 deg off either way)
    et, er = _err(T, gt[k])
    et_true, er_true = _err(bl.estimate(a[:, :3], b[:, :3], a[:, 3], b[:, 3], DT, gt[k]), gt[k])
    assert er < er_true + 0.05 and er < 1.0 and et < 0.05, (et, er, er_true)
    # at standstill the same guess gives no motion at all
    s = int(_standstill_pairs(speed)[3])
    a, b = frames[s], frames[s + 1]
    assert np.array_equal(bl.estimate(a[:, :3], b[:, :3], a[:, 3], b[:, 3], DT, flip), np.eye(4))
    assert bl.last_status == "standstill"


def _err(T, T_gt):
    E = invert_pose(T) @ T_gt
    return float(np.linalg.norm(E[:3, 3])), float(math.degrees(rotation_angle(E[:3, :3])))


# ------------------------------------------------------------------------------------------------
# the Ackermann lever arm
# ------------------------------------------------------------------------------------------------
def test_ackermann_recovers_yaw_with_the_lever_arm_and_not_without(drive_l15):
    frames, gt, speed, yaw = drive_l15
    turning = np.abs(yaw[:-1]) > math.radians(5.0)
    true_yaw = np.degrees(np.array([math.atan2(T[1, 0], T[0, 0]) for T in gt]))

    def yaw_of(run):
        return np.degrees(np.array([math.atan2(T[1, 0], T[0, 0]) for T in run.rel]))

    right = B.run_baseline(B.make_baseline("doppler-ackermann", lever_arm=1.5), frames, dt=DT)
    err = np.abs(yaw_of(right) - true_yaw)
    assert err[turning].max() < 0.2 and abs(yaw_of(right).sum() - true_yaw.sum()) < 1.0
    # the View-of-Delft default (3.5 m) sees 1.5 / 3.5 of the yaw; a zero lever arm (the radar at
    # the turning centre) observes none
    wrong = B.run_baseline(B.make_baseline("doppler-ackermann"), frames, dt=DT)
    assert abs(yaw_of(wrong).sum() - true_yaw.sum() * 1.5 / 3.5) < 1.0
    none = B.run_baseline(B.make_baseline("doppler-ackermann"), frames, dt=DT, rig={"lever_arm": 0.0})
    assert np.abs(yaw_of(none)[turning]).max() < 1e-9
    assert not none.converged[turning].any()
    assert abs(true_yaw.sum()) > 10.0         # there was yaw to recover


def test_ackermann_lever_arm_options_and_rig():
    bl = B.make_baseline("doppler-ackermann", lever_arm=1.5)
    assert bl.lever_arm == 1.5 and bl.sequence_lever_arm == 1.5 and bl.settings()["lever_arm"] == 1.5
    bl.configure_rig({"lever_arm": 0.8})
    assert bl.sequence_lever_arm == 0.8
    bl.configure_rig(None)                      # back to the constructor's
    assert bl.sequence_lever_arm == 1.5
    bl.configure_rig({"radar_height": 0.9})     # a rig without the key: the constructor's too
    assert bl.sequence_lever_arm == 1.5
    assert B.make_baseline("doppler-ackermann").lever_arm == B.VOD_LEVER_ARM
    with pytest.raises(ValueError, match=r"rig\['lever_arm'\]: must be a finite distance >= 0"):
        bl.configure_rig({"lever_arm": -1.0})
    with pytest.raises(ValueError, match="lever_arm: expected a number"):
        B.make_baseline("doppler-ackermann", lever_arm="front")
    with pytest.raises(ValueError, match="rig: expected a mapping"):
        bl.configure_rig(1.5)
    with pytest.raises(ValueError, match="options: 'gicp' takes no option 'lever_arm'"):
        B.make_baseline("gicp", lever_arm=1.0)
    with pytest.raises(ValueError, match="options: 'doppler-ackermann' takes no option 'rotation'"):
        B.make_baseline("doppler-ackermann", rotation="gicp")
    # the geometric methods take a rig and ignore it
    g = B.make_baseline("gicp")
    before = g.settings()
    g.configure_rig({"lever_arm": 2.0})
    assert g.settings() == before


# ------------------------------------------------------------------------------------------------
# degenerate fits fall back
# ------------------------------------------------------------------------------------------------
def _scan(rng, n=200, az_deg=60.0, v=(6.0, 0.0, 0.0), noise=0.03):
    r = rng.uniform(5.0, 40.0, n)
    az = np.radians(rng.uniform(-az_deg, az_deg, n))
    xyz = np.column_stack([r * np.cos(az), r * np.sin(az), rng.uniform(-1.0, 2.0, n)])
    vr = -(xyz / np.linalg.norm(xyz, axis=1, keepdims=True)) @ np.asarray(v) + rng.normal(0, noise, n)
    return xyz, vr


GUESS = constant_twist_pose(so3_exp(np.array([0.0, 0.0, math.radians(1.0)])), np.array([5.0, 0.0, 0.0]), DT)


@pytest.mark.parametrize("case", ["few-points", "no-consensus", "narrow-cone"])
def test_degenerate_fits_return_the_constant_velocity_guess(case):
    rng = np.random.default_rng(3)
    if case == "few-points":
        xyz, vr = _scan(rng, n=6)
    elif case == "no-consensus":                # every point moves its own way
        xyz, _ = _scan(rng)
        vr = rng.uniform(-15.0, 15.0, len(xyz))
    else:                                       # all points within +-2 deg: v_y unobserved
        xyz, vr = _scan(rng, az_deg=2.0)
        xyz[:, 2] = 0.5
    for name in ("doppler", "doppler-ackermann"):
        bl = B.make_baseline(name)
        T = bl.estimate(xyz, xyz, vr, vr, DT, GUESS)
        assert np.allclose(T, GUESS), (case, name)
        assert bl.last_status == "fallback-velocity" and bl.last_converged is False
    if case == "narrow-cone":
        assert B.fit_ego_velocity(xyz, vr).condition > 10.0
        assert B.fit_ego_velocity(*_scan(rng)).condition < 2.0


def test_one_degenerate_scan_uses_the_other():
    rng = np.random.default_rng(4)
    good, vr_good = _scan(rng, v=(6.0, 0.3, 0.0))
    bad, _ = _scan(rng, n=6)
    bl = B.make_baseline("doppler-ackermann", lever_arm=2.0)
    T = bl.estimate(good, bad, vr_good, rng.uniform(-9, 9, 6), DT, np.eye(4))
    assert bl.last_status == "ok"
    assert bl.last_velocity[:2] == pytest.approx([6.0, 0.3], abs=0.03)
    assert math.atan2(T[1, 0], T[0, 0]) == pytest.approx(0.3 / 2.0 * DT, abs=2e-3)


def test_near_zero_speed_is_standstill_and_a_large_guess_is_bounded():
    rng = np.random.default_rng(5)
    xyz, vr = _scan(rng, v=(0.05, 0.0, 0.0), noise=0.01)
    for name in ("doppler", "doppler-ackermann"):
        bl = B.make_baseline(name)
        assert np.array_equal(bl.estimate(xyz, xyz, vr, vr, DT, GUESS), np.eye(4))
        assert bl.last_status == "standstill" and bl.last_converged is True
    # no usable Doppler and a guess that turns 20 deg in one frame at 1 m/s: bounded by its speed
    few, vr_few = _scan(rng, n=5)
    wild = constant_twist_pose(so3_exp(np.array([0.0, 0.0, math.radians(20.0)])), np.array([1.0, 0.0, 0.0]), DT)
    bl = B.make_baseline("doppler")
    T = bl.estimate(few, few, vr_few, vr_few, DT, wild)
    assert bl.last_status == "fallback-velocity"
    assert float(rotation_angle(T[:3, :3])) == pytest.approx(bl.max_rotation(np.linalg.norm(wild[:3, 3]) / DT, DT))
    assert np.array_equal(T[:3, 3], wild[:3, 3])
    # a lateral velocity implying an impossible yaw (a wrong lever arm) is rejected
    xyz, vr = _scan(rng, v=(2.0, 1.5, 0.0))
    bl = B.make_baseline("doppler-ackermann", lever_arm=0.6)     # 2.5 rad/s at 2.5 m/s: impossible
    T = bl.estimate(xyz, xyz, vr, vr, DT, np.eye(4))
    assert bl.last_status == "fallback-rotation" and np.allclose(T[:3, :3], np.eye(3))


def test_rotation_bound_helpers():
    bl = B.DopplerBaseline()
    assert bl.max_rotation(0.0, DT) == 0.0
    assert bl.max_rotation(1.5, DT) == pytest.approx(1.5 / 3.0 * DT)            # speed / turning radius
    assert bl.max_rotation(30.0, DT) == pytest.approx(math.radians(60.0) * DT)  # the rate cap
    R = so3_exp(np.array([0.0, 0.3, 0.4]))                                      # 0.5 rad about (0, .6, .8)
    Rb = B.bound_rotation(R, 0.1)
    assert float(rotation_angle(Rb)) == pytest.approx(0.1)
    assert B.so3_log(Rb) == pytest.approx([0.0, 0.06, 0.08])
    assert B.bound_rotation(R, 1.0) is R
    assert np.array_equal(B.bound_rotation(euler_to_matrix(np.array([math.pi, 0, 0])), 0.1), np.eye(3))
    assert np.array_equal(B.bound_rotation(R, 0.0), np.eye(3))
    with pytest.raises(ValueError, match="min_turn_radius"):
        B.DopplerBaseline(min_turn_radius=0.0)
    with pytest.raises(ValueError, match="min_inlier_fraction"):
        B.DopplerBaseline(min_inlier_fraction=1.5)


def test_so3_hat_is_the_cross_product():
    w, p = np.array([0.3, -1.2, 2.0]), np.array([4.0, 0.5, -1.0])
    assert so3_hat(w) @ p == pytest.approx(np.cross(w, p))
    assert B.so3_exp is so3_exp                 # the baselines re-export the geometry helpers
