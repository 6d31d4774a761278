"""Synthetic radar realism (issue 19): detections that do not repeat between scans, VoD-like
counts and ranges, per-clip rig randomisation that the VoD reader sees, the held-out test set and
its seed space, static frames that still see moving traffic, and ``fourdrvo synth`` output safety.
"""
import json
import os
import re

import numpy as np
import pytest

from fourdrvo.data import vod
from fourdrvo.data.preprocess import fov_mask
from fourdrvo.data.synthetic import ClipSimulator, SynthConfig, generate_dataset
from fourdrvo.data.synthetic.generate import TEST_SEED_BASE, load_clip_specs
from fourdrvo.data.synthetic.scene import MOVING_KINDS
from fourdrvo.data.synthetic.writer import MANIFEST
from fourdrvo.data.vod import VodReader

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TESTSET = os.path.join(ROOT, "configs", "synthetic_testset.json")
TINY = (160, 100)


def _crop(sim, pts):
    return pts[fov_mask(pts, sim.calib, vod.VOD_IMAGE_SIZE)]


def _nn_mean(a, b):
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return float(d.min(0).mean())


def test_consecutive_scans_do_not_repeat_points():
    """Under the TRUE pose, scan k+1's points are not re-measurements of scan k's.

    Threshold from the sensor model: if every detection of k+1 re-observed a scatterer of scan k,
    its distance to that scatterer would be the difference of two measurement errors, whose RMS is
    ``sqrt(2) * sqrt(sigma_r^2 + (r sigma_az)^2 + (r sigma_el)^2)`` at the point's range r (with
    the profile's noise levels), and the nearest neighbour is at most that far. The observed mean
    nearest-neighbour distance must exceed the mean of that bound over the points: detections are
    drawn anew on the surfaces, not picked from fixed scatterers. (A fixed-scatterer generator with
    this noise fails it: its NN distances sit below the bound.)"""
    sim = ClipSimulator(SynthConfig(n_clips=1, n_frames=40, seed=5), 0, with_images=False)
    rel = np.linalg.inv(sim.T_odom_radar[:-1]) @ sim.T_odom_radar[1:]
    p = sim.profile
    nn, bound = [], []
    for k in range(0, 38, 4):
        a = _crop(sim, sim.radar(k)[0])[:, :3].astype(np.float64)
        b = _crop(sim, sim.radar(k + 1)[0])[:, :3].astype(np.float64)
        b = b @ rel[k][:3, :3].T + rel[k][:3, 3]
        r = np.linalg.norm(b, axis=1)
        s_pos = np.sqrt(p.sigma_range ** 2 + (r * np.deg2rad(p.sigma_az_deg)) ** 2 + (r * np.deg2rad(p.sigma_el_deg)) ** 2)
        nn.append(_nn_mean(a, b))
        bound.append(float(np.mean(np.sqrt(2.0) * s_pos)))
    assert np.mean(nn) > np.mean(bound), (np.mean(nn), np.mean(bound))


def test_same_wall_returns_different_points_each_scan():
    """With the sensor standing still (a stop), two scans of the same static world still differ."""
    specs = load_clip_specs(TESTSET)
    spec = next(s for s in specs if "stop" in s.name)
    sim = ClipSimulator(SynthConfig(clip_specs=[spec]), 0, with_images=False)
    step = np.linalg.norm(np.diff(sim.T_odom_radar[:, :2, 3], axis=0), axis=1)   # planar: the body still bobs
    k = int(np.flatnonzero(step < 1e-4)[0])
    a, b = sim.radar(k)[0], sim.radar(k + 1)[0]
    static = lambda p: p[np.abs(p[:, 5]) < 0.3][:, :3].astype(np.float64)
    assert _nn_mean(static(a), static(b)) > 0.3


