"""Metric tests on hand-made trajectories with known answers, plus agreement with evo's RPE."""
from __future__ import annotations

import math

import numpy as np
import pytest

from fourdrvo.eval import metrics as M
from fourdrvo.geometry import euler_to_matrix, make_pose, rotation_angle
from fourdrvo.geometry import relative_to_absolute


def rel_motion(dx: float, yaw_deg: float = 0.0, dy: float = 0.0) -> np.ndarray:
    """One relative pose T_{k<-k+1}: move (dx, dy) in frame k, then yaw by yaw_deg."""
    return make_pose(euler_to_matrix(np.array([0.0, 0.0, math.radians(yaw_deg)])), np.array([dx, dy, 0.0]))


def path(n: int, dx: float, yaw_deg: float = 0.0) -> np.ndarray:
    """Absolute trajectory of n frames with a constant relative motion (straight or circle)."""
    return relative_to_absolute(np.stack([rel_motion(dx, yaw_deg)] * (n - 1)))


def expected_segments(dist, lengths, step):
    """(first, last, L) of every segment by the devkit rule, computed independently by a loop."""
    out = []
    for f in range(0, len(dist), step):
        for L in lengths:
            for j in range(f, len(dist)):
                if dist[j] > dist[f] + L:
                    out.append((f, j, L))
                    break
    return out


# ------------------------------------------------------------------------------------------------
# known answers
# ------------------------------------------------------------------------------------------------
def test_straight_drive_with_5_percent_scale_error():
    gt = path(700, 0.3)                 # 209.7 m straight along x
    pred = path(700, 0.3 * 1.05)        # speed over-estimated by 5 %
    res = M.relative_errors(gt, pred)
    # error of a segment = 0.05 * actual length; divided by the nominal L (devkit) -> slightly > 0.05
    segs = expected_segments(M.trajectory_distances(gt), M.PAPER_LENGTHS, 10)
    expect_t = np.mean([0.05 * 0.3 * (l - f) / L for f, l, L in segs])
    assert res.n_segments == len(segs)
    assert res.t_rel == pytest.approx(expect_t, rel=1e-9)
    assert res.t_rel == pytest.approx(0.05, rel=0.02)
    assert res.r_rel == pytest.approx(0.0, abs=1e-12)
    for L, (t, r, n) in res.per_length.items():
        assert n > 0 and t == pytest.approx(0.05, rel=0.02)


def test_constant_yaw_bias_gives_expected_r_rel():
    bias = 0.1  # deg per frame
    gt = path(600, 0.5, yaw_deg=0.5)            # circle: 0.5 m and 0.5 deg per frame (r ~ 57 m)
    pred = path(600, 0.5, yaw_deg=0.5 + bias)
    res = M.relative_errors(gt, pred)
    segs = expected_segments(M.trajectory_distances(gt), M.PAPER_LENGTHS, 10)
    # the rotation error of a segment of m frames is exactly m * bias (same axis)
    expect_r = np.mean([bias * (l - f) / L for f, l, L in segs])
    assert res.r_rel == pytest.approx(expect_r, rel=1e-9)
    # ~ bias / (0.5 m per frame) = 0.2 deg/m
    assert res.r_rel == pytest.approx(0.2, rel=0.03)
    assert res.t_rel > 0.0  # a heading error also bends the path


def test_identity_predictions_on_turning_path_give_zero_motion_values():
    step_m, yaw = 0.4, 1.0                       # 1 deg per frame turn
    gt = path(400, step_m, yaw_deg=yaw)
    ident = np.tile(np.eye(4), (len(gt), 1, 1))
    res = M.relative_errors(gt, ident)
    # zero motion: the error is the GT segment motion itself; for m frames on this circle the
    # rotation is m*yaw and the displacement is the chord 2 r sin(m yaw / 2), r = step/(2 sin(yaw/2))
    r = step_m / (2 * math.sin(math.radians(yaw) / 2))
    segs = expected_segments(M.trajectory_distances(gt), M.PAPER_LENGTHS, 10)
    exp_t, exp_r = [], []
    for f, l, L in segs:
        m = l - f
        ang = math.radians(m * yaw)
        wrapped = math.degrees(abs(math.atan2(math.sin(ang), math.cos(ang))))
        exp_t.append(2 * r * abs(math.sin(ang / 2)) / L)
        exp_r.append(wrapped / L)
    assert res.t_rel == pytest.approx(np.mean(exp_t), rel=1e-9)
    assert res.r_rel == pytest.approx(np.mean(exp_r), rel=1e-9)
    floor = M.zero_motion_floor(gt)
    assert (floor.t_rel, floor.r_rel) == pytest.approx((res.t_rel, res.r_rel))


