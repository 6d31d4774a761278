"""Synthetic VoD-format generator: round trip through the reader, determinism, radar statistics,
and consistency of the radar points and the images with the true poses."""
import os

import cv2
import numpy as np
import pytest

from fourdrvo.data import vod
from fourdrvo.data.preprocess import fov_mask
from fourdrvo.data.synthetic import ClipSimulator, SynthConfig, generate_dataset
from fourdrvo.data.synthetic.scene import CLUTTER, GHOST, SIDELOBE
from fourdrvo.data.vod import VodReader
from fourdrvo.geometry import invert_pose, transform_points

SMALL = (484, 304)          # quarter resolution where the image size does not matter


@pytest.fixture(scope="module")
def small_set(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("synth"))
    cfg = SynthConfig(n_clips=2, n_frames=12, seed=3, image_size=SMALL, lidar_points=256)
    truths = generate_dataset(out, cfg, progress=False)
    return out, cfg, truths


def test_round_trip_ground_truth(small_set):
    out, cfg, truths = small_set
    r = VodReader(out)
    assert r.sequences() == ["synth_000", "synth_001"]
    assert r.sequences("train") == ["synth_000"] and r.sequences("test") == ["synth_001"]
    assert r.image_source == "lidar" and r.pose_source == "lidar"
    for t in truths:
        assert r.frame_ids(t.name) == t.frame_ids
        true_rel = invert_pose(t.T_odom_radar[:-1]) @ t.T_odom_radar[1:]
        np.testing.assert_allclose(r.relative_poses(t.name), true_rel, atol=1e-6)
        np.testing.assert_allclose(r.odom_radar_poses(t.name), t.T_odom_radar, atol=1e-6)
        np.testing.assert_allclose(r.trajectory(t.name), invert_pose(t.T_odom_radar[0])[None] @ t.T_odom_radar,
                                   atol=1e-6)
        assert r.missing_pose_frames(t.name) == []
    fid = truths[1].frame_ids[0]
    assert fid == 12                                     # ids continue across clips
    cal = r.calib(fid)
    # the rig is drawn per clip: the calib file carries that clip's extrinsics
    np.testing.assert_allclose(cal.T_cam_radar, ClipSimulator(cfg, 1, with_images=False).T_cam_radar, atol=1e-6)
    np.testing.assert_allclose(cal.K[0, 0], vod.VOD_P2[0, 0] * SMALL[0] / 1936)
    assert r.image_size(fid) == SMALL and r.image(fid).shape == (SMALL[1], SMALL[0], 3)
    pts = r.radar(fid)
    assert pts.dtype == np.float32 and pts.shape[1] == 7 and np.all(pts[:, 6] == 0)
    # both sensor folders are complete
    for sensor in ("radar", "lidar"):
        for sub, ext in (("velodyne", ".bin"), ("calib", ".txt"), ("image_2", ".jpg"), ("pose", ".json")):
            assert os.path.isfile(os.path.join(out, sensor, "training", sub, f"{fid:05d}{ext}"))
    lid = np.fromfile(os.path.join(out, "lidar", "training", "velodyne", f"{fid:05d}.bin"), np.float32)
    assert lid.size % 4 == 0 and lid.size // 4 == 256
    # all three pose lines exist and agree on the camera rotation
    rec = r.pose(fid)
    np.testing.assert_allclose(rec["mapToCamera"][2, :3], rec["odomToCamera"][2, :3], atol=1e-9)