def test_static_frames_still_see_moving_traffic():
    """At a standstill the ego speed is 0, yet moving objects give non-zero radial velocities."""
    specs = load_clip_specs(TESTSET)
    spec = next(s for s in specs if "light" in s.name)
    sim = ClipSimulator(SynthConfig(clip_specs=[spec]), 0, with_images=False)
    step = np.linalg.norm(np.diff(sim.T_odom_radar[:, :2, 3], axis=0), axis=1)   # planar: the body still bobs
    still = np.flatnonzero(step < 1e-4)
    assert len(still) >= 30                                    # a long standstill (9 s at 10 Hz)
    moving_pts, moving_kind = 0, 0
    for k in still[::5]:
        pts, kind = sim.radar(int(k))
        moving_pts += int(np.sum(np.abs(pts[:, 4]) > 0.5))    # v_r itself: the sensor is at rest
        moving_kind += int(np.isin(kind, MOVING_KINDS).sum())
        assert np.abs(pts[~np.isin(kind, MOVING_KINDS), 5]).mean() < 1.0
    assert moving_pts > 0 and moving_kind > 0


def test_point_count_and_ranges_like_vod():
    """VoD (notes 1.2): ~180-300 points per scan after the camera-FOV / |z| <= 3 m crop; range
    p50 18-34 m and p95 58-85 m before it (three example frames of Delft streets). Asserted per
    clip (a city street and an old-town clip): crop count of every scan in [140, 360] with a clip
    mean in [180, 300], some detections beyond 60 m (the tail); pooled over both clips: median of
    the per-scan p50 in [16, 36] m and of p95 in [50, 92] m (old-town streets alone sit at ~15 m)."""
    p50, p95 = [], []
    for seed in (0, 7):
        sim = ClipSimulator(SynthConfig(n_clips=1, n_frames=30, seed=seed), 0, with_images=False)
        n, far = [], 0
        for k in range(30):
            pts = sim.radar(k)[0]
            r = np.linalg.norm(pts[:, :3], axis=1)
            n.append(len(_crop(sim, pts))); p50.append(np.median(r)); p95.append(np.percentile(r, 95))
            far += int(np.sum(r > 60))
        assert 140 <= min(n) and max(n) <= 360 and 180 <= np.mean(n) <= 300, (seed, min(n), max(n), np.mean(n))
        assert far > 0
    assert 16 <= np.median(p50) <= 36 and 50 <= np.median(p95) <= 92, (np.median(p50), np.median(p95))


def test_randomisation_varies_the_rig_and_the_reader_sees_it(tmp_path):
    """Two seeds give different extrinsics; each clip's calib files carry its rig, the reader's
    T_odom_radar equals the simulated radar pose, and clips/<name>.rig.json records the rig."""
    out = str(tmp_path / "d")
    cfg = SynthConfig(n_clips=2, n_frames=3, seed=11, image_size=TINY, lidar_points=0)
    truths = generate_dataset(out, cfg, progress=False)
    r = VodReader(out)
    T = [r.calib(t.frame_ids[0]).T_cam_radar for t in truths]
    assert np.abs(T[0] - T[1]).max() > 1e-3
    other = ClipSimulator(SynthConfig(n_clips=1, n_frames=3, seed=12), 0, with_images=False)
    assert np.abs(other.T_cam_radar - T[0]).max() > 1e-3
    for t, Tc in zip(truths, T):
        np.testing.assert_allclose(r.odom_radar_poses(t.name), t.T_odom_radar, atol=1e-6)
        rig = json.load(open(os.path.join(out, "clips", f"{t.name}.rig.json")))
        np.testing.assert_allclose(np.array(rig["T_cam_radar"]).reshape(4, 4), Tc, atol=1e-6)
        assert 0.0 <= rig["lever_arm"] <= 4.0
    levers = [json.load(open(os.path.join(out, "clips", f"{t.name}.rig.json")))["lever_arm"] for t in truths]
    assert levers[0] != levers[1]


def test_radar_velocity_includes_the_lever_arm():
    """The radar ahead of the rear axle moves sideways in a turn: v_r_compensated of static
    points stays ~0 only with the w x r term (here checked against the true pose differences)."""
    specs = load_clip_specs(TESTSET)
    spec = next(s for s in specs if "sharp" in s.name)
    sim = ClipSimulator(SynthConfig(clip_specs=[spec]), 0, with_images=False)
    P = sim.T_odom_radar
    v_fd = (P[2:, :3, 3] - P[:-2, :3, 3]) / 0.2                 # central differences of the radar position
    err = np.linalg.norm(v_fd - sim.v_radar_world[1:-1], axis=1)
    assert np.median(err) < 0.05 and sim.rig.lever_arm > 0.3


