"""View-of-Delft reader: a fixture written byte by byte from the format description (not with the
generator), the clip / split / name tables, ground-truth direction, and every bad-file case."""
import json
import os
import struct
import warnings

import numpy as np
import pytest

from fourdrvo.data import vod
from fourdrvo.data.preprocess import fov_mask
from fourdrvo.data.vod import VodFormatError, VodReader
from fourdrvo.geometry import euler_to_matrix, invert_pose, make_pose, transform_points

# VoD values, typed in from notes/model-and-data.md 1.3 (not imported from the module under test)
P2_TXT = "1495.468642 0.0 961.272442 0.0 0.0 1495.468642 624.89592 0.0 0.0 0.0 1.0 0.0"
TR_TXT = ("-0.013857 -0.9997468 0.01772762 0.05283124 0.10934269 -0.01913807 -0.99381983 0.98100483 "
          "0.99390751 -0.01183297 0.1095802 1.44445002")
CALIB_TXT = (f"P0: {P2_TXT}\nP1: {P2_TXT}\nP2: {P2_TXT}\nP3: {P2_TXT}\n"
             "R0_rect: 1 0 0 0 1 0 0 0 1\n"
             f"Tr_velo_to_cam: {TR_TXT}\nTr_imu_to_velo: \n")
T_CAM_RADAR = np.array([float(v) for v in TR_TXT.split()] + [0, 0, 0, 1]).reshape(4, 4)

# two frames of odomToCamera (camera -> odom): VoD-like rotation (odom z = -cam y), 1.30 m height
R_ODOM_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
ODOM1 = make_pose(R_ODOM_CAM, np.array([10.0, 5.0, 1.3]))
ODOM2 = make_pose(euler_to_matrix(np.array([0.0, 0.0, np.deg2rad(2.0)])) @ R_ODOM_CAM, np.array([10.8, 5.1, 1.3]))

RADAR1 = [(10.0, 1.0, 0.5, 5.5, -3.25, 0.0, 0.0), (20.0, -2.0, 1.0, -12.0, -2.5, 0.5, 0.0),
          (35.5, 4.0, -0.25, 21.0, 1.75, 4.0, 0.0)]
RADAR2 = [(9.5, 1.0, 0.5, 6.0, -3.0, 0.1, 0.0), (19.0, -2.5, 0.75, -11.0, -2.0, 0.0, 0.0)]


def _pose_lines(T):
    # one JSON object per line, hand-formatted
    vals = ", ".join(repr(float(v)) for v in T.reshape(-1))
    M = make_pose(np.eye(3), np.array([100.0, 200.0, 0.0])) @ T
    U = make_pose(np.eye(3), np.array([593000.0, 5762000.0, 0.0])) @ T
    return ('{"odomToCamera": [' + vals + ']}\n'
            '{"mapToCamera": [' + ", ".join(repr(float(v)) for v in M.reshape(-1)) + ']}\n'
            '{"UTMToCamera": [' + ", ".join(repr(float(v)) for v in U.reshape(-1)) + ']}\n')


# smallest valid baseline JPEG header we need: SOI, APP0, SOF0 with the size, EOI (the reader's
# image_size parses the SOF marker only)
def _jpeg_header(w, h):
    app0 = b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00"
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 17, 8, h, w, 3) + b"\x01\x11\x00\x02\x11\x01\x03\x11\x01"
    return b"\xff\xd8" + app0 + sof + b"\xff\xd9"