def test_camera_height_and_tilt_like_vod(tmp_path, small_set):
    """Without randomisation the rig is VoD's exactly (calib = VoD's T_cam_radar, camera 1.30 m
    above the ground, tilted ~6 deg down); with it, heights and tilts stay car-like."""
    cfg = SynthConfig(n_clips=1, n_frames=3, seed=3, image_size=(160, 100), lidar_points=0, randomize=False)
    generate_dataset(str(tmp_path), cfg, progress=False)
    r = VodReader(str(tmp_path))
    np.testing.assert_allclose(r.calib(0).T_cam_radar, vod.VOD_T_CAM_RADAR, atol=1e-6)
    T = r.pose(0)["odomToCamera"]
    # VoD: odom z = -0.99 cam y + 0.12 cam z + 1.30 m (notes 1.4)
    assert abs(T[2, 3] - 1.30) < 0.05 and T[2, 1] < -0.98 and 0.08 < T[2, 2] < 0.16
    out, _, _ = small_set
    T = VodReader(out).pose(0)["odomToCamera"]
    assert 1.15 < T[2, 3] < 1.85 and T[2, 1] < -0.97 and 0.0 < T[2, 2] < 0.25


def test_deterministic_per_seed_and_across_workers(tmp_path, small_set):
    out, cfg, _ = small_set
    cfg1 = SynthConfig(n_clips=1, n_frames=12, seed=3, image_size=SMALL, lidar_points=256)
    a = str(tmp_path / "a")
    generate_dataset(a, cfg1, workers=2, progress=False)
    for rel in ("radar/training/velodyne/00005.bin", "lidar/training/image_2/00011.jpg",
                "radar/training/pose/00000.json", "radar/training/calib/00003.txt"):
        assert open(os.path.join(a, rel), "rb").read() == open(os.path.join(out, rel), "rb").read(), rel
    other = ClipSimulator(SynthConfig(n_clips=1, n_frames=12, seed=4, image_size=SMALL), 0, with_images=False)
    assert not np.array_equal(other.radar(5)[0], VodReader(out).radar(5))


def test_missing_start_poses_are_filled(tmp_path):
    cfg = SynthConfig(n_clips=1, n_frames=6, seed=1, image_size=(160, 100), missing_start_poses=2, lidar_points=0)
    truths = generate_dataset(str(tmp_path), cfg, progress=False)
    r = VodReader(str(tmp_path))
    with pytest.warns(UserWarning, match="2 of 6 frames have no pose"):
        P = r.odom_radar_poses("synth_000")
    np.testing.assert_allclose(P[0], truths[0].T_odom_radar[2], atol=1e-6)
    np.testing.assert_allclose(P[2:], truths[0].T_odom_radar[2:], atol=1e-6)


def _radar_stats(profile, seeds, n_frames=40):
    per_frame = {"n_fov": [], "r50": [], "r95": []}
    dyn, vr, rcs, kinds = [], [], [], []
    for seed in seeds:
        sim = ClipSimulator(SynthConfig(n_clips=1, n_frames=n_frames, seed=seed, profile=profile), 0,
                            with_images=False)
        for k in range(n_frames):
            pts, kind = sim.radar(k)
            r = np.linalg.norm(pts[:, :3], axis=1)
            per_frame["n_fov"].append(fov_mask(pts, sim.calib, vod.VOD_IMAGE_SIZE).sum())
            per_frame["r50"].append(np.median(r)); per_frame["r95"].append(np.percentile(r, 95))
            dyn.append(np.abs(pts[:, 5]) > 0.5); vr.append(pts[:, 4]); rcs.append(pts[:, 3]); kinds.append(kind)
            assert np.all(pts[:, 6] == 0)
    return ({k: np.array(v) for k, v in per_frame.items()}, np.concatenate(dyn), np.concatenate(vr),
            np.concatenate(rcs), np.concatenate(kinds))