def test_testset_is_held_out_and_covers_the_manoeuvres():
    specs = load_clip_specs(TESTSET)
    assert len(specs) >= 10 and all(s.n_frames >= 200 for s in specs)
    assert all(s.seed >= TEST_SEED_BASE for s in specs) and len({s.seed for s in specs}) == len(specs)
    with pytest.raises(ValueError, match="test-set seed space"):
        SynthConfig(seed=TEST_SEED_BASE + 1)
    SynthConfig(seed=TEST_SEED_BASE + 1, allow_test_seeds=True)
    kinds = {"straight": 0, "left": 0, "right": 0, "stop": 0}
    for s in specs:
        turns = [i["angle_deg"] for i in s.script if i["kind"] == "turn"]
        kinds["left"] += any(a > 0 for a in turns)
        kinds["right"] += any(a < 0 for a in turns)
        kinds["straight"] += not turns
        kinds["stop"] += any(i["kind"] == "stop" for i in s.script)
    assert all(v >= 2 for v in kinds.values()), kinds


def test_testset_trajectories_follow_their_script():
    """The left-turn clip turns left by ~90 deg, the straight one barely turns."""
    from fourdrvo.geometry import matrix_to_euler

    specs = {s.name: s for s in load_clip_specs(TESTSET)}
    yaw = {}
    for name in ("test_00_straight", "test_02_left_turn", "test_03_right_turn"):
        sim = ClipSimulator(SynthConfig(clip_specs=[specs[name]]), 0, with_images=False)
        rel = np.linalg.inv(sim.T_odom_radar[0]) @ sim.T_odom_radar[-1]
        yaw[name] = np.degrees(matrix_to_euler(rel[:3, :3])[2])
    assert abs(yaw["test_00_straight"]) < 5
    assert 75 < yaw["test_02_left_turn"] < 105 and -105 < yaw["test_03_right_turn"] < -75, yaw


# ---------------------------------------------------------------------------------------------
# output safety (issue 15 item 6)
def _synth(args):
    from fourdrvo.cli import main
    return main(["synth", "--clips", "1", "--frames", "2", "--image-size", "160", "100", "--lidar-points", "0",
                 "--no-progress"] + args)


