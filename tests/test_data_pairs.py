"""Frame-pair dataset: shapes, dtypes, filtering, sampling, augmentation consistency, collate,
DataLoader workers."""
import os
import struct

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from fourdrvo.data.pairs import NoPointsError, RadarPairDataset, collate_pairs
from fourdrvo.data.synthetic import SynthConfig, generate_dataset
from fourdrvo.data.preprocess import fov_mask
from fourdrvo.data.vod import VOD_P2, VOD_T_CAM_RADAR, VodReader
from fourdrvo.geometry import euler_t_from_pose, euler_to_matrix, invert_pose, make_pose, pose_from_euler_t, \
    transform_points
from fourdrvo.data.synthetic.writer import format_calib, format_pose


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("pairs"))
    generate_dataset(out, SynthConfig(n_clips=2, n_frames=5, seed=7, image_size=(484, 304), lidar_points=0),
                     progress=False)
    return out


def test_sample_keys_shapes_dtypes(synth_root):
    ds = RadarPairDataset(synth_root, num_points=256, image_size=(640, 400))
    assert len(ds) == 8                                   # 2 clips x (5 - 1) pairs, never across clips
    s = ds[5]
    assert s["sequence"] == "synth_001" and (s["frame1"], s["frame2"]) == (6, 7) and s["index"] == 5
    shapes = {"pc1": (256, 5), "pc2": (256, 5), "img1": (3, 400, 640), "img2": (3, 400, 640), "K": (3, 3),
              "T_cam_radar": (4, 4), "T_cam_radar2": (4, 4), "T_gt": (4, 4), "euler_gt": (3,), "t_gt": (3,),
              "n1": (), "n2": ()}
    for k, shp in shapes.items():
        assert tuple(s[k].shape) == shp, k
        assert s[k].dtype == (torch.int64 if k in ("n1", "n2") else torch.float32), k
    assert 0.0 <= s["img1"].min() and s["img1"].max() <= 1.0 and s["img1"].std() > 0.05
    # K scaled from the 484 x 304 image to 640 x 400
    fx = VOD_P2[0, 0] * 484 / 1936 * 640 / 484
    np.testing.assert_allclose(s["K"][0, 0].item(), fx, rtol=1e-6)
    np.testing.assert_allclose(s["K"][1, 2].item(), VOD_P2[1, 2] * 400 / 1216, rtol=1e-6)
    torch.testing.assert_close(s["T_cam_radar"], s["T_cam_radar2"])
    # ground truth = the reader's, in all three forms
    rel = VodReader(synth_root).relative_poses("synth_001")[1]
    np.testing.assert_allclose(s["T_gt"].numpy(), rel, atol=1e-5)
    np.testing.assert_allclose(pose_from_euler_t(s["euler_gt"].double(), s["t_gt"].double()).numpy(), rel, atol=1e-5)
    # features = (x, y, z, v_r, RCS) of filtered points: every point is a row of the raw scan
    raw = VodReader(synth_root).radar(6)
    feats = raw[:, [0, 1, 2, 4, 3]]
    pc1 = s["pc1"].numpy()
    assert all(np.any(np.all(feats == p, axis=1)) for p in pc1)
    cal = VodReader(synth_root).calib(6)            # the clip's own (randomised) rig
    assert fov_mask(pc1, cal, (484, 304)).all()
    assert s["n1"].item() == fov_mask(raw, cal, (484, 304)).sum()


def test_eval_sampling_is_deterministic_and_duplicates_when_short(synth_root):
    a = RadarPairDataset(synth_root, num_points=64, image=False, seed=3)
    b = RadarPairDataset(synth_root, num_points=64, image=False, seed=3)
    torch.testing.assert_close(a[2]["pc1"], b[2]["pc1"])
    torch.testing.assert_close(a[2]["pc1"], a[2]["pc1"])
    assert "img1" not in a[2]
    s = a[2]
    assert len(np.unique(s["pc1"].numpy(), axis=0)) == 64          # fewer wanted: no repeats
    big = RadarPairDataset(synth_root, num_points=1024, image=False)[2]
    n1 = big["n1"].item()
    assert n1 < 1024 and len(np.unique(big["pc1"].numpy(), axis=0)) == n1   # all points, then duplicates


def test_train_sampling_varies(synth_root):
    ds = RadarPairDataset(synth_root, num_points=64, image=False, train=True, aug_rot_deg=(0.5, 0.5, 3.0))
    assert ds.augment
    torch.manual_seed(0)
    x = ds[0]
    y = ds[0]
    assert not torch.equal(x["pc1"], y["pc1"])
    assert not torch.equal(x["T_gt"], y["T_gt"])
    torch.manual_seed(0)
    torch.testing.assert_close(ds[0]["pc1"], x["pc1"])                # reproducible under a torch seed