def test_radar_statistics_vod_profile():
    """Ranges asserted (notes/model-and-data.md 1.2, VoD: 181-223 points after the FOV + |z| filter,
    range p50 18-34 m, p95 58-85 m, RCS -57..+51 dBsm, v_r -26..+19 m/s):
    points per frame after the filter in [150, 350]; clip medians of the per-frame range p50 in
    [18, 34] m and of p95 in [50, 90] m; RCS within [-57, 51] with a spread (std) of 5-15 dB; v_r
    within [-26, 19] m/s, std 0.8-6 m/s; dynamic share (|v_r_compensated| > 0.5 m/s) 2-20 %;
    ghosts and clutter 1-25 % of the points each, sidelobes 0.5-15 %."""
    pf, dyn, vr, rcs, kinds = _radar_stats("vod", seeds=(0, 1, 2))
    assert pf["n_fov"].min() >= 150 and pf["n_fov"].max() <= 350
    for chunk in np.split(pf["r50"], 3):
        assert 18.0 <= np.median(chunk) <= 34.0
    for chunk in np.split(pf["r95"], 3):
        assert 50.0 <= np.median(chunk) <= 90.0
    assert rcs.min() >= -57.0 and rcs.max() <= 51.0 and 5.0 <= rcs.std() <= 15.0
    assert vr.min() >= -26.0 and vr.max() <= 19.0 and 0.8 <= vr.std() <= 6.0
    assert 0.02 <= dyn.mean() <= 0.20
    ghost, clutter = np.mean(kinds == GHOST), np.mean(kinds == CLUTTER)
    assert 0.01 <= ghost <= 0.25 and 0.01 <= clutter <= 0.25
    assert 0.005 <= np.mean(kinds == SIDELOBE) <= 0.15


def test_radar_statistics_dense_profile():
    """The dense ("512-point", in-house-like) profile: 400-620 points per frame after the filter."""
    pf, *_ = _radar_stats("dense", seeds=(1,), n_frames=15)
    assert pf["n_fov"].min() >= 400 and pf["n_fov"].max() <= 620 and abs(np.mean(pf["n_fov"]) - 512) < 60


def _nn_median(a, b):
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return float(np.median(d.min(1)))


def test_radar_points_follow_the_true_motion(small_set):
    """Static points of frame k+1 warped by the ground truth land on frame k's surfaces better
    than warped by a wrong motion (the truth composed with 3 deg of yaw and 0.5 m sideways).
    Detections are drawn anew on the surfaces every scan, so single points do not repeat and
    sliding along a wall costs little: the comparison is of the plan view (x, y; the elevation is
    coarse), pooled over the clip's moving frame pairs."""
    from fourdrvo.geometry import euler_to_matrix, make_pose

    err = make_pose(euler_to_matrix(np.array([0.0, 0.0, np.deg2rad(3.0)])), np.array([0.0, 0.5, 0.0]))
    out, _, truths = small_set
    r = VodReader(out)
    for t in truths:
        rel = r.relative_poses(t.name)
        moving = np.flatnonzero(np.linalg.norm(rel[:, :3, 3], axis=1) > 0.2)
        assert len(moving) >= 3, t.name
        static = lambda p: p[(np.abs(p[:, 5]) < 0.3) & (np.linalg.norm(p[:, :3], axis=1) < 40)][:, :3]
        warped, wrong = [], []
        for k in moving:
            a = static(r.radar(t.frame_ids[k])).astype(np.float64)
            b = static(r.radar(t.frame_ids[k + 1])).astype(np.float64)
            flat = lambda x: x * np.array([1.0, 1.0, 0.0])
            warped.append(_nn_median(flat(transform_points(rel[k], b)), flat(a)))
            wrong.append(_nn_median(flat(transform_points(rel[k] @ err, b)), flat(a)))
        assert np.mean(warped) < 0.85 * np.mean(wrong), (t.name, np.mean(warped), np.mean(wrong))


