"""Scan-to-local-map refinement of noisy initial poses on a clip with a known map."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fourdrvo import baselines as B
from fourdrvo.eval import metrics as M
from fourdrvo.records import PairPrediction, SequenceData
from fourdrvo.geometry import euler_to_matrix, invert_pose, make_pose, rotation_angle
from fourdrvo.geometry import relative_to_absolute

from test_baselines import make_clip, make_world, observe, twist_pose


@pytest.fixture(scope="module")
def clip():
    """The synthetic street of the baseline tests (fixed scatterers seen with 3 cm noise and
    dropout from a known weaving drive, 20 moving targets per scan), 30 frames."""
    return make_clip(n=30, seed=2)


def noisy(gt_rel, seed=0, sigma_t=0.05, sigma_r_deg=0.3):
    """The GT relative poses with independent per-frame errors, as a network's poses carry."""
    rng = np.random.default_rng(seed)
    out = []
    for T in gt_rel:
        dR = euler_to_matrix(np.radians(rng.normal(0.0, sigma_r_deg, 3)))
        out.append(T @ make_pose(dR, rng.normal(0.0, sigma_t, 3)))
    return np.stack(out)


def end_error(gt_rel, rel):
    E = invert_pose(relative_to_absolute(rel)[-1]) @ relative_to_absolute(gt_rel)[-1]
    return float(np.linalg.norm(E[:3, 3])), float(math.degrees(rotation_angle(E[:3, :3])))


def test_refinement_is_finite_and_not_worse_than_noisy_guesses(clip):
    frames, gt = clip
    init = noisy(gt)
    refined = B.refine_sequence(frames, init)
    assert refined.shape == gt.shape and refined.dtype == np.float64 and np.isfinite(refined).all()
    assert np.allclose(refined[:, 3], [0, 0, 0, 1])
    fe0, fe = M.frame_errors_relative(gt, init), M.frame_errors_relative(gt, refined)
    # per frame: the map removes most of the guesses' 5 cm / 0.3 deg noise
    assert fe.rte < 0.5 * fe0.rte and fe.rae < fe0.rae, (fe.rte, fe0.rte, fe.rae, fe0.rae)
    # drift over the clip: not worse than the guesses'
    (t0, r0), (t1, r1) = end_error(gt, init), end_error(gt, refined)
    assert t1 <= t0 and r1 <= r0, (t0, t1, r0, r1)


def test_refiner_uses_the_guess(clip):
    """The guess is what seeds the registration (a refiner that ignored it would do as well as
    KISS-ICP alone, 0.017 m per frame here): the exact guess stays exact to a few cm, a guess
    1.5 m off along the road on every frame is only partly corrected (the correspondence search is
    local)."""
    frames, gt = clip
    good = B.refine_sequence(frames, gt)
    assert M.frame_errors_relative(gt, good).rte < 0.05
    bad = gt.copy()
    bad[:, 0, 3] += 1.5
    off = B.refine_sequence(frames, bad)
    assert np.isfinite(off).all()
    assert 0.3 < M.frame_errors_relative(gt, off).rte < 1.5


def stop_clip(seed=3, noise=0.15, keep=0.6):
    """Drive 12 frames, stand 15, drive 12, through the street of the baseline tests; the scans are
    noisier and sparser than the other clip's, as a radar's detections are (each scan draws anew)."""
    rng, world = np.random.default_rng(seed), make_world(seed)
    speeds = [6.0] * 12 + [0.0] * 15 + [6.0] * 12
    frames, rel, T = [], [], np.eye(4)
    for k, sp in enumerate(speeds):
        v, w = np.array([sp, 0.0, 0.0]), np.array([0.0, 0.0, math.radians(6.0) if sp else 0.0])
        frames.append(observe(world, T, v, rng, noise=noise, keep=keep))
        if k < len(speeds) - 1:
            rel.append(twist_pose(v, w))
            T = T @ rel[-1]
    stands = np.asarray(speeds) == 0.0
    return frames, np.stack(rel), stands[:-1], stands[:-1] & stands[1:]   # no motion; both scans stand