def _write_consistent_pair(root, T_gt, n=150, seed=0):
    """Frame k+1 holds exactly frame k's static points seen from the moved sensor (no noise),
    written byte by byte in the VoD format."""
    rng = np.random.default_rng(seed)
    p1 = np.stack([rng.uniform(8, 40, n), rng.uniform(-3, 3, n), rng.uniform(-1, 1.5, n)], 1)
    p2 = transform_points(invert_pose(T_gt), p1)
    for sub in ("velodyne", "calib", "pose"):
        os.makedirs(os.path.join(root, "radar", "training", sub), exist_ok=True)
    os.makedirs(os.path.join(root, "clips"), exist_ok=True)
    T_or1 = make_pose(euler_to_matrix(np.array([0.0, 0.0, 0.3])), np.array([5.0, 2.0, 0.5]))
    for fid, pts, T_or in ((0, p1, T_or1), (1, p2, T_or1 @ T_gt)):
        rows = np.zeros((n, 7), np.float32)
        rows[:, :3] = pts
        rows[:, 3] = rng.normal(0, 5, n)
        rows[:, 4] = np.arange(n)                       # v_r used as a point id
        rows.astype("<f4").tofile(os.path.join(root, "radar", "training", "velodyne", f"{fid:05d}.bin"))
        with open(os.path.join(root, "radar", "training", "calib", f"{fid:05d}.txt"), "w") as f:
            f.write(format_calib(VOD_P2, VOD_T_CAM_RADAR))
        T_oc = T_or @ invert_pose(VOD_T_CAM_RADAR)
        with open(os.path.join(root, "radar", "training", "pose", f"{fid:05d}.json"), "w") as f:
            f.write(format_pose(T_oc, T_oc, T_oc))
    with open(os.path.join(root, "clips", "c.txt"), "w") as f:
        f.write("00000\n00001\n")
    return p1


@pytest.mark.parametrize("augment", [False, True])
def test_ground_truth_warps_frame2_onto_frame1(tmp_path, augment):
    T_gt = pose_from_euler_t(np.deg2rad(np.array([0.3, -0.5, 4.0])), np.array([1.2, 0.3, 0.05]))
    _write_consistent_pair(str(tmp_path), T_gt)
    ds = RadarPairDataset(str(tmp_path), num_points=128, image=False, train=augment,
                          aug_rot_deg=(2.0, 2.0, 8.0), aug_trans=(1.0, 1.0, 0.3))
    for trial in range(5):
        s = ds[0]
        T = s["T_gt"].double().numpy()
        if augment:
            assert not np.allclose(T, T_gt, atol=1e-3)             # the augmentation did move pc2
        else:
            np.testing.assert_allclose(T, T_gt, atol=1e-6)
        pc1, pc2 = s["pc1"].double().numpy(), s["pc2"].double().numpy()
        ids1 = {int(i): p for i, p in zip(pc1[:, 3], pc1[:, :3])}
        warped = transform_points(T, pc2[:, :3])
        common = [(ids1[int(i)], w) for i, w in zip(pc2[:, 3], warped) if int(i) in ids1]
        assert len(common) > 20
        a, b = np.array([c[0] for c in common]), np.array([c[1] for c in common])
        np.testing.assert_allclose(b, a, atol=1e-4)
        e, t = euler_t_from_pose(T)
        np.testing.assert_allclose(s["euler_gt"].double().numpy(), e, atol=1e-6)
        np.testing.assert_allclose(s["t_gt"].double().numpy(), t, atol=1e-5)
        # pc2 still projects where it did: T_cam_radar2 undoes the augmentation, i.e. camera k+1
        # sees the point at T_cam_radar @ inv(T_gt_true) @ p1, whatever T_aug was
        T2 = s["T_cam_radar2"].double().numpy()
        cam2 = transform_points(T2, pc2[:, :3])
        np.testing.assert_allclose(cam2, transform_points(VOD_T_CAM_RADAR @ invert_pose(T_gt), warped), atol=1e-4)