def test_segments_that_never_reach_L_are_skipped():
    gt = path(101, 0.5)                    # exactly 50 m long
    res = M.relative_errors(gt, gt)
    assert res.per_length[20.0][2] > 0 and res.per_length[40.0][2] > 0
    for L in (60.0, 80.0, 100.0, 120.0, 140.0, 160.0):
        assert res.per_length[L][2] == 0 and math.isnan(res.per_length[L][0])
    assert res.n_segments == res.per_length[20.0][2] + res.per_length[40.0][2]
    # the devkit needs a frame strictly beyond f + L: a 20.0 m path has no 20 m segment
    short = path(41, 0.5)
    r20 = M.relative_errors(short, short, lengths=[20.0])
    assert r20.n_segments == 0 and math.isnan(r20.t_rel) and math.isnan(r20.r_rel)
    # the KITTI 100-800 m metric on a 50 m clip: nothing to evaluate
    assert M.kitti_errors(gt, gt).n_segments == 0


def test_start_every_step_frames_is_configurable():
    gt = path(400, 0.5)
    pred = path(400, 0.52)
    r10 = M.relative_errors(gt, pred, step=10)
    r1 = M.relative_errors(gt, pred, step=1)
    dist = M.trajectory_distances(gt)
    assert r10.n_segments == len(expected_segments(dist, M.PAPER_LENGTHS, 10))
    assert r1.n_segments == len(expected_segments(dist, M.PAPER_LENGTHS, 1))
    assert r1.n_segments > 9 * r10.n_segments


def test_non_orthonormal_rotations_do_not_hide_error():
    gt = path(300, 0.5)                                 # straight
    clean = path(300, 0.5, yaw_deg=0.05)                # small heading drift
    dirty = clean.copy()
    dirty[1:, :3, :3] *= 0.999                          # det ~0.997, like a Kabsch output or a %f file
    ref = M.relative_errors(gt, clean)
    got = M.relative_errors(gt, dirty)
    assert ref.r_rel > 0.05
    assert got.r_rel == pytest.approx(ref.r_rel, rel=1e-6)
    # the same computation without orthonormalisation (devkit acos + clamp) hides the error
    f, l = 0, 60
    dP = np.linalg.inv(dirty[f]) @ dirty[l]
    E = np.linalg.inv(dP) @ (np.linalg.inv(gt[f]) @ gt[l])
    naive = math.acos(max(min(0.5 * (np.trace(E[:3, :3]) - 1), 1.0), -1.0))
    assert naive == 0.0
    seg = [s for s in M.segment_errors(gt, dirty) if s.first_frame == 0 and s.length == 20.0][0]
    assert seg.r_err > 0.04


def test_pooled_and_table_mean():
    a_gt, a_pr = path(500, 0.5), path(500, 0.55)
    b_gt, b_pr = path(200, 0.5, 1.0), path(200, 0.5, 1.2)
    ra, rb = M.relative_errors(a_gt, a_pr), M.relative_errors(b_gt, b_pr)
    pooled = M.pooled_relative_errors([(a_gt, a_pr), (b_gt, b_pr)])
    w = np.array([ra.n_segments, rb.n_segments], float)
    assert pooled.t_rel == pytest.approx((w @ [ra.t_rel, rb.t_rel]) / w.sum())
    assert M.mean_over_sequences([ra.t_rel, rb.t_rel, float("nan")]) == pytest.approx((ra.t_rel + rb.t_rel) / 2)
    assert math.isnan(M.mean_over_sequences([float("nan")]))


def test_kitti_lengths_on_a_long_drive():
    gt = path(1100, 1.0)
    pred = path(1100, 1.02)
    res = M.kitti_errors(gt, pred)
    assert res.lengths == M.KITTI_LENGTHS
    assert res.per_length[800.0][2] > 0
    assert res.t_rel == pytest.approx(0.02, rel=0.01)


def test_per_frame_errors():
    gt_rel = np.stack([rel_motion(0.5, 1.0)] * 20)
    pred_rel = np.stack([rel_motion(0.6, 1.5)] * 20)
    fe = M.frame_errors_relative(gt_rel, pred_rel)
    E = np.linalg.inv(pred_rel[0]) @ gt_rel[0]
    assert fe.r_err == pytest.approx(np.full(20, 0.5), abs=1e-9)
    assert fe.t_err == pytest.approx(np.full(20, np.linalg.norm(E[:3, 3])), abs=1e-12)
    # the absolute-trajectory form gives the same numbers
    fe2 = M.frame_errors(relative_to_absolute(gt_rel), relative_to_absolute(pred_rel))
    assert fe2.t_err == pytest.approx(fe.t_err) and fe2.r_err == pytest.approx(fe.r_err)
    assert fe.rae == pytest.approx(0.5)