def test_a_standing_guess_holds_the_pose_and_the_map(clip):
    """The zero-velocity update: where the guess moves less than still_m per frame the refined pose
    is the identity (a standing car does not turn; a registration there fits detection noise),
    and the registration after the stop continues against the map (the standing scans joined it
    at the held pose)."""
    frames, gt, still, both = stop_clip()
    # a network's guess: 5 cm / 0.3 deg of noise while driving, 4 mm / 0.2 deg at rest
    init = np.where(still[:, None, None], noisy(gt, seed=4, sigma_t=0.004, sigma_r_deg=0.2), noisy(gt, seed=5))
    assert np.linalg.norm(init[still][:, :3, 3], axis=1).max() < 0.03 < np.linalg.norm(init[~still][:, :3, 3], axis=1).min()
    refiner = B.MapRefiner()
    held = B.refine_sequence(frames, init, refiner)
    free = B.refine_sequence(frames, init, B.MapRefiner(still_m=0.0))
    # held where the radar sees both scans stand (the last pair, whose second scan moves, is registered)
    assert np.array_equal(held[both], np.tile(np.eye(4), (int(both.sum()), 1, 1)))
    fe_held, fe_free, fe_init = (M.frame_errors_relative(gt, r) for r in (held, free, init))
    assert fe_free.rae_still > 0.0 and fe_held.rae_still < fe_free.rae_still / 3
    # the frames that move are refined as without the update: their rotation much better than the
    # guess's (these scans are too noisy to better its 5 cm), after the stop as well
    after = np.arange(len(gt)) > np.flatnonzero(still).max()
    for frames_ in (~still, after):
        assert fe_held.r_err[frames_].mean() < 0.6 * fe_init.r_err[frames_].mean()
        assert fe_held.r_err[frames_].mean() < fe_free.r_err[frames_].mean() + 0.05
        assert fe_held.t_err[frames_].mean() < fe_free.t_err[frames_].mean() + 0.03
    (t_h, r_h), (t_f, r_f) = end_error(gt, held), end_error(gt, free)
    assert t_h <= t_f + 0.05 and r_h <= r_f + 0.1, (t_h, t_f, r_h, r_f)
    assert refiner.settings()["zero_velocity_below_m"] == 0.03
    with pytest.raises(ValueError, match="still_m: expected a finite number >= 0"):
        B.MapRefiner(still_m=-1.0)


def test_the_radar_doppler_decides_whether_the_car_stands():
    """Where both scans carry v_r, their Doppler fits decide, not the guess (a network that
    underestimates a slow start would otherwise freeze it); without v_r the guess decides."""
    frames, gt, still, both = stop_clip()
    r = B.MapRefiner()
    moving, standing = int(np.flatnonzero(~still)[0]), int(np.flatnonzero(still)[0]) + 1
    slow_guess, fast_guess = make_pose(np.eye(3), np.array([0.01, 0.0, 0.0])), gt[moving]
    assert not r.stands(frames[moving], frames[moving + 1], slow_guess)     # the radar sees 6 m/s
    assert r.stands(frames[standing], frames[standing + 1], fast_guess)       # the radar sees no motion
    xyz = [f[:, :3] for f in frames]
    assert r.stands(xyz[moving], xyz[moving + 1], slow_guess)
    assert not r.stands(xyz[standing], xyz[standing + 1], fast_guess)
    # a guess that stops too early (1 cm per frame over the last 3 frames before the stop) is not held
    init = gt.copy()
    last = np.flatnonzero(still)[0] - 1
    init[last - 2:last + 1, :3, 3] = [0.01, 0.0, 0.0]
    held = B.refine_sequence(frames, init)
    assert not np.allclose(held[last - 2:last + 1], np.eye(4), atol=1e-9)
    assert np.array_equal(held[both], np.tile(np.eye(4), (int(both.sum()), 1, 1)))
    assert not B.MapRefiner(still_m=0.0).stands(frames[standing], frames[standing + 1], slow_guess)
    # one buffer refilled with the next scans: each pair is judged on what the buffer holds now
    buf_a, buf_b = frames[moving].copy(), frames[moving + 1].copy()
    assert not r.stands(buf_a, buf_b, slow_guess)
    buf_a[:], buf_b[:] = frames[standing][:len(buf_a)], frames[standing + 1][:len(buf_b)]
    assert r.stands(buf_a, buf_b, fast_guess)
    with pytest.raises(ValueError, match="dt: expected a finite number > 0"):
        B.MapRefiner(dt=0.0)
    with pytest.raises(ValueError, match="min_inliers: expected an integer >= 2"):
        B.MapRefiner(min_inliers=1)