def test_images_follow_the_true_motion(tmp_path):
    """The ground-plane homography from the true camera poses aligns image k+1 with image k
    better than no motion does (the camera branch sees the ego motion)."""
    cfg = SynthConfig(n_clips=1, n_frames=8, seed=2, image_size=SMALL, lidar_points=0)
    generate_dataset(str(tmp_path), cfg, progress=False)
    r = VodReader(str(tmp_path))
    ids = r.frame_ids("synth_000")
    rel = r.relative_poses("synth_000")
    k = int(np.argmax(np.linalg.norm(rel[:, :3, 3], axis=1)))
    assert np.linalg.norm(rel[k, :3, 3]) > 0.2
    K = r.calib(ids[k]).K
    W, H = SMALL
    poses = [r.pose(ids[k + i])["odomToCamera"] for i in (0, 1)]
    # four ground pixels of image k+1 (bottom band) -> ground points -> pixels of image k
    px2 = np.array([[0.3 * W, 0.85 * H], [0.7 * W, 0.85 * H], [0.7 * W, 0.97 * H], [0.3 * W, 0.97 * H]])
    rays = np.linalg.solve(K, np.concatenate([px2, np.ones((4, 1))], 1).T).T
    c2, R2 = poses[1][:3, 3], poses[1][:3, :3]
    d = rays @ R2.T
    X = c2[None] + (-c2[2] / d[:, 2])[:, None] * d
    xc1 = transform_points(invert_pose(poses[0]), X)
    px1 = (xc1 @ K.T)[:, :2] / (xc1 @ K.T)[:, 2:]
    Hm = cv2.getPerspectiveTransform(px2.astype(np.float32), px1.astype(np.float32))
    g1 = cv2.cvtColor(r.image(ids[k]), cv2.COLOR_RGB2GRAY).astype(np.float32)
    g2 = cv2.cvtColor(r.image(ids[k + 1]), cv2.COLOR_RGB2GRAY).astype(np.float32)
    warped = cv2.warpPerspective(g2, Hm, (W, H))
    band = np.zeros((H, W), bool)
    band[int(0.88 * H):int(0.96 * H), int(0.35 * W):int(0.65 * W)] = True
    err_gt = np.abs(warped - g1)[band].mean()
    err_id = np.abs(g2 - g1)[band].mean()
    assert err_gt < 0.7 * err_id, (err_gt, err_id)


def test_cli(tmp_path, capsys):
    from fourdrvo.cli import main
    rc = main(["synth", "--out", str(tmp_path), "--clips", "1", "--frames", "3", "--seed", "0",
               "--image-size", "160", "100", "--no-progress"])
    assert rc == 0
    assert "wrote 1 clips x 3 frames" in capsys.readouterr().out
    assert VodReader(str(tmp_path)).frame_ids("synth_000") == [0, 1, 2]


def test_split_fractions_choose_the_clips_of_each_split(tmp_path):
    """Training data needs no test split (the held-out test set is its own seed space)."""
    import json

    out = str(tmp_path / "d")
    generate_dataset(out, SynthConfig(n_clips=4, n_frames=2, seed=3, image_size=(64, 40), lidar_points=0,
                                      split=(0.75, 0.25, 0.0)), progress=False)
    with open(os.path.join(out, "clips", "split.json")) as f:
        split = json.load(f)
    assert split == {"train": ["synth_000", "synth_001", "synth_002"], "val": ["synth_003"], "test": []}
    assert VodReader(out).sequences("train") == split["train"]


@pytest.mark.parametrize("n, split, counts", [
    (120, (0.9, 0.1, 0.0), (108, 12, 0)),      # the bundle's training data
    (24, (0.6, 0.15, 0.25), (14, 4, 6)),
    (1, (0.0, 1.0, 0.0), (0, 1, 0)),           # a validation set of its own: every clip, however few
    (2, (0.0, 1.0, 0.0), (0, 2, 0)),
    (2, (0.6, 0.15, 0.25), (1, 0, 1)),         # from 2 clips on a test share gets one
    (3, (0.0, 0.5, 0.5), (0, 1, 2)),           # the shares never take more clips than there are
])
def test_split_counts(n, split, counts):
    table = SynthConfig(n_clips=n, n_frames=2, split=split).split_table()
    assert tuple(len(table[k]) for k in ("train", "val", "test")) == counts
    assert sum(table.values(), []) == SynthConfig(n_clips=n, n_frames=2).clip_names()