def test_rotation_vectors_invert_the_exponential_in_a_batch():
    from fourdrvo.geometry import rotation_vectors, so3_exp

    phis = np.random.default_rng(0).normal(0.0, 0.8, (50, 3))
    phis[0] = [0.0, 0.0, 0.0]
    phis[1] = [1e-9, 0.0, -2e-9]                                     # tiny angles stay accurate
    R = np.stack([so3_exp(p) for p in phis])
    np.testing.assert_allclose(rotation_vectors(R), phis, atol=1e-12)
    np.testing.assert_allclose(rotation_vectors(R.reshape(5, 10, 3, 3)), phis.reshape(5, 10, 3), atol=1e-12)


def test_rotation_split_by_motion_sees_a_model_that_does_not_turn():
    """Straight frames dominate: a model that never turns keeps a low mean RAE, and turn_gain,
    rae_turn and rae_still tell it apart from one that turns right but wobbles at a standstill."""
    gt_rel = np.stack([rel_motion(0.4)] * 80 + [rel_motion(0.3, 1.5)] * 10 + [rel_motion(0.0)] * 10)
    no_turn = np.stack([rel_motion(0.4)] * 90 + [rel_motion(0.0)] * 10)
    wobbly = gt_rel @ np.stack([rel_motion(0.0, 0.3)] * 100)        # right turns, +0.3 deg every frame
    wrong_way = np.stack([rel_motion(0.4)] * 80 + [rel_motion(0.3, -1.5)] * 10 + [rel_motion(0.0)] * 10)
    a, b, c = (M.frame_errors_relative(gt_rel, p) for p in (no_turn, wobbly, wrong_way))
    assert a.rae == pytest.approx(0.15, abs=1e-6) and a.rae < b.rae       # the mean prefers no turn
    assert a.turn_gain == pytest.approx(0.0, abs=1e-9) and a.rae_turn == pytest.approx(1.5, abs=1e-6)
    assert b.turn_gain == pytest.approx(1.2, abs=1e-6) and b.rae_still == pytest.approx(0.3, abs=1e-6)
    assert c.turn_gain == pytest.approx(-1.0, abs=1e-6) and c.rae_turn == pytest.approx(3.0, abs=1e-6)
    assert a.rae_still == pytest.approx(0.0, abs=1e-9)
    # in a camera-like frame (axes permuted) the gain is the same: it does not assume yaw is z
    Q = make_pose(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), np.zeros(3))
    to_cam = lambda T: np.linalg.inv(Q) @ T @ Q
    assert M.frame_errors_relative(to_cam(gt_rel), to_cam(wobbly)).turn_gain == pytest.approx(1.2, abs=1e-6)
    # without turning or standing frames they are NaN, and the table says n/a (None in JSON)
    straight = M.frame_errors_relative(np.stack([rel_motion(0.4)] * 5), np.stack([rel_motion(0.4)] * 5))
    assert math.isnan(straight.turn_gain) and math.isnan(straight.rae_turn) and math.isnan(straight.rae_still)
    d = M.evaluate_sequence("x", path(6, 0.4), path(6, 0.4)).as_dict()
    assert d["turn_gain"] is None and d["rae_turn_deg"] is None and d["rae_still_deg"] is None