def test_map_refined_predictor_wraps_a_predictor(clip):
    frames, gt = clip
    init = noisy(gt, seed=1)

    class Replay:
        name = "net"

        def reset(self):
            pass

        def predict(self, seq, k, init_):
            return PairPrediction(init[k], confidence=np.ones(3), points=np.zeros((3, 3)))

    seq = SequenceData("clip", frames, gt).validate()
    wrapped = B.MapRefinedPredictor(Replay())
    assert wrapped.name == "net+map"
    wrapped.reset()
    preds = [wrapped.predict(seq, k, np.eye(4)) for k in range(len(gt))]
    assert np.array_equal(preds[0].confidence, np.ones(3))       # the other fields are kept
    rel = np.stack([p.T for p in preds])
    assert np.allclose(rel, B.refine_sequence(frames, init))
    assert wrapped.settings()["refine"]["kiss"] == B.make_baseline("kiss-icp").settings()


def test_bad_input(clip):
    frames, gt = clip
    with pytest.raises(ValueError, match="frames: need at least 2"):
        B.refine_sequence(frames[:1], gt[:0])
    with pytest.raises(ValueError, match=r"initial_rel_poses: expected shape \(29, 4, 4\)"):
        B.refine_sequence(frames, gt[:-1])
    nan = gt.copy()
    nan[3, 0, 3] = np.nan
    with pytest.raises(ValueError, match="initial_rel_poses: contains NaN"):
        B.refine_sequence(frames, nan)
    bad = list(frames)
    bad[2] = bad[2][:, :2]
    with pytest.raises(ValueError, match=r"frames\[2\]: expected an array of shape"):
        B.refine_sequence(bad, gt)
    with pytest.raises(ValueError, match="initial: expected a finite 4x4 pose, got None"):
        B.MapRefiner().refine(frames[0], frames[1], None)


def test_refine_modes_in_the_evaluation_pipeline(clip, tmp_path):
    """``--refine both`` reports the network and the refined network from ONE network run per pair;
    the refined entry equals refine_sequence of the network's poses."""
    from fourdrvo.eval.pipeline import evaluate_source, with_refinement

    frames, gt = clip
    init = noisy(gt, seed=2)
    calls = []

    class Replay:
        name = "net"

        def reset(self):
            pass

        def predict(self, seq, k, init_):
            calls.append(k)
            return PairPrediction(init[k])

    seq = SequenceData("clip", frames, gt).validate()
    assert [p.name for p in with_refinement(Replay(), "none")] == ["net"]
    assert [p.name for p in with_refinement(Replay(), "map")] == ["net+map"]
    with pytest.raises(ValueError, match="refine: expected one of none, map, both, got 'icp'"):
        with_refinement(Replay(), "icp")
    run = evaluate_source([seq], with_refinement(Replay(), "both"), tmp_path, plots=False, progress=False)
    assert sorted(calls) == sorted(list(range(len(gt))))          # the network ran once per pair
    table = json.loads((run / "table.json").read_text())
    assert set(table["methods"]) == {"net", "net+map"}
    P = np.loadtxt(run / "trajectories" / "clip" / "net+map.kitti").reshape(-1, 3, 4)
    rel_ref = B.refine_sequence(frames, init)
    P_ref = np.eye(4)
    for T in rel_ref:
        P_ref = P_ref @ T
    assert np.allclose(P[-1], P_ref[:3], atol=1e-6)