def test_synth_refuses_a_non_empty_folder(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("precious")
    assert _synth(["--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert _synth(["--out", str(out), "--overwrite"]) == 2          # no manifest: not ours
    assert (out / "notes.txt").read_text() == "precious" and sorted(os.listdir(out)) == ["notes.txt"]


def test_synth_overwrite_removes_only_its_own_files(tmp_path, capsys):
    out = tmp_path / "ds"
    assert _synth(["--out", str(out), "--seed", "1"]) == 0
    man = json.load(open(out / MANIFEST))
    assert man["complete"] is True
    on_disk = sorted(os.path.relpath(os.path.join(d, f), out).replace(os.sep, "/")
                     for d, _, fs in os.walk(out) for f in fs)
    assert on_disk == sorted(man["files"])                           # the manifest lists every file
    before = open(out / "radar/training/velodyne/00000.bin", "rb").read()
    assert _synth(["--out", str(out), "--seed", "1"]) == 2           # refused without --overwrite
    assert _synth(["--out", str(out), "--seed", "2", "--overwrite"]) == 0
    assert open(out / "radar/training/velodyne/00000.bin", "rb").read() != before
    # a user file inside: refused, nothing removed
    (out / "clips" / "my_clip.txt").write_text("00000\n")
    assert _synth(["--out", str(out), "--seed", "3", "--overwrite"]) == 2
    assert "did not write" in capsys.readouterr().err
    assert (out / "clips" / "my_clip.txt").exists() and (out / "radar/training/velodyne/00001.bin").exists()
    # a smaller dataset replacing a larger one leaves no stale frames
    os.remove(out / "clips" / "my_clip.txt")
    from fourdrvo.cli import main
    assert main(["synth", "--clips", "2", "--frames", "2", "--image-size", "160", "100", "--lidar-points", "0",
                 "--no-progress", "--out", str(out), "--overwrite"]) == 0
    assert _synth(["--out", str(out), "--overwrite"]) == 0
    assert not (out / "radar/training/velodyne/00003.bin").exists()
    assert VodReader(str(out)).sequences() == ["synth_000"]


def test_synth_writes_a_seeds_file_as_a_test_split(tmp_path):
    spec = {"clips": [{"name": "held_out_a", "seed": TEST_SEED_BASE + 99, "frames": 3, "scene": "campus",
                       "script": [{"kind": "turn", "angle_deg": -30, "radius": 10, "speed": 3.0}]}]}
    path = tmp_path / "seeds.json"
    path.write_text(json.dumps(spec))
    out = tmp_path / "ds"
    assert _synth(["--out", str(out), "--testset", str(path)]) == 0
    r = VodReader(str(out))
    assert r.sequences("test") == ["held_out_a"] and r.sequences("train") == []
    assert json.load(open(out / "clips" / "held_out_a.rig.json"))["scene_type"] == "campus"
    spec["clips"][0]["seed"] = 5                                  # a training-space seed: refused
    path.write_text(json.dumps(spec))
    with pytest.raises(ValueError, match="below TEST_SEED_BASE"):
        load_clip_specs(str(path))


def _calibration_script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("radar_realism", os.path.join(ROOT, "benchmarks", "radar_realism.py"))
    rr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rr)
    return rr


def test_calibration_targets_are_the_papers_table():
    """The calibration script's published means are the means of its per-sequence VoD table (both
    transcribed from 4DRVO-Net's Table I)."""
    rr = _calibration_script()
    assert set(rr.PUBLISHED) == set(rr.PUBLISHED_PER_SEQUENCE) == set(rr.METHODS)
    for m, per_seq in rr.PUBLISHED_PER_SEQUENCE.items():
        assert len(per_seq) == len(rr.VOD_SEQUENCES)
        assert np.allclose(np.mean(per_seq, axis=0), rr.PUBLISHED[m], atol=0.006), m




@pytest.mark.parametrize("field, value, why", [
    ("sigma_az_deg", -1.0, "must be >= 0"), ("patch_m", 0.0, "must be > 0"), ("clutter_frac", 1.5, "within [0, 1]"),
    ("max_range", float("nan"), "finite number"), ("n_fov", (300, 200), "0 <= low <= high"),
    ("n_fov", (1.5, 3), "two integers"), ("el_fov_deg", 95.0, "must be < 90"), ("az_fov_deg", 200.0, "must be <= 180")])
def test_a_radar_profile_names_the_field_it_cannot_use(field, value, why):
    from dataclasses import replace

    from fourdrvo.data.synthetic.radar import PROFILES

    with pytest.raises(ValueError, match=f"radar profile 'vod': {field} .*{re.escape(why)}"):
        replace(PROFILES["vod"], **{field: value})


def test_per_clip_noise_keeps_shares_within_one():
    from dataclasses import replace

    from fourdrvo.data.synthetic.generate import random_noise_profile
    from fourdrvo.data.synthetic.radar import PROFILES

    base = replace(PROFILES["vod"], clutter_frac=0.9, ghost_frac=0.9, sidelobe_frac=0.9, el_outlier_frac=0.9)
    for seed in range(20):
        p = random_noise_profile(np.random.default_rng(seed), base)
        assert max(p.clutter_frac, p.ghost_frac, p.sidelobe_frac, p.el_outlier_frac) <= 1.0


def test_calibration_script_refuses_a_bad_override_in_one_line(capsys, monkeypatch):
    rr = _calibration_script()
    monkeypatch.setattr("sys.argv", ["radar_realism.py", "--set", "sigma_az_deg=-1"])
    assert rr.main() == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "sigma_az_deg must be >= 0" in err

def test_calibration_diagnostics_flat_neighbourhoods_and_per_frame_errors():
    """The script's diagnostics: a floor is flat and a tall wall is not (what a plane covariance sees),
    and per-pair errors split into yaw, tilt and translation."""
    rr = _calibration_script()
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(0, 10, 200), rng.uniform(0, 10, 200), rng.normal(0, 0.01, 200)]
    wall = np.c_[rng.uniform(0, 10, 200), rng.normal(5, 0.01, 200), rng.uniform(0, 10, 200)]
    assert rr._flat_share(floor) == 1.0 and rr._flat_share(wall) == 0.0
    assert np.isnan(rr._flat_share(floor[:5]))

    def pose(yaw_deg, roll_deg=0.0, t=(0.0, 0.0, 0.0)):
        y, r = np.deg2rad(yaw_deg), np.deg2rad(roll_deg)
        Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
        Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
        T = np.eye(4); T[:3, :3] = Rz @ Rx; T[:3, 3] = t
        return T

    true = np.stack([pose(1.0, t=(0.4, 0, 0)), pose(179.5, t=(0.4, 0, 0))])
    est = np.stack([pose(3.0, t=(0.4, 0.3, 0)), pose(-179.5, roll_deg=2.0, t=(0.4, 0, 0))])
    yaw, tilt, trans = rr.per_frame_errors(true, est)
    assert yaw == pytest.approx(1.5)          # 2 deg, and 1 deg across the +-180 wrap
    assert tilt == pytest.approx(1.0)         # the roll of the second pair only
    assert trans == pytest.approx(0.15, abs=1e-3)

# ---- the calibration mechanisms of the radar model (each does what its profile field says)

def _one_face(kind, hedge=False, a=(10.0, -5.0), b=(10.0, 5.0), z1=6.0):
    """One vertical face facing a sensor at the origin (level frame), as radar._faces builds them."""
    from fourdrvo.data.synthetic.radar import _Faces

    A, B = np.array([a]), np.array([b])
    return _Faces(A, B, np.zeros(1), np.full(1, z1), np.array([kind]), np.zeros((1, 2)), np.zeros(1),
                  0.5 * (A + B), np.zeros((1, 2)), np.array([hedge]))


def test_height_spread_pulls_heights_to_the_band_centroid_in_view():
    """height_spread 0: every facade candidate sits at the centroid of the band the sensor sees at
    its range (sensor 0.5 m up, +-16 deg: 0 m to 0.5 + r tan 16 deg); 0.5: half-way between that
    and its own height, drawn from the same random stream (the knob consumes no randomness)."""
    from fourdrvo.data.synthetic.radar import _sample_candidates
    from fourdrvo.data.synthetic.scene import FACADE

    f = _one_face(FACADE)
    draw = lambda hs: _sample_candidates(f, np.random.default_rng(3), 1.0, 0.0, 1.5, height_spread=hs, sensor_z=0.5,
                                         el_fov_deg=16.0)[0]
    own, half, flat = draw(1.0), draw(0.5), draw(0.0)
    assert len(own) > 50 and np.array_equal(own[:, :2], flat[:, :2])
    top = np.minimum(6.0, 0.5 + np.hypot(own[:, 0], own[:, 1]) * np.tan(np.deg2rad(16.0)))
    zc = 0.5 * top
    assert np.allclose(flat[:, 2], zc)
    assert np.allclose(half[:, 2] - zc, 0.5 * (own[:, 2] - zc))
    assert np.std(own[:, 2] - zc) > 0.5                    # without the knob heights fill the band


def test_foliage_depth_spreads_hedges_and_crowns_into_a_volume():
    """foliage_depth d: a hedge's candidates fill a slab of depth d around its line (a plain fence
    stays on its line); a tree's candidates above the crown base fill a disc of radius d around the
    trunk, those below stay on the trunk."""
    from fourdrvo.data.synthetic.radar import _CROWN_BASE, _sample_candidates
    from fourdrvo.data.synthetic.scene import FENCE, TREE

    d = 1.2
    for hedge in (True, False):
        p = _sample_candidates(_one_face(FENCE, hedge=hedge, z1=1.4), np.random.default_rng(4), 1.0, 0.0,
                               foliage_depth=d)[0]
        off = np.abs(p[:, 0] - 10.0)                       # distance from the line x = 10
        if hedge:
            assert off.max() <= d / 2 + 1e-9 and off.max() > 0.4 * d and np.mean(off) > 0.15 * d
        else:
            assert off.max() < 1e-9
    trunk = _one_face(TREE, a=(15.0, -0.2), b=(15.0, 0.2), z1=2.6)
    p = _sample_candidates(trunk, np.random.default_rng(5), 4.0, 0.0, foliage_depth=d)[0]
    crown = p[:, 2] > _CROWN_BASE
    rad = np.hypot(p[:, 0] - 15.0, p[:, 1])
    assert crown.sum() >= 3 and (~crown).sum() >= 3
    assert rad[crown].max() <= d + 1e-9 and rad[crown].max() > 0.3 * d
    assert np.abs(p[~crown, 0] - 15.0).max() < 1e-9


def test_specular_scale_scales_the_specular_lobe():
    """specular_scale s: a facade candidate's RCS changes by (s - 1) * 18 dB * exp(-(inc / 5 deg)^2)
    (the facade's lobe), same positions and draws; a candidate at grazing incidence keeps its RCS."""
    from fourdrvo.data.synthetic.radar import _sample_candidates
    from fourdrvo.data.synthetic.scene import FACADE

    f = _one_face(FACADE)
    p1, _, _, r1, _ = _sample_candidates(f, np.random.default_rng(6), 1.0, 0.0, specular_scale=1.0)
    p2, _, _, r2, _ = _sample_candidates(f, np.random.default_rng(6), 1.0, 0.0, specular_scale=2.0)
    assert np.array_equal(p1, p2)
    inc = np.degrees(np.arctan2(np.abs(p1[:, 1]), p1[:, 0]))   # the wall x = 10 faces the origin
    assert np.allclose(r2 - r1, 18.0 * np.exp(-(inc / 5.0) ** 2))
    assert (inc < 2.0).any() and (inc > 20.0).any()


def test_patch_fading_changes_which_patches_consecutive_scans_see_and_is_inert_when_off():
    """patch_fading_db f: one fading draw per patch_m of a face and scan, so consecutive scans
    light different patches of the same surfaces: under the true pose (noise off) a scan's points
    lie farther from the previous scan's; f = 0 leaves the scan and the random stream as they
    were, whatever patch_m is."""
    from dataclasses import replace

    from scipy.spatial import cKDTree

    from fourdrvo.data.synthetic.radar import simulate_scan
    from fourdrvo.geometry import invert_pose

    sim = ClipSimulator(SynthConfig(n_clips=1, n_frames=12, seed=4), 0, with_images=False)

    def scan(profile, k):
        return simulate_scan(sim.scene, sim.T_odom_radar[k], sim.v_radar_world[k], float(sim.traj.times[k]),
                             int(sim.n_target[k]), np.random.default_rng(11 + k), profile, sim.calib,
                             sim.cfg.image_size)[0][:, :3].astype(np.float64)

    base = replace(sim.profile, clutter_frac=0.0, ghost_frac=0.0, sidelobe_frac=0.0, cluster_mean=0.0,
                   sigma_range=0.0, sigma_az_deg=0.0, sigma_el_deg=0.0, el_outlier_frac=0.0)
    assert np.array_equal(scan(base, 3), scan(replace(base, patch_m=7.0), 3))

    def scan_to_scan(profile):
        d = []
        for k in range(0, 10, 2):
            rel = invert_pose(sim.T_odom_radar[k]) @ sim.T_odom_radar[k + 1]
            d.append(cKDTree(scan(profile, k)).query(scan(profile, k + 1) @ rel[:3, :3].T + rel[:3, 3])[0].mean())
        return float(np.mean(d))

    plain, faded = scan_to_scan(base), scan_to_scan(replace(base, patch_fading_db=15.0, patch_m=2.5))
    assert faded > 1.5 * plain, (plain, faded)


def test_cluster_mean_adds_angle_peaks_at_the_same_range_and_doppler():
    """cluster_mean m, noise off: detections come in groups of one range and one radial velocity
    (the true return and its angle peaks), about 1 + m per group, spread in azimuth by about
    cluster_spread_deg; the scan's count stays near the budget of the same scan without them."""
    from dataclasses import replace

    sim = ClipSimulator(SynthConfig(n_clips=1, n_frames=3, seed=2), 0, with_images=False)
    quiet = replace(sim.profile, sigma_range=0.0, sigma_az_deg=0.0, sigma_el_deg=0.0, el_outlier_frac=0.0,
                    sigma_vr=0.0, clutter_frac=0.0, ghost_frac=0.0, sidelobe_frac=0.0)
    from fourdrvo.data.synthetic.radar import simulate_scan

    def scan(profile):
        return simulate_scan(sim.scene, sim.T_odom_radar[1], sim.v_radar_world[1], float(sim.traj.times[1]),
                             int(sim.n_target[1]), np.random.default_rng(9), profile, sim.calib, sim.cfg.image_size)[0]

    plain = scan(replace(quiet, cluster_mean=0.0))
    clus = scan(replace(quiet, cluster_mean=2.0, cluster_spread_deg=1.5))
    key = lambda pts: np.round(np.linalg.norm(pts[:, :3].astype(np.float64), axis=1), 3) * 1e4 + np.round(pts[:, 4], 2)
    _, inv, size = np.unique(key(clus), return_inverse=True, return_counts=True)
    assert 2.4 <= size.mean() <= 3.6, size.mean()
    _, size0 = np.unique(key(plain), return_counts=True)
    assert size0.mean() < 1.1
    assert 0.8 * len(plain) <= len(clus) <= 1.2 * len(plain), (len(plain), len(clus))
    az = np.degrees(np.arctan2(clus[:, 1], clus[:, 0]))
    dev = np.concatenate([az[inv == g] - az[inv == g].mean() for g in np.flatnonzero(size >= 3)])
    spread = dev.std() * np.sqrt(3.0 / 2.0)                 # groups of ~3: the spread of offsets about their mean
    assert 0.9 <= spread <= 2.2, spread


def test_snr_angle_exponent_scales_each_detections_angle_noise():
    """_measure's angle_scale multiplies each point's azimuth and elevation noise (range noise
    unchanged); snr_angle_exponent e > 0 changes a scan (which detections pass the camera field of
    view depends on the noise, as on the sensor) and keeps its size."""
    from dataclasses import replace

    from fourdrvo.data.synthetic.radar import _measure, simulate_scan

    sim = ClipSimulator(SynthConfig(n_clips=1, n_frames=3, seed=6), 0, with_images=False)
    prof = replace(sim.profile, el_outlier_frac=0.0)
    pts = np.tile([[20.0, 0.0, 0.0]], (4000, 1))

    def spread(scale):
        m = _measure(pts, np.random.default_rng(0), prof, np.full(len(pts), scale))
        r = np.linalg.norm(m, axis=1)
        return float(np.arctan2(m[:, 1], m[:, 0]).std()), float(np.arcsin(m[:, 2] / r).std()), r

    (a1, e1, r1), (a4, e4, r4) = spread(1.0), spread(4.0)
    assert a4 == pytest.approx(4 * a1, rel=1e-6) and e4 == pytest.approx(4 * e1, rel=1e-6)
    assert a1 == pytest.approx(np.deg2rad(prof.sigma_az_deg), rel=0.05)
    np.testing.assert_allclose(r1, r4)

    def scan(profile):
        return simulate_scan(sim.scene, sim.T_odom_radar[1], sim.v_radar_world[1], float(sim.traj.times[1]),
                             int(sim.n_target[1]), np.random.default_rng(3), profile, sim.calib,
                             sim.cfg.image_size)[0]

    p0, p1 = scan(prof), scan(replace(prof, snr_angle_exponent=1.0))
    assert abs(len(p1) - len(p0)) <= 0.05 * len(p0)
    assert not (len(p0) == len(p1) and np.allclose(p0, p1))