def write_fixture(root, frames=((0, RADAR1, ODOM1), (1, RADAR2, ODOM2)), image_dirs=("lidar",), pose_dirs=("lidar",),
                  clips=True):
    for sub in ("velodyne", "calib"):
        os.makedirs(os.path.join(root, "radar", "training", sub), exist_ok=True)
    for src in image_dirs:
        os.makedirs(os.path.join(root, src, "training", "image_2"), exist_ok=True)
    for src in pose_dirs:
        os.makedirs(os.path.join(root, src, "training", "pose"), exist_ok=True)
    for fid, pts, odom in frames:
        stem = f"{fid:05d}"
        with open(os.path.join(root, "radar", "training", "velodyne", stem + ".bin"), "wb") as f:
            for p in pts:
                f.write(struct.pack("<7f", *p))
        with open(os.path.join(root, "radar", "training", "calib", stem + ".txt"), "w") as f:
            f.write(CALIB_TXT)
        for src in image_dirs:
            with open(os.path.join(root, src, "training", "image_2", stem + ".jpg"), "wb") as f:
                f.write(_jpeg_header(1936, 1216))
        for src in pose_dirs:
            with open(os.path.join(root, src, "training", "pose", stem + ".json"), "w") as f:
                f.write(_pose_lines(odom) if odom is not None else "")
    if clips:
        os.makedirs(os.path.join(root, "clips"), exist_ok=True)
        with open(os.path.join(root, "clips", "c0.txt"), "w") as f:
            f.write("".join(f"{fid:05d}\n" for fid, _, _ in frames))
        with open(os.path.join(root, "clips", "split.json"), "w") as f:
            json.dump({"train": [], "val": [], "test": ["c0"]}, f)
    return root