def test_step_gain_is_the_scale_of_the_translation_on_moving_frames():
    """Steps 7 % short everywhere: step_gain 0.93; standing frames do not count; a step the wrong
    way counts against it; the camera-like frame gives the same gain."""
    gt_rel = np.stack([rel_motion(0.4)] * 60 + [rel_motion(0.2, 1.0)] * 20 + [rel_motion(0.0)] * 20)
    short = np.stack([rel_motion(0.93 * 0.4)] * 60 + [rel_motion(0.93 * 0.2, 1.0)] * 20 + [rel_motion(0.003)] * 20)
    assert M.frame_errors_relative(gt_rel, short).step_gain == pytest.approx(0.93, abs=1e-9)
    backwards = np.stack([rel_motion(-0.4)] * 60 + [rel_motion(0.2, 1.0)] * 20 + [rel_motion(0.0)] * 20)
    expect = (-60 * 0.16 + 20 * 0.04) / (60 * 0.16 + 20 * 0.04)
    assert M.frame_errors_relative(gt_rel, backwards).step_gain == pytest.approx(expect, abs=1e-9)
    sideways = np.stack([rel_motion(0.0, 0.0, 0.4)] * 60 + [rel_motion(0.2, 1.0)] * 20 + [rel_motion(0.0)] * 20)
    assert M.frame_errors_relative(gt_rel, sideways).step_gain == pytest.approx(0.8 / 10.4, abs=1e-9)
    Q = make_pose(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), np.zeros(3))
    to_cam = lambda T: np.linalg.inv(Q) @ T @ Q
    assert M.frame_errors_relative(to_cam(gt_rel), to_cam(short)).step_gain == pytest.approx(0.93, abs=1e-9)
    standing = np.stack([rel_motion(0.0)] * 5)
    assert math.isnan(M.frame_errors_relative(standing, standing).step_gain)
    assert math.isnan(M.FrameErrors(np.zeros(0), np.zeros(0)).step_gain)
    assert M.evaluate_sequence("x", path(6, 0.4), path(6, 0.5)).as_dict()["step_gain"] == pytest.approx(1.25)


def test_rotation_bias_is_the_signed_mean_that_the_rae_hides():
    """A constant extra yaw adds up over a segment, zero-mean noise of the same size mostly
    cancels: rot_bias / yaw_bias tell them apart where the RAE does not."""
    from fourdrvo.geometry import so3_exp

    gt_rel = np.stack([rel_motion(0.5, 0.4)] * 200)
    biased = gt_rel @ np.stack([rel_motion(0.0, 0.05)] * 200)            # turns 0.05 deg further left
    rng = np.random.default_rng(1)
    signs = rng.choice([-1.0, 1.0], 200)
    signs -= signs.mean()                                                # exactly zero-mean
    noisy = gt_rel @ np.stack([make_pose(so3_exp(np.radians([0.0, 0.0, 0.05 * s])), np.zeros(3)) for s in signs])
    fb, fn = M.frame_errors_relative(gt_rel, biased), M.frame_errors_relative(gt_rel, noisy)
    np.testing.assert_allclose(fb.rot_bias, [0.0, 0.0, 0.05], atol=1e-9)
    assert fb.yaw_bias == pytest.approx(0.05, abs=1e-9)
    assert fn.yaw_bias == pytest.approx(0.0, abs=1e-9) and fn.rae > 0.03   # as large per frame, no bias
    assert M.frame_errors_relative(gt_rel, gt_rel @ np.stack([rel_motion(0.0, -0.05)] * 200)).yaw_bias == \
        pytest.approx(-0.05, abs=1e-9)                                       # further right: negative
    # the drift of the bias is much larger than that of the noise
    Pb, Pn, G = (relative_to_absolute(x) for x in (biased, noisy, gt_rel))
    assert M.relative_errors(G, Pb).r_rel > 5 * M.relative_errors(G, Pn).r_rel
    # a pitch bias shows on y, not on yaw
    pitched = gt_rel @ np.stack([make_pose(so3_exp(np.radians([0.0, -0.07, 0.0])), np.zeros(3))] * 200)
    np.testing.assert_allclose(M.frame_errors_relative(gt_rel, pitched).rot_bias, [0.0, -0.07, 0.0], atol=1e-6)
    d = M.evaluate_sequence("x", G, Pb).as_dict()
    assert d["yaw_bias_deg"] == pytest.approx(0.05, abs=1e-9) and len(d["rot_bias_deg"]) == 3
    assert math.isnan(M.FrameErrors(np.zeros(0), np.zeros(0)).yaw_bias)


def test_evaluate_sequence_bundle():
    gt, pred = path(500, 0.5, 0.3), path(500, 0.52, 0.35)
    sm = M.evaluate_sequence("x", gt, pred)
    d = sm.as_dict()
    assert d["t_rel"] == pytest.approx(M.relative_errors(gt, pred).t_rel)
    assert d["n_frames"] == 500 and d["path_length_m"] == pytest.approx(249.5)
    assert d["kitti"]["per_length"]["100.0"]["n"] > 0


# ------------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------------
def test_different_lengths_raise_naming_pred():
    with pytest.raises(ValueError, match="pred.*101.*gt.*100"):
        M.relative_errors(path(100, 0.5), path(101, 0.5))


def test_nan_pose_raises_naming_argument():
    bad = path(100, 0.5)
    bad[37, 0, 3] = np.nan
    with pytest.raises(ValueError, match=r"pred: 1 pose\(s\) contain NaN/Inf, first at index 37"):
        M.relative_errors(path(100, 0.5), bad)
    with pytest.raises(ValueError, match="^gt:"):
        M.relative_errors(bad, path(100, 0.5))