def test_pairs_that_stand_are_not_augmented_under_aug_still_m(tmp_path):
    """aug_still_m: a pair moving less than it per frame keeps its true pose and points (a standing
    car does not turn); one moving more is augmented as without the option; 0 (default) augments
    every pair."""
    T_gt = pose_from_euler_t(np.deg2rad(np.array([0.3, -0.5, 4.0])), np.array([1.2, 0.3, 0.05]))   # 1.24 m
    _write_consistent_pair(str(tmp_path), T_gt)
    kw = dict(num_points=128, image=False, train=True, aug_rot_deg=(2.0, 2.0, 8.0))
    held = RadarPairDataset(str(tmp_path), aug_still_m=2.0, **kw)
    moving = RadarPairDataset(str(tmp_path), aug_still_m=1.0, **kw)
    default = RadarPairDataset(str(tmp_path), **kw)
    assert default.aug_still_m == 0.0
    for trial in range(3):
        torch.manual_seed(trial)
        h = held[0]
        torch.manual_seed(trial)
        m = moving[0]
        torch.manual_seed(trial)
        d = default[0]
        np.testing.assert_allclose(h["T_gt"].double().numpy(), T_gt, atol=1e-6)
        assert not np.allclose(m["T_gt"].double().numpy(), T_gt, atol=1e-3)
        # the same draw as without the option, points included
        assert torch.equal(m["T_gt"], d["T_gt"]) and torch.equal(m["pc2"], d["pc2"])
        assert torch.equal(h["pc1"], d["pc1"]) and not torch.equal(h["pc2"], d["pc2"])
    for bad in (-0.1, float("nan"), True):
        with pytest.raises(ValueError, match="aug_still_m"):
            RadarPairDataset(str(tmp_path), aug_still_m=bad, **kw)


def test_a_pair_played_backwards_under_aug_reverse(tmp_path):
    """aug_reverse: frame k+1 comes first, the target is the inverse motion, v_r of both frames is
    negated (time reversed), and the rotation augmentation still holds the warp; 0 (default) gives
    exactly the pairs of before."""
    T_gt = pose_from_euler_t(np.deg2rad(np.array([0.3, -0.5, 4.0])), np.array([1.2, 0.3, 0.05]))
    _write_consistent_pair(str(tmp_path), T_gt)
    kw = dict(num_points=128, image=False, train=True)
    plain = RadarPairDataset(str(tmp_path), aug_rot_deg=(0.0, 0.0, 0.0), aug_reverse=1.0, **kw)
    s = plain[0]
    np.testing.assert_allclose(s["T_gt"].double().numpy(), invert_pose(T_gt), atol=1e-6)
    assert (s["pc1"][:, 3] <= 0).all() and (s["pc2"][:, 3] <= 0).all() and (s["pc1"][:, 3] < 0).any()
    assert (s["frame1"], s["frame2"]) == (1, 0)
    rotated = RadarPairDataset(str(tmp_path), aug_rot_deg=(2.0, 2.0, 8.0), aug_reverse=1.0, **kw)
    for trial in range(3):
        s = rotated[0]
        T = s["T_gt"].double().numpy()
        pc1, pc2 = s["pc1"].double().numpy(), s["pc2"].double().numpy()
        ids1 = {int(i): p for i, p in zip(pc1[:, 3], pc1[:, :3])}
        warped = transform_points(T, pc2[:, :3])
        common = [(ids1[int(i)], w) for i, w in zip(pc2[:, 3], warped) if int(i) in ids1]
        assert len(common) > 20
        np.testing.assert_allclose(np.array([c[1] for c in common]), np.array([c[0] for c in common]), atol=1e-4)
    half = RadarPairDataset(str(tmp_path), aug_rot_deg=(0.0, 0.0, 0.0), aug_reverse=0.5, **kw)
    firsts = set()
    for trial in range(40):
        firsts.add(half[0]["frame1"])
    assert firsts == {0, 1}
    off = RadarPairDataset(str(tmp_path), aug_rot_deg=(2.0, 2.0, 8.0), **kw)
    assert off.aug_reverse == 0.0
    zero = RadarPairDataset(str(tmp_path), aug_rot_deg=(2.0, 2.0, 8.0), aug_reverse=0.0, **kw)
    for trial in range(3):
        torch.manual_seed(trial)
        a = off[0]
        torch.manual_seed(trial)
        b = zero[0]
        assert torch.equal(a["T_gt"], b["T_gt"]) and torch.equal(a["pc1"], b["pc1"]) and torch.equal(a["pc2"], b["pc2"])
    for bad in (-0.1, 1.5, float("nan"), True, "0.5"):
        with pytest.raises(ValueError, match="aug_reverse"):
            RadarPairDataset(str(tmp_path), aug_reverse=bad, **kw)