def test_fixture_every_field(tmp_path):
    r = VodReader(write_fixture(str(tmp_path)))
    assert r.sequences() == ["c0"] and r.sequences("test") == ["c0"] and r.sequences("train") == []
    assert r.split_of("c0") == "test"
    assert r.frame_ids("c0") == [0, 1]
    assert r.image_source == "lidar" and r.pose_source == "lidar"
    assert "lidar/training/image_2" in r.describe() and "lidar/training/pose" in r.describe()

    scan = r.radar(0)
    assert scan.dtype == np.float32 and scan.shape == (3, 7)
    np.testing.assert_array_equal(scan, np.array(RADAR1, dtype=np.float32))
    np.testing.assert_array_equal(r.radar(1), np.array(RADAR2, dtype=np.float32))

    cal = r.calib(0)
    np.testing.assert_allclose(cal.P2, np.array([float(v) for v in P2_TXT.split()]).reshape(3, 4))
    np.testing.assert_allclose(cal.K, [[1495.468642, 0, 961.272442], [0, 1495.468642, 624.89592], [0, 0, 1]])
    np.testing.assert_allclose(cal.T_cam_radar, T_CAM_RADAR, atol=2e-6)    # orthonormalised
    np.testing.assert_allclose(cal.T_cam_radar[:3, :3] @ cal.T_cam_radar[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(cal.T_img_radar, cal.T_cam_radar)          # zero 4th column of P2

    pose = r.pose(0)
    assert list(pose) == ["odomToCamera", "mapToCamera", "UTMToCamera"]
    np.testing.assert_allclose(pose["odomToCamera"], ODOM1, atol=1e-12)
    np.testing.assert_allclose(pose["UTMToCamera"][:3, 3], ODOM1[:3, 3] + [593000, 5762000, 0])
    assert r.image_size(0) == (1936, 1216)

    # ground truth: T_{k<-k+1} = inv(T_odom_cam_k T_cam_radar) (T_odom_cam_{k+1} T_cam_radar)
    Tcr = cal.T_cam_radar
    expect = np.linalg.inv(ODOM1 @ Tcr) @ (ODOM2 @ Tcr)
    rel = r.relative_poses("c0")
    assert rel.shape == (1, 4, 4)
    np.testing.assert_allclose(rel[0], expect, atol=1e-9)
    traj = r.trajectory("c0")
    np.testing.assert_allclose(traj[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(traj[1], expect, atol=1e-9)
    np.testing.assert_allclose(r.odom_radar_poses("c0")[1], ODOM2 @ Tcr, atol=1e-9)
    # direction: a static world point seen in radar frame k+1 maps to its frame-k coordinates
    X_odom = np.array([[30.0, 2.0, 0.7]])
    p1 = transform_points(invert_pose(ODOM1 @ Tcr), X_odom)
    p2 = transform_points(invert_pose(ODOM2 @ Tcr), X_odom)
    np.testing.assert_allclose(transform_points(rel[0], p2), p1, atol=1e-9)
    assert r.missing_pose_frames("c0") == []

    frames = list(r.iter_frames("c0"))
    assert [f.frame_id for f in frames] == [0, 1] and frames[1].index == 1
    np.testing.assert_array_equal(frames[0].radar, scan)
    assert frames[0].image_path.endswith(os.path.join("lidar", "training", "image_2", "00000.jpg"))


def test_radar_fallback_folders(tmp_path):
    r = VodReader(write_fixture(str(tmp_path), image_dirs=("radar",), pose_dirs=("radar",)))
    assert r.image_source == "radar" and r.pose_source == "radar"
    assert "radar/training/image_2" in r.describe()
    assert r.relative_poses("c0").shape == (1, 4, 4)


def test_cmflow_clips_and_split():
    clips = vod.CMFLOW_CLIPS
    assert len(clips) == 24
    assert sum(b - a + 1 for a, b in clips.values()) == 8682
    assert clips["delft_1"] == (0, 543) and clips["delft_27"] == (9776, 9930)
    assert clips["delft_12"] == (4049, 4386) and clips["delft_16"] == (6334, 6570)
    ordered = sorted(clips.values())
    for (a0, b0), (a1, b1) in zip(ordered, ordered[1:]):
        assert b0 < a1
    assert {"delft_5", "delft_15", "delft_17"}.isdisjoint(clips)
    sp = vod.CMFLOW_SPLIT
    assert (len(sp["train"]), len(sp["val"]), len(sp["test"])) == (13, 4, 7)
    assert sorted(sp["train"] + sp["val"] + sp["test"]) == sorted(clips)
    assert set(sp["test"]) == {"delft_4", "delft_6", "delft_12", "delft_19", "delft_23", "delft_24", "delft_26"}
    assert set(sp["val"]) == {"delft_1", "delft_10", "delft_14", "delft_22"}


def test_paper_name_mapping():
    expect = {"03": "delft_4", "04": "delft_6", "09": "delft_12", "17": "delft_24", "19": "delft_26",
              "22": "delft_19", "24": "delft_23"}
    assert vod.PAPER_SEQUENCE_NAMES == expect
    for p, c in expect.items():
        assert vod.clip_name(p) == c and vod.paper_name(c) == p
    assert set(expect.values()) == set(vod.CMFLOW_SPLIT["test"])
    assert vod.display_name("delft_19") == "22 (delft_19)" and vod.display_name("delft_2") == "delft_2"
    assert vod.paper_name("delft_2") is None
    with pytest.raises(KeyError):
        vod.clip_name("05")


def test_builtin_clips_for_real_layout(tmp_path):
    # a real-VoD-like root without clips/: built-in CMFlow clips; delft_10 present, others absent
    a, b = vod.CMFLOW_CLIPS["delft_10"]
    frames = [(fid, RADAR1, ODOM1) for fid in range(a, b + 1)]
    r = VodReader(write_fixture(str(tmp_path), frames=frames, clips=False))
    assert r.clip_source == "built-in CMFlow clips"
    assert r.sequences() == ["delft_10"] and r.sequences("val") == ["delft_10"] and r.sequences("test") == []
    assert r.frame_ids("delft_10") == list(range(3575, 3610))
    np.testing.assert_allclose(r.relative_poses("delft_10"), np.tile(np.eye(4), (34, 1, 1)), atol=1e-12)


def test_partial_clip_is_an_error(tmp_path):
    a, b = vod.CMFLOW_CLIPS["delft_10"]
    frames = [(fid, RADAR1, ODOM1) for fid in range(a, b)]          # last frame missing
    r = VodReader(write_fixture(str(tmp_path), frames=frames, clips=False))
    with pytest.raises(VodFormatError, match=f"{b:05d}.bin.*missing.*delft_10"):
        r.sequences()


def test_missing_pose_takes_next_frame_and_is_reported_once(tmp_path):
    frames = [(0, RADAR1, None), (1, RADAR1, None), (2, RADAR2, ODOM1), (3, RADAR2, ODOM2)]
    root = write_fixture(str(tmp_path), frames=frames)
    os.remove(os.path.join(root, "lidar", "training", "pose", "00001.json"))   # missing file = no pose too
    r = VodReader(root)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        P = r.odom_radar_poses("c0")
        r.odom_radar_poses("c0")
        r.relative_poses("c0")
    msgs = [str(x.message) for x in w if "no pose information" in str(x.message)]
    assert len(msgs) == 1 and "2 of 4" in msgs[0]
    assert r.missing_pose_frames("c0") == [0, 1]
    np.testing.assert_allclose(P[0], P[2]); np.testing.assert_allclose(P[1], P[2])
    rel = r.relative_poses("c0")
    np.testing.assert_allclose(rel[0], np.eye(4), atol=1e-12)


def test_missing_pose_without_later_pose_is_an_error(tmp_path):
    root = write_fixture(str(tmp_path), frames=((0, RADAR1, ODOM1), (1, RADAR2, None)))
    with pytest.raises(VodFormatError, match="00001.json: no pose information.*after the first posed frame"):
        VodReader(root).odom_radar_poses("c0")
    root = write_fixture(str(tmp_path / "none"), frames=((0, RADAR1, None), (1, RADAR2, None)))
    with pytest.raises(VodFormatError, match="00001.json.*no later"):
        VodReader(root).odom_radar_poses("c0")


# ------------------------------------------------------------------------------------------ bad files
def _root(tmp_path):
    return write_fixture(str(tmp_path))


def test_truncated_bin(tmp_path):
    root = _root(tmp_path)
    p = os.path.join(root, "radar", "training", "velodyne", "00000.bin")
    with open(p, "r+b") as f:
        f.truncate(3 * 28 - 5)
    with pytest.raises(VodFormatError, match="00000.bin.*not a multiple of 28"):
        VodReader(root).radar(0)


def test_nonfinite_bin(tmp_path):
    root = _root(tmp_path)
    p = os.path.join(root, "radar", "training", "velodyne", "00001.bin")
    with open(p, "wb") as f:
        f.write(struct.pack("<7f", 1, 2, 3, float("nan"), 0, 0, 0))
    with pytest.raises(VodFormatError, match="00001.bin.*non-finite.*rcs"):
        VodReader(root).radar(1)


@pytest.mark.parametrize("which,pattern", [
    ("radar/training/velodyne/00001.bin", "00001.bin: radar scan missing"),
    ("radar/training/calib/00001.txt", "00001.txt: calibration file missing"),
    ("lidar/training/image_2/00001.jpg", "00001.jpg: image missing"),
])
def test_missing_files(tmp_path, which, pattern):
    root = _root(tmp_path)
    os.remove(os.path.join(root, which))
    r = VodReader(root)
    with pytest.raises(VodFormatError, match=pattern):
        if "velodyne" in which:
            r.radar(1)
        elif "calib" in which:
            r.calib(1)
        else:
            r.image_size(1)


def test_missing_folders(tmp_path):
    with pytest.raises(VodFormatError, match="radar.training.*folder missing"):
        VodReader(str(tmp_path))
    root = _root(tmp_path / "a")
    import shutil
    shutil.rmtree(os.path.join(root, "lidar", "training", "pose"))
    with pytest.raises(VodFormatError, match="pose"):
        VodReader(root)


def _edit_calib(root, fn):
    p = os.path.join(root, "radar", "training", "calib", "00000.txt")
    lines = open(p).read().splitlines()
    with open(p, "w") as f:
        f.write("\n".join(fn(lines)) + "\n")


@pytest.mark.parametrize("edit,pattern", [
    (lambda L: L[:4], "calibration has 4 lines, expected at least 6"),
    (lambda L: L[:2] + ["P1: " + P2_TXT] + L[3:], "line 3 should start with 'P2:'"),
    (lambda L: L[:2] + ["P2: 1 2 3"] + L[3:], r"line 3 \(P2\) has 3 numbers, expected 12"),
    (lambda L: L[:2] + ["P2: " + P2_TXT.replace("961.272442", "abc")] + L[3:], r"line 3 \(P2\) is not numeric"),
    (lambda L: L[:2] + ["P2: " + P2_TXT.replace("0.0 0.0 1.0 0.0", "0.0 0.0 0.0 0.0")] + L[3:], "not a pinhole"),
    (lambda L: L[:5] + ["Tr_velo_to_cam: " + " ".join(TR_TXT.split()[:11])] + L[6:], r"line 6 .* has 11 numbers"),
    (lambda L: L[:5] + ["Tr_velo_to_cam: " + TR_TXT.replace("-0.013857", "0.5")] + L[6:], "not a rotation"),
    (lambda L: L[:5] + ["Tr_velo_to_cam: " + TR_TXT.replace("1.44445002", "nan")] + L[6:], "non-finite"),
    (lambda L: L[:5] + [""] + L[6:], "line 6 should start with 'Tr_velo_to_cam:'"),
])
def test_malformed_calib(tmp_path, edit, pattern):
    root = _root(tmp_path)
    _edit_calib(root, edit)
    with pytest.raises(VodFormatError, match="00000.txt: .*" + pattern):
        VodReader(root).calib(0)


def _write_pose(root, text):
    with open(os.path.join(root, "lidar", "training", "pose", "00000.json"), "w") as f:
        f.write(text)


@pytest.mark.parametrize("mutate,pattern", [
    (lambda L: L[:2], "2 JSON lines, expected 3"),
    (lambda L: [json.dumps(json.loads(L[0]))[:-3]] + L[1:], "line 1 is not valid JSON"),
    (lambda L: [L[0].replace("odomToCamera", "odomToCam")] + L[1:], "key 'odomToCamera'"),
    (lambda L: L[:1] + [L[2], L[1]], "key 'mapToCamera'"),
    (lambda L: [json.dumps({"odomToCamera": json.loads(L[0])["odomToCamera"][:15]})] + L[1:], "16 numbers"),
    (lambda L: [json.dumps({"odomToCamera": json.loads(L[0])["odomToCamera"][:12] + [0, 0, 1, 1]})] + L[1:],
     "not a homogeneous rigid transform"),
    (lambda L: [json.dumps({"odomToCamera": [2.0] + json.loads(L[0])["odomToCamera"][1:]})] + L[1:],
     "not a rotation matrix"),
    (lambda L: [json.dumps({"odomToCamera": ["1"] * 16})] + L[1:], "16 numbers"),
])
def test_malformed_pose(tmp_path, mutate, pattern):
    root = _root(tmp_path)
    lines = _pose_lines(ODOM1).splitlines()
    _write_pose(root, "\n".join(mutate(lines)) + "\n")
    r = VodReader(root)
    with pytest.raises(VodFormatError, match="00000.json: .*" + pattern):
        r.pose(0)
    with pytest.raises(VodFormatError, match="00000.json"):
        r.relative_poses("c0")


def test_bad_clip_files(tmp_path):
    root = _root(tmp_path)
    with open(os.path.join(root, "clips", "c1.txt"), "w") as f:
        f.write("00003\nabc\n")
    with pytest.raises(VodFormatError, match=r"c1.txt: line 2 is not a frame id"):
        VodReader(root)
    with open(os.path.join(root, "clips", "c1.txt"), "w") as f:
        f.write("00003\n00002\n")
    with pytest.raises(VodFormatError, match=r"c1.txt: frame ids are not strictly increasing"):
        VodReader(root)
    os.remove(os.path.join(root, "clips", "c1.txt"))
    with open(os.path.join(root, "clips", "split.json"), "w") as f:
        json.dump({"test": ["c0", "nope"]}, f)
    with pytest.raises(VodFormatError, match="split.json: split 'test' names clip 'nope'"):
        VodReader(root)


def test_bad_jpeg(tmp_path):
    root = _root(tmp_path)
    with open(os.path.join(root, "lidar", "training", "image_2", "00000.jpg"), "wb") as f:
        f.write(b"not a jpeg")
    r = VodReader(root)
    with pytest.raises(VodFormatError, match="00000.jpg: not a JPEG"):
        r.image_size(0)
    with pytest.raises(VodFormatError, match="00000.jpg: image could not be decoded"):
        r.image(0)


def test_fov_mask():
    cal = vod.Calibration(P2=vod.VOD_P2, T_cam_radar=vod.VOD_T_CAM_RADAR)
    pts = np.array([[10.0, 0.0, 0.0],     # ahead: in
                    [-10.0, 0.0, 0.0],    # behind: out (depth < 0)
                    [10.0, 10.0, 0.0],    # 45 deg left, outside the 64 deg HFOV
                    [30.0, 0.0, 3.5],     # in the image but above the 3 m limit
                    [30.0, 0.0, -2.9]])
    assert fov_mask(pts, cal, vod.VOD_IMAGE_SIZE).tolist() == [True, False, False, False, True]
    assert fov_mask(pts, cal, vod.VOD_IMAGE_SIZE, z_max=None).tolist() == [True, False, False, True, True]


# ------------------------------------------------------------------- strictness (issue: nothing silent)
FOUR = [(0, RADAR1, ODOM1), (1, RADAR2, ODOM2), (2, RADAR1, ODOM1), (3, RADAR2, ODOM2)]


def _pose(root, fid):
    return os.path.join(root, "lidar", "training", "pose", f"{fid:05d}.json")


@pytest.mark.parametrize("kind", ["missing", "empty", "directory", "fifo", "symlink_loop", "dangling_link"])
def test_a_bad_pose_in_the_middle_of_a_clip_is_an_error_naming_it(tmp_path, kind):
    root = write_fixture(str(tmp_path), frames=FOUR)
    p = _pose(root, 2)
    os.remove(p)
    if kind == "empty":
        open(p, "w").close()
    elif kind == "directory":
        os.mkdir(p)
    elif kind == "fifo":
        os.mkfifo(p)
    elif kind == "symlink_loop":
        os.symlink(p, p)
    elif kind == "dangling_link":
        os.symlink(p + ".nowhere", p)
    with pytest.raises(VodFormatError, match="00002.json"):
        VodReader(root).odom_radar_poses("c0")


def test_a_gap_in_a_clip_file_is_an_error(tmp_path):
    root = write_fixture(str(tmp_path), frames=[(69, RADAR1, ODOM1), (75, RADAR2, ODOM2)])
    with pytest.raises(VodFormatError, match=r"c0\.txt: frame 00075 follows 00069"):
        VodReader(root).frame_ids("c0")


def _real_jpeg(path, w=64, h=40):
    import cv2

    img = (np.arange(h * w * 3).reshape(h, w, 3) % 251).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    with open(path, "wb") as f:
        f.write(buf.tobytes())
    return buf.tobytes()


def test_a_jpeg_cut_in_half_is_an_error(tmp_path):
    from fourdrvo.data.vod import read_image

    p = str(tmp_path / "a.jpg")
    data = _real_jpeg(p)
    assert read_image(p).shape == (40, 64, 3)
    with open(p, "wb") as f:
        f.write(data[: len(data) // 2])
    with pytest.raises(VodFormatError, match=r"a\.jpg: JPEG is truncated"):
        read_image(p)


def test_a_binary_calib_file_is_an_error_naming_it(tmp_path):
    root = write_fixture(str(tmp_path))
    p = os.path.join(root, "radar", "training", "calib", "00001.txt")
    with open(p, "wb") as f:
        f.write(bytes(range(256)) * 4)
    with pytest.raises(VodFormatError, match=r"00001\.txt: calibration file is not text"):
        VodReader(root).calib(1)


def test_eval_source_rejects_an_image_of_another_size_mid_clip(tmp_path):
    from fourdrvo.data.sources import sequence_data

    root = write_fixture(str(tmp_path), frames=FOUR)
    d = os.path.join(root, "lidar", "training", "image_2")
    for fid in range(4):
        _real_jpeg(os.path.join(d, f"{fid:05d}.jpg"), *((64, 40) if fid != 2 else (80, 40)))
    seq = sequence_data(VodReader(root), "c0")
    assert seq.images[1].shape == (40, 64, 3)
    with pytest.raises(ValueError, match=r"00002\.jpg: image is 80x40, but other frames of its clip are 64x40"):
        seq.images[2]