def test_empty_and_malformed_raise():
    with pytest.raises(ValueError, match="gt: empty"):
        M.relative_errors(np.zeros((0, 4, 4)), np.zeros((0, 4, 4)))
    with pytest.raises(ValueError, match=r"pred: expected an array of shape \[n, 4, 4\]"):
        M.relative_errors(path(10, 0.5), np.zeros((10, 3, 4)))
    with pytest.raises(ValueError, match="lengths"):
        M.relative_errors(path(10, 0.5), path(10, 0.5), lengths=[])
    with pytest.raises(ValueError, match="step"):
        M.relative_errors(path(10, 0.5), path(10, 0.5), step=0)


# ------------------------------------------------------------------------------------------------
# cross-check with evo (GPL; used only here)
# ------------------------------------------------------------------------------------------------
def noisy_drive(seed: int = 0, n: int = 900):
    """GT: 0.3-0.5 m/frame with slalom yaw; prediction: GT motions + per-frame noise + 3 % scale."""
    rng = np.random.default_rng(seed)
    k = np.arange(n - 1)
    speed = 0.4 + 0.1 * np.sin(k / 40.0)
    yaw = 1.2 * np.sin(k / 60.0)
    gt_rel = np.stack([rel_motion(s, y) for s, y in zip(speed, yaw)])
    pred_rel = np.stack([rel_motion(1.03 * s + rng.normal(0, 0.01), y + rng.normal(0, 0.15), rng.normal(0, 0.01))
                         for s, y in zip(speed, yaw)])
    return relative_to_absolute(gt_rel), relative_to_absolute(pred_rel)


def evo_paper_metric(gt, pred, lengths, tol):
    """Paper-style metric via evo: per L, RPE over all pairs with path measured on the reference,
    errors divided by L, pooled over L, mean."""
    from evo.core import metrics as em
    from evo.core.trajectory import PosePath3D
    from evo.core.units import Unit

    ref, est = PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(pred))
    out = {}
    for rel, key in ((em.PoseRelation.translation_part, "t"), (em.PoseRelation.rotation_angle_deg, "r")):
        errs = []
        for L in lengths:
            rpe = em.RPE(rel, delta=L, delta_unit=Unit.meters, rel_delta_tol=tol, all_pairs=True,
                         pairs_from_reference=True)
            rpe.process_data((ref, est))
            errs.append(np.asarray(rpe.error) / L)
        out[key] = float(np.mean(np.concatenate(errs)))
    return out["t"], out["r"]


def test_agreement_with_evo_rpe():
    pytest.importorskip("evo")
    gt, pred = noisy_drive()
    ours = M.relative_errors(gt, pred, step=1)   # evo's all_pairs starts a pair at every frame
    t_evo, r_evo = evo_paper_metric(gt, pred, M.PAPER_LENGTHS, tol=0.1)
    # Tolerance 3 % (relative). Remaining differences are by construction, not bugs: evo ends a
    # pair at the frame whose GT path is *closest* to L (KITTI: first frame strictly beyond L),
    # and it drops pairs near the end differently. With <= 0.5 m per frame this moves each segment
    # end by at most one frame (<= 2.5 % of a 20 m segment). With step=10 or on short, sharply
    # turning clips the gap is larger (notes 3.7: up to 40 % per clip in r), so evo is a
    # cross-check, never the reported number.
    assert ours.t_rel == pytest.approx(t_evo, rel=0.03)
    assert ours.r_rel == pytest.approx(r_evo, rel=0.03)
    # and the cross-check is sensitive: a different prediction disagrees by far more than 3 %
    t_bad, r_bad = evo_paper_metric(gt, relative_to_absolute(np.stack([rel_motion(0.45, 0.0)] * (len(gt) - 1))),
                                    M.PAPER_LENGTHS, tol=0.1)
    assert abs(t_bad - ours.t_rel) / ours.t_rel > 0.2 or abs(r_bad - ours.r_rel) / ours.r_rel > 0.2


def test_rotation_angle_matches_devkit_acos_on_so3():
    rng = np.random.default_rng(1)
    R = euler_to_matrix(rng.uniform(-1, 1, size=(50, 3)))
    acos = np.arccos(np.clip(0.5 * (np.trace(R, axis1=1, axis2=2) - 1), -1, 1))
    assert rotation_angle(R) == pytest.approx(acos, abs=1e-9)