def test_a_rotation_keeps_the_translation_that_the_doppler_measures_and_a_shift_does_not(synth_root):
    """v_r is kept under the augmentation, so only a motion that v_r still describes is a valid
    one: a rotation of frame k+1 about the radar keeps the translation; a translation
    augmentation (aug_trans > 0) would teach the network that Doppler says nothing about it."""
    from fourdrvo.baselines.doppler import fit_ego_velocity

    plain = RadarPairDataset(synth_root, num_points=256, image=False, train=False, augment=False)
    rotated = RadarPairDataset(synth_root, num_points=256, image=False, train=True, aug_rot_deg=(0.5, 0.5, 3.0))
    shifted = RadarPairDataset(synth_root, num_points=256, image=False, train=True, aug_trans=(0.5, 0.3, 0.1))
    torch.manual_seed(0)
    err_rotated, err_shifted, turned = [], [], 0
    for i in range(len(plain)):
        a, b, c = plain[i], rotated[i], shifted[i]
        np.testing.assert_allclose(b["t_gt"].numpy(), a["t_gt"].numpy(), atol=1e-5)
        turned += not np.allclose(b["euler_gt"].numpy(), a["euler_gt"].numpy(), atol=1e-4)
        for s, errs in ((b, err_rotated), (c, err_shifted)):
            pc1 = s["pc1"].double().numpy()
            v = fit_ego_velocity(pc1[:, :3], pc1[:, 3]).v       # frame k's Doppler: its velocity
            errs.append(np.linalg.norm(v * 0.1 - s["t_gt"].double().numpy()))   # 10 Hz
    assert turned == len(plain)
    assert max(err_rotated) < 0.08, err_rotated                  # Doppler noise and the turn's chord
    assert np.mean(err_shifted) > 2 * np.mean(err_rotated) + 0.05, (err_shifted, err_rotated)


def test_training_samples_rotate_frame2_and_keep_the_translation_by_default(synth_root):
    """The default augmentation rotates frame k+1 (without it the network learns not to turn:
    fourdrvo.data.pairs) and never shifts it (a shift contradicts the Doppler)."""
    plain = RadarPairDataset(synth_root, num_points=64, image=False, train=False, augment=False)
    default = RadarPairDataset(synth_root, num_points=64, image=False, train=True)
    assert default.augment
    np.testing.assert_allclose(np.rad2deg(default.aug_rot), [0.5, 0.5, 3.0])
    assert not default.aug_trans.any()
    torch.manual_seed(0)
    yaw = []
    for i in range(len(plain)):
        a, b = plain[i], default[i]
        torch.testing.assert_close(b["t_gt"], a["t_gt"], rtol=0, atol=1e-5)
        yaw.append(abs(float(b["euler_gt"][2] - a["euler_gt"][2])))
    assert max(yaw) <= np.deg2rad(3.0) + 1e-6 and np.mean(yaw) > np.deg2rad(0.5), np.rad2deg(yaw)


def test_no_points_after_filter_is_an_error(tmp_path):
    T = np.eye(4)
    _write_consistent_pair(str(tmp_path), T)
    # replace frame 1 with points behind the sensor
    rows = np.zeros((4, 7), np.float32)
    rows[:, 0] = -10.0
    rows.tofile(os.path.join(str(tmp_path), "radar", "training", "velodyne", "00001.bin"))
    ds = RadarPairDataset(str(tmp_path), image=False)
    with pytest.raises(NoPointsError, match=r"00001.bin: no radar point of frame 00001 \(c, 4 points"):
        ds[0]


def test_collate_and_dataloader_workers(synth_root):
    ds = RadarPairDataset(synth_root, num_points=128, image_size=(320, 200), train=True)
    dl = DataLoader(ds, batch_size=3, shuffle=False, num_workers=2, collate_fn=collate_pairs)
    batches = list(dl)
    assert [len(b["sequence"]) for b in batches] == [3, 3, 2]
    b = batches[0]
    assert b["pc1"].shape == (3, 128, 5) and b["img2"].shape == (3, 3, 200, 320) and b["T_gt"].shape == (3, 4, 4)
    assert b["n1"].shape == (3,) and b["n1"].dtype == torch.int64
    assert b["frame1"] == [0, 1, 2] and b["sequence"] == ["synth_000"] * 3
    with pytest.raises(ValueError):
        collate_pairs([])


def test_split_and_sequence_selection(synth_root):
    assert RadarPairDataset(synth_root, split="test", image=False).sequences == ["synth_001"]
    assert len(RadarPairDataset(synth_root, sequences=["synth_000"], image=False)) == 4
    with pytest.raises(KeyError):
        RadarPairDataset(synth_root, sequences=["nope"], image=False)


def test_uint8_images_match_float_images_after_conversion(tmp_path):
    from fourdrvo.data.pairs import RadarPairDataset, images_to_float, collate_pairs
    from fourdrvo.data.synthetic.generate import SynthConfig, generate_dataset

    generate_dataset(str(tmp_path), SynthConfig(n_clips=1, n_frames=3, seed=2, image_size=(160, 100)), progress=False)
    f = RadarPairDataset(str(tmp_path), image_size=(96, 64))[0]
    u = RadarPairDataset(str(tmp_path), image_size=(96, 64), image_uint8=True)[0]
    assert u["img1"].dtype == torch.uint8 and u["img1"].shape == f["img1"].shape == (3, 64, 96)
    batch = images_to_float(collate_pairs([u]))
    assert batch["img1"].dtype == torch.float32
    assert torch.equal(batch["img1"][0], f["img1"]) and torch.equal(batch["img2"][0], f["img2"])
