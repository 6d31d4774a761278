"""View-of-Delft (VoD) reader: radar scans, calibration, images, poses, CMFlow clips and split.

On-disk layout (tudelft-iv/view-of-delft-dataset; see docs/data.md)::

    <root>/radar/training/velodyne/NNNNN.bin   float32 N x 7: x, y, z, RCS, v_r, v_r_compensated, time
    <root>/radar/training/calib/NNNNN.txt      KITTI calib; line 3 = P2 (3x4), line 6 = Tr_velo_to_cam
                                               (= T_cam_radar, radar -> camera, 3x4)
    <root>/lidar/training/image_2/NNNNN.jpg    1936 x 1216 RGB JPEG (also shipped under radar/)
    <root>/lidar/training/pose/NNNNN.json      three JSON objects, one per line: odomToCamera,
                                               mapToCamera, UTMToCamera (row-major 4x4, camera -> world)
    <root>/clips/<name>.txt  (optional)        one frame id per line; when present it replaces the
    <root>/clips/split.json  (optional)        built-in CMFlow clips ({"train": [...], ...})

The devkit reads images and poses from ``lidar/training``; this reader prefers ``lidar/`` and falls
back to ``radar/`` per folder, and says which it used (:attr:`VodReader.image_source`,
:attr:`VodReader.pose_source`, :meth:`VodReader.describe`).

Conventions (fourdrvo.geometry): ``T_a_b`` maps frame-b points into frame a. Per frame,
``T_odom_radar_k = T_odom_cam_k @ T_cam_radar_k`` and the ground truth of a pair is
``T_{k<-k+1} = inv(T_odom_radar_k) @ T_odom_radar_{k+1}`` (maps radar points of frame k+1 into the
radar frame of frame k). Rotations read from files are SVD-orthonormalised after a sanity check.

Every bad input raises :class:`VodFormatError` naming the file and the problem; nothing is
silently repaired except the documented missing-pose rule (frames without pose information at the
start of a sequence take the pose of its first frame with one, counted and reported once per
sequence; a missing pose later in the sequence is an error).
"""
from __future__ import annotations

import json
import math
import os
import stat
import warnings
from dataclasses import dataclass
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from fourdrvo.geometry import invert_pose, orthonormalize

# --------------------------------------------------------------------------------------------
# Format constants

RADAR_COLUMNS = ("x", "y", "z", "rcs", "v_r", "v_r_compensated", "time")
RADAR_NUM_COLUMNS = 7
RADAR_RECORD_BYTES = RADAR_NUM_COLUMNS * 4
POSE_KEYS = ("odomToCamera", "mapToCamera", "UTMToCamera")

#: VoD camera image size (width, height).
VOD_IMAGE_SIZE = (1936, 1216)
#: VoD P2 (3x4, rectified, no distortion, zero 4th column).
VOD_P2 = np.array([[1495.468642, 0.0, 961.272442, 0.0],
                   [0.0, 1495.468642, 624.89592, 0.0],
                   [0.0, 0.0, 1.0, 0.0]])
#: VoD radar calibration ``Tr_velo_to_cam`` = T_cam_radar (identical in every frame).
VOD_T_CAM_RADAR = np.array([[-0.013857, -0.9997468, 0.01772762, 0.05283124],
                            [0.10934269, -0.01913807, -0.99381983, 0.98100483],
                            [0.99390751, -0.01183297, 0.1095802, 1.44445002],
                            [0.0, 0.0, 0.0, 1.0]])
#: LiDAR calibration translation (T_cam_lidar) of VoD; the rotation is the nominal
#: lidar (x fwd, y left, z up) -> camera (x right, y down, z fwd) axis swap.
VOD_T_CAM_LIDAR = np.array([[0.0, -1.0, 0.0, 0.151],
                            [0.0, 0.0, -1.0, -0.461],
                            [1.0, 0.0, 0.0, -0.915],
                            [0.0, 0.0, 0.0, 1.0]])

#: CMFlow clips (preprocess/clips/delft_N.txt): name -> (first, last) frame id, inclusive, contiguous.
CMFLOW_CLIPS: Dict[str, Tuple[int, int]] = {
    "delft_1": (0, 543), "delft_2": (544, 1311), "delft_3": (1312, 1802), "delft_4": (1803, 2199),
    "delft_6": (2200, 2531), "delft_7": (2532, 2797), "delft_8": (2798, 3276),
    "delft_9": (3277, 3574), "delft_10": (3575, 3609), "delft_11": (3610, 4047),
    "delft_12": (4049, 4386), "delft_13": (4387, 4651), "delft_14": (4652, 5085),
    "delft_16": (6334, 6570), "delft_18": (6571, 6758), "delft_19": (6759, 7542),
    "delft_20": (7543, 7899), "delft_21": (7900, 8197), "delft_22": (8198, 8480),
    "delft_23": (8481, 8748), "delft_24": (8749, 9095), "delft_25": (9096, 9517),
    "delft_26": (9518, 9775), "delft_27": (9776, 9930),
}
#: CMFlow preprocess/scene_flow_split_info.yaml (the split 4DRVO-Net uses: 13 / 4 / 7 clips).
CMFLOW_SPLIT: Dict[str, Tuple[str, ...]] = {
    "train": ("delft_2", "delft_3", "delft_7", "delft_8", "delft_9", "delft_11", "delft_13",
              "delft_16", "delft_18", "delft_20", "delft_21", "delft_25", "delft_27"),
    "val": ("delft_1", "delft_10", "delft_14", "delft_22"),
    "test": ("delft_4", "delft_6", "delft_12", "delft_19", "delft_23", "delft_24", "delft_26"),
}
#: The 4DRVO-Net paper's test sequence names -> CMFlow clip (fingerprinted, notes section 3.4).
PAPER_SEQUENCE_NAMES: Dict[str, str] = {
    "03": "delft_4", "04": "delft_6", "09": "delft_12", "17": "delft_24",
    "19": "delft_26", "22": "delft_19", "24": "delft_23",
}
_CLIP_TO_PAPER = {v: k for k, v in PAPER_SEQUENCE_NAMES.items()}


class VodFormatError(ValueError):
    """A View-of-Delft file is missing or does not follow the format; the message names the file."""


def paper_name(clip: str) -> Optional[str]:
    """CMFlow clip name -> the paper's sequence number (e.g. ``"delft_19" -> "22"``), else None."""
    return _CLIP_TO_PAPER.get(clip)


def clip_name(name: str) -> str:
    """The paper's sequence number (``"22"``) or a clip name (``"delft_19"``) -> clip name."""
    if name in PAPER_SEQUENCE_NAMES:
        return PAPER_SEQUENCE_NAMES[name]
    if name in CMFLOW_CLIPS:
        return name
    raise KeyError(f"unknown sequence {name!r}: expected one of the paper names "
                   f"{sorted(PAPER_SEQUENCE_NAMES)} or a CMFlow clip {sorted(CMFLOW_CLIPS)}")


def display_name(clip: str) -> str:
    """``"22 (delft_19)"`` for the paper's test clips, the clip name otherwise."""
    p = paper_name(clip)
    return f"{p} ({clip})" if p else clip


def frame_stem(frame_id: int) -> str:
    return f"{int(frame_id):05d}"


# --------------------------------------------------------------------------------------------
# Single-file readers


def read_radar_bin(path: str) -> np.ndarray:
    """Radar scan -> float32 ``[N, 7]`` (x, y, z, RCS, v_r, v_r_compensated, time), radar frame.

    Raises VodFormatError for a missing file, a size that is not a multiple of 28 bytes
    (truncated or not a 7-column float32 file) and non-finite values.
    """
    if not os.path.isfile(path):
        raise VodFormatError(f"{path}: radar scan missing")
    size = os.path.getsize(path)
    if size % RADAR_RECORD_BYTES:
        raise VodFormatError(f"{path}: size {size} bytes is not a multiple of {RADAR_RECORD_BYTES} "
                             f"(7 float32 columns per point): truncated or wrong format")
    data = np.fromfile(path, dtype="<f4").reshape(-1, RADAR_NUM_COLUMNS)
    bad = ~np.isfinite(data)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise VodFormatError(f"{path}: non-finite value in point {row}, column {RADAR_COLUMNS[col]}")
    return data.astype(np.float32, copy=False)


def _floats(path: str, line_no: int, tokens: Sequence[str], n: int, what: str) -> np.ndarray:
    if len(tokens) != n:
        raise VodFormatError(f"{path}: line {line_no} ({what}) has {len(tokens)} numbers, expected {n}")
    try:
        vals = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError as exc:
        raise VodFormatError(f"{path}: line {line_no} ({what}) is not numeric: {exc}") from None
    if not np.all(np.isfinite(vals)):
        raise VodFormatError(f"{path}: line {line_no} ({what}) has non-finite numbers")
    return vals


def _checked_rotation(path: str, what: str, R: np.ndarray, tol: float = 2e-3) -> np.ndarray:
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > tol or np.linalg.det(R) < 0:
        raise VodFormatError(f"{path}: {what} rotation is not a rotation matrix "
                             f"(max |R R^T - I| = {err:.3g}, det = {np.linalg.det(R):.4f})")
    return orthonormalize(R)


@dataclass(frozen=True)
class Calibration:
    """One frame's radar calibration.

    Attributes:
        P2: float64 ``[3, 4]`` camera projection matrix (line 3 of the calib file).
        T_cam_radar: float64 ``[4, 4]`` radar -> camera (``Tr_velo_to_cam``, line 6), rotation
            orthonormalised.
    """

    P2: np.ndarray
    T_cam_radar: np.ndarray

    @property
    def K(self) -> np.ndarray:
        """float64 ``[3, 3]`` intrinsics (left 3x3 of P2)."""
        return self.P2[:, :3].copy()

    @property
    def T_img_radar(self) -> np.ndarray:
        """float64 ``[4, 4]`` extrinsics such that ``P2 @ T_cam_radar == K @ T_img_radar[:3]``.

        VoD's P2 has a zero 4th column, so this equals T_cam_radar; for a P2 with a stereo offset
        ``p4`` the offset ``K^-1 p4`` is folded into the translation, so projecting with K alone
        stays exact.
        """
        off = np.eye(4)
        off[:3, 3] = np.linalg.solve(self.K, self.P2[:, 3])
        return off @ self.T_cam_radar


def _read_text(path: str, what: str) -> str:
    """The UTF-8 text of the regular file ``path``; VodFormatError naming it for anything else (a
    directory, FIFO, dangling link, link loop, unreadable or binary file): never blocks on a FIFO."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise VodFormatError(f"{path}: {what} cannot be read ({e.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise VodFormatError(f"{path}: {what} is not a regular file")
    try:
        with open(path, "r", encoding="utf-8") as f:
            return f.read()
    except UnicodeDecodeError:
        raise VodFormatError(f"{path}: {what} is not text (not UTF-8)") from None
    except OSError as e:
        raise VodFormatError(f"{path}: {what} cannot be read ({e.strerror})") from None


def read_calib(path: str) -> Calibration:
    """KITTI-style calib file -> :class:`Calibration`. P2 is line 3, Tr_velo_to_cam line 6.

    The devkit parses by line index; we do the same but also check the keys, the number count,
    that the numbers are finite, that P2 is a pinhole matrix and that the rotation is orthonormal.
    """
    if not os.path.lexists(path):
        raise VodFormatError(f"{path}: calibration file missing")
    lines = _read_text(path, "calibration file").splitlines()
    if len(lines) < 6:
        raise VodFormatError(f"{path}: calibration has {len(lines)} lines, expected at least 6 "
                             f"(P0, P1, P2, P3, R0_rect, Tr_velo_to_cam)")

    def entry(idx: int, key: str) -> np.ndarray:
        tokens = lines[idx].split()
        if not tokens or tokens[0] != key + ":":
            got = tokens[0] if tokens else "an empty line"
            raise VodFormatError(f"{path}: line {idx + 1} should start with '{key}:', found {got!r}")
        return _floats(path, idx + 1, tokens[1:], 12, key).reshape(3, 4)

    P2 = entry(2, "P2")
    if P2[0, 0] <= 0 or P2[1, 1] <= 0 or not np.allclose(P2[2, :3], [0, 0, 1], atol=1e-6):
        raise VodFormatError(f"{path}: line 3 (P2) is not a pinhole projection matrix: {P2.tolist()}")
    Tr = entry(5, "Tr_velo_to_cam")
    R = _checked_rotation(path, "line 6 (Tr_velo_to_cam)", Tr[:, :3])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = Tr[:, 3]
    return Calibration(P2=P2, T_cam_radar=T)


def read_pose_file(path: str) -> Optional[Dict[str, np.ndarray]]:
    """Pose file -> ``{"odomToCamera": T, "mapToCamera": T, "UTMToCamera": T}`` (float64 [4,4],
    camera -> world, rotations orthonormalised), or ``None`` when the frame has no pose information
    (no such file, or an empty one: the known VoD gap at some sequence starts). A directory,
    FIFO, dangling link or link loop in its place, or non-UTF-8 bytes, raise naming the file.

    A file with content must hold exactly three JSON objects, one per line, with the keys in
    order and 16 finite numbers each forming a rigid transform; anything else raises.
    """
    if not os.path.lexists(path):
        return None
    lines = [l for l in _read_text(path, "pose file").splitlines() if l.strip()]
    if not lines:
        return None
    if len(lines) != len(POSE_KEYS):
        raise VodFormatError(f"{path}: {len(lines)} JSON lines, expected {len(POSE_KEYS)} "
                             f"({', '.join(POSE_KEYS)}, one object per line)")
    out = {}
    for i, (line, key) in enumerate(zip(lines, POSE_KEYS)):
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise VodFormatError(f"{path}: line {i + 1} is not valid JSON: {exc}") from None
        if not isinstance(obj, dict) or key not in obj:
            raise VodFormatError(f"{path}: line {i + 1} should be an object with key {key!r}, "
                                 f"found {list(obj) if isinstance(obj, dict) else type(obj).__name__}")
        vals = obj[key]
        if not isinstance(vals, list) or len(vals) != 16 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            raise VodFormatError(f"{path}: line {i + 1} ({key}) should be a list of 16 numbers")
        T = np.asarray(vals, dtype=np.float64).reshape(4, 4)
        if not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
            raise VodFormatError(f"{path}: line {i + 1} ({key}) is not a homogeneous rigid transform "
                                 f"(last row {T[3].tolist()})")
        T[:3, :3] = _checked_rotation(path, f"line {i + 1} ({key})", T[:3, :3])
        out[key] = T
    return out


def jpeg_size(path: str) -> Tuple[int, int]:
    """``(width, height)`` of a JPEG from its SOF marker, without decoding the image."""
    if not os.path.isfile(path):
        raise VodFormatError(f"{path}: image missing")
    with open(path, "rb") as f:
        data = f.read(1 << 16)
        if data[:2] != b"\xff\xd8":
            raise VodFormatError(f"{path}: not a JPEG file (no SOI marker)")
        i = 2
        while True:
            while i + 4 > len(data):
                more = f.read(1 << 16)
                if not more:
                    raise VodFormatError(f"{path}: JPEG without a frame header (truncated?)")
                data += more
            if data[i] != 0xFF:
                raise VodFormatError(f"{path}: corrupt JPEG marker stream at byte {i}")
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
                i += 1 if marker == 0xFF else 2
                continue
            seg_len = int.from_bytes(data[i + 2:i + 4], "big")
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                while i + 9 > len(data):
                    more = f.read(1 << 16)
                    if not more:
                        raise VodFormatError(f"{path}: truncated JPEG frame header")
                    data += more
                h = int.from_bytes(data[i + 5:i + 7], "big")
                w = int.from_bytes(data[i + 7:i + 9], "big")
                return w, h
            i += 2 + seg_len


def read_image(path: str) -> np.ndarray:
    """Image -> uint8 ``[H, W, 3]`` RGB; VodFormatError naming the file when it is missing, cannot
    be decoded or is a JPEG cut short."""
    import cv2

    if not os.path.isfile(path):
        raise VodFormatError(f"{path}: image missing")
    with open(path, "rb") as f:
        data = f.read()
    # OpenCV decodes a truncated JPEG into a partly grey image without an error: a complete JPEG
    # ends with the EOI marker (FF D9; 0xFF never appears unstuffed in the entropy-coded data).
    if data[:2] == b"\xff\xd8" and not data.rstrip(b"\x00\r\n\t ").endswith(b"\xff\xd9"):
        raise VodFormatError(f"{path}: JPEG is truncated (no end-of-image marker)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise VodFormatError(f"{path}: image could not be decoded")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# --------------------------------------------------------------------------------------------
# Clips


def read_clip_file(path: str) -> List[int]:
    """``clips/<name>.txt`` (one frame id per line, CMFlow format) -> consecutive ids."""
    ids = []
    with open(path, "r") as f:
        for n, line in enumerate(f, 1):
            s = line.strip()
            if not s:
                continue
            if not s.isdigit():
                raise VodFormatError(f"{path}: line {n} is not a frame id: {s!r}")
            ids.append(int(s))
    if not ids:
        raise VodFormatError(f"{path}: clip file lists no frames")
    if any(b <= a for a, b in zip(ids, ids[1:])):
        raise VodFormatError(f"{path}: frame ids are not strictly increasing")
    # Clips are contiguous (CMFlow's are): a gap would make two frames far apart one pair.
    gap = next(((a, b) for a, b in zip(ids, ids[1:]) if b != a + 1), None)
    if gap is not None:
        raise VodFormatError(f"{path}: frame {gap[1]:05d} follows {gap[0]:05d}: a clip lists consecutive "
                             "frames (split it into two clip files at the gap)")
    return ids


def read_split_file(path: str, clips: Sequence[str]) -> Dict[str, Tuple[str, ...]]:
    """``clips/split.json`` (``{"train": [names], "val": [...], "test": [...]}``) -> split table."""
    try:
        with open(path, "r") as f:
            obj = json.load(f)
    except json.JSONDecodeError as exc:
        raise VodFormatError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise VodFormatError(f"{path}: expected an object mapping split name -> list of clips")
    out = {}
    seen = set()
    for split, names in obj.items():
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise VodFormatError(f"{path}: split {split!r} must be a list of clip names")
        for n in names:
            if n not in clips:
                raise VodFormatError(f"{path}: split {split!r} names clip {n!r}, which has no clip file")
            if n in seen:
                raise VodFormatError(f"{path}: clip {n!r} appears in more than one split")
            seen.add(n)
        out[split] = tuple(names)
    return out


@dataclass
class VodFrame:
    """One frame of a sequence, as yielded by :meth:`VodReader.iter_frames`.

    Attributes:
        sequence, index (position in the sequence), frame_id.
        radar: float32 ``[N, 7]`` (x, y, z, RCS, v_r, v_r_compensated, time).
        calib: :class:`Calibration`.
        T_odom_radar: float64 ``[4, 4]`` radar -> odom (missing poses filled, see the reader).
        image_path: path of the JPEG (None when the dataset has no image folder).
    """

    sequence: str
    index: int
    frame_id: int
    radar: np.ndarray
    calib: Calibration
    T_odom_radar: np.ndarray
    image_path: Optional[str]

    def image(self) -> np.ndarray:
        """uint8 ``[H, W, 3]`` RGB."""
        if self.image_path is None:
            raise VodFormatError(f"frame {self.frame_id}: the dataset has no image_2 folder")
        return read_image(self.image_path)


class VodReader:
    """Reader for a View-of-Delft root folder (a real download or a synthetic set).

    Args:
        root: folder containing ``radar/`` (and normally ``lidar/``).
        clips_dir: folder of ``<name>.txt`` clip files (+ optional ``split.json``). Default:
            ``<root>/clips`` if it exists (synthetic sets write it), else the built-in CMFlow clips.
        split_file: overrides ``<clips_dir>/split.json``.

    Sequences are clips; a clip is listed when its radar scans are on disk (a clip with only some
    of its scans present raises, naming the first missing file).
    """

    def __init__(self, root: str, clips_dir: Optional[str] = None, split_file: Optional[str] = None):
        self.root = os.path.abspath(os.fspath(root))
        radar_train = os.path.join(self.root, "radar", "training")
        if not os.path.isdir(radar_train):
            raise VodFormatError(f"{radar_train}: folder missing; expected a View-of-Delft root with "
                                 f"radar/training/{{velodyne,calib}} (and lidar/training/{{image_2,pose}})")
        self.radar_dir = os.path.join(radar_train, "velodyne")
        self.calib_dir = os.path.join(radar_train, "calib")
        for d in (self.radar_dir, self.calib_dir):
            if not os.path.isdir(d):
                raise VodFormatError(f"{d}: folder missing")
        self.image_dir, self.image_source = self._pick("image_2")
        self.pose_dir, self.pose_source = self._pick("pose")
        if self.pose_dir is None:
            raise VodFormatError(f"{self.root}: neither lidar/training/pose nor radar/training/pose exists")

        if clips_dir is None and os.path.isdir(os.path.join(self.root, "clips")):
            clips_dir = os.path.join(self.root, "clips")
        self._clips: Dict[str, List[int]] = {}
        if clips_dir is None:
            self.clip_source = "built-in CMFlow clips"
            for name, (a, b) in CMFLOW_CLIPS.items():
                self._clips[name] = list(range(a, b + 1))
            self._split = dict(CMFLOW_SPLIT)
        else:
            self.clip_source = os.path.abspath(clips_dir)
            files = sorted(f for f in os.listdir(clips_dir) if f.endswith(".txt"))
            if not files:
                raise VodFormatError(f"{clips_dir}: clips folder has no <name>.txt files")
            for f in files:
                self._clips[f[:-4]] = read_clip_file(os.path.join(clips_dir, f))
            split_file = split_file or os.path.join(clips_dir, "split.json")
            self._split = read_split_file(split_file, list(self._clips)) if os.path.isfile(split_file) else {}
        self._present: Optional[List[str]] = None
        self._pose_cache: Dict[str, np.ndarray] = {}
        self._missing_pose: Dict[str, List[int]] = {}


    def rig(self, clip: str) -> Optional[dict]:
        """The clip's rig record ``<clips_dir>/<clip>.rig.json`` (written by ``fourdrvo synth``:
        ``lever_arm`` = radar ahead of the rear axle in m, mounting angles, ``T_body_radar``, ...),
        or None where there is none (real View-of-Delft: the rig is fixed). VodFormatError naming
        the file when it is not a JSON object."""
        if not os.path.isdir(self.clip_source):
            return None
        path = os.path.join(self.clip_source, f"{clip}.rig.json")
        if not os.path.isfile(path):
            return None
        try:
            with open(path, encoding="utf-8") as f:
                rec = json.load(f)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise VodFormatError(f"{path}: not a readable rig record: {exc}") from exc
        if not isinstance(rec, dict):
            raise VodFormatError(f"{path}: a rig record must be a JSON object")
        return rec
    def _pick(self, sub: str) -> Tuple[Optional[str], Optional[str]]:
        for src in ("lidar", "radar"):
            d = os.path.join(self.root, src, "training", sub)
            if os.path.isdir(d):
                return d, src
        return None, None

    def describe(self) -> str:
        return (f"VoD root {self.root}: radar scans and calibration from radar/training, images from "
                f"{self.image_source + '/training/image_2' if self.image_dir else '(none)'}, poses from "
                f"{self.pose_source}/training/pose, clips: {self.clip_source}")

    # -- paths ---------------------------------------------------------------------------------
    def radar_path(self, frame_id: int) -> str:
        return os.path.join(self.radar_dir, frame_stem(frame_id) + ".bin")

    def calib_path(self, frame_id: int) -> str:
        return os.path.join(self.calib_dir, frame_stem(frame_id) + ".txt")

    def image_path(self, frame_id: int) -> Optional[str]:
        return None if self.image_dir is None else os.path.join(self.image_dir, frame_stem(frame_id) + ".jpg")

    def pose_path(self, frame_id: int) -> str:
        return os.path.join(self.pose_dir, frame_stem(frame_id) + ".json")

    # -- sequences -----------------------------------------------------------------------------
    def all_clips(self) -> List[str]:
        """Every clip the clip table defines (present on disk or not)."""
        return list(self._clips)

    def sequences(self, split: Optional[str] = None) -> List[str]:
        """Clips present on disk, optionally only those of ``split`` ("train", "val", "test")."""
        if self._present is None:
            present = []
            for name, ids in self._clips.items():
                exists = [os.path.isfile(self.radar_path(i)) for i in ids]
                if all(exists):
                    present.append(name)
                elif any(exists):
                    first = ids[exists.index(False)]
                    raise VodFormatError(f"{self.radar_path(first)}: radar scan missing; clip {name} is only "
                                         f"partly present ({len(ids) - sum(exists)} of {len(ids)} scans missing)")
            self._present = present
        if split is None:
            return list(self._present)
        if split not in self._split:
            raise KeyError(f"no split {split!r} (known: {sorted(self._split) or 'none: no split.json'})")
        return [s for s in self._split[split] if s in self._present]

    def split_of(self, seq: str) -> Optional[str]:
        for split, names in self._split.items():
            if seq in names:
                return split
        return None

    def frame_ids(self, seq: str) -> List[int]:
        if seq not in self._clips:
            raise KeyError(f"unknown sequence {seq!r}")
        return list(self._clips[seq])

    # -- per-frame data ------------------------------------------------------------------------
    def radar(self, frame_id: int) -> np.ndarray:
        """float32 ``[N, 7]``; see :func:`read_radar_bin`."""
        return read_radar_bin(self.radar_path(frame_id))

    def calib(self, frame_id: int) -> Calibration:
        return read_calib(self.calib_path(frame_id))

    def image(self, frame_id: int) -> np.ndarray:
        """uint8 ``[H, W, 3]`` RGB."""
        p = self.image_path(frame_id)
        if p is None:
            raise VodFormatError(f"{self.root}: neither lidar/training/image_2 nor radar/training/image_2 exists")
        return read_image(p)

    def image_size(self, frame_id: int) -> Tuple[int, int]:
        """``(width, height)`` of the frame's image (read from the JPEG header)."""
        p = self.image_path(frame_id)
        if p is None:
            raise VodFormatError(f"{self.root}: neither lidar/training/image_2 nor radar/training/image_2 exists")
        return jpeg_size(p)

    def pose(self, frame_id: int) -> Optional[Dict[str, np.ndarray]]:
        """The frame's three camera->world poses (:func:`read_pose_file`), None if it has none."""
        return read_pose_file(self.pose_path(frame_id))

    # -- poses of a sequence ---------------------------------------------------------------------
    def odom_radar_poses(self, seq: str) -> np.ndarray:
        """float64 ``[F, 4, 4]``: ``T_odom_radar_k = T_odom_cam_k @ T_cam_radar_k`` per frame.

        Frames without pose information at the start of the sequence take the pose of its first
        frame with one; this is reported once per sequence (a warning) and listed by
        :meth:`missing_pose_frames`. A frame without pose after that one is an error naming its file.
        """
        if seq in self._pose_cache:
            return self._pose_cache[seq].copy()
        ids = self.frame_ids(seq)
        poses: List[Optional[np.ndarray]] = []
        for fid in ids:
            rec = self.pose(fid)
            if rec is None:
                poses.append(None)
                continue
            T = rec["odomToCamera"] @ self.calib(fid).T_cam_radar
            T[:3, :3] = orthonormalize(T[:3, :3])
            poses.append(T)
        missing = [fid for fid, T in zip(ids, poses) if T is None]
        first = next((i for i, T in enumerate(poses) if T is not None), len(ids))
        inner = next((i for i in range(first, len(ids)) if poses[i] is None), None)
        if inner is not None:
            raise VodFormatError(f"{self.pose_path(ids[inner])}: no pose information for frame {ids[inner]:05d}, "
                                 f"after the first posed frame of sequence {seq} (only frames before it may take "
                                 "a later frame's pose)")
        if missing:
            nxt = None
            for i in range(len(ids) - 1, -1, -1):
                if poses[i] is None:
                    if nxt is None:
                        raise VodFormatError(f"{self.pose_path(ids[i])}: no pose information and no later "
                                             f"frame of sequence {seq} has one")
                    poses[i] = nxt.copy()
                else:
                    nxt = poses[i]
            warnings.warn(f"VoD sequence {seq}: {len(missing)} of {len(ids)} frames have no pose information "
                          f"(frames {missing[0]:05d}..{missing[-1]:05d}); each uses the pose of the nearest "
                          f"later frame", stacklevel=2)
        self._missing_pose[seq] = missing
        out = np.stack(poses)
        self._pose_cache[seq] = out
        return out.copy()

    def missing_pose_frames(self, seq: str) -> List[int]:
        """Frame ids of ``seq`` whose pose was filled from a later frame."""
        if seq not in self._missing_pose:
            self.odom_radar_poses(seq)
        return list(self._missing_pose[seq])

    def trajectory(self, seq: str) -> np.ndarray:
        """float64 ``[F, 4, 4]`` absolute ground-truth poses in the first frame's radar frame:
        ``G_k = inv(T_odom_radar_0) @ T_odom_radar_k`` (G_0 = I; the evaluator's reference)."""
        P = self.odom_radar_poses(seq)
        G = invert_pose(P[0])[None] @ P
        G[:, :3, :3] = orthonormalize(G[:, :3, :3])
        return G

    def relative_poses(self, seq: str) -> np.ndarray:
        """float64 ``[F-1, 4, 4]`` ground truth ``T_{k<-k+1} = inv(T_odom_radar_k) @ T_odom_radar_{k+1}``."""
        P = self.odom_radar_poses(seq)
        T = invert_pose(P[:-1]) @ P[1:]
        T[:, :3, :3] = orthonormalize(T[:, :3, :3])
        T[:, 3] = (0.0, 0.0, 0.0, 1.0)
        return T

    def iter_frames(self, seq: str) -> Iterator[VodFrame]:
        """Yield every frame of ``seq`` in order with its scan, calibration and pose."""
        P = self.odom_radar_poses(seq)
        for i, fid in enumerate(self.frame_ids(seq)):
            yield VodFrame(sequence=seq, index=i, frame_id=fid, radar=self.radar(fid), calib=self.calib(fid),
                           T_odom_radar=P[i], image_path=self.image_path(fid))


def radar_point_stats(points: np.ndarray) -> Dict[str, float]:
    """Summary statistics of one radar scan ``[N, 7]`` (what notes/model-and-data.md 1.2 lists)."""
    r = np.linalg.norm(points[:, :3], axis=1)
    return {
        "n": float(len(points)),
        "range_p50": float(np.percentile(r, 50)) if len(r) else math.nan,
        "range_p95": float(np.percentile(r, 95)) if len(r) else math.nan,
        "rcs_min": float(points[:, 3].min()) if len(r) else math.nan,
        "rcs_max": float(points[:, 3].max()) if len(r) else math.nan,
        "vr_min": float(points[:, 4].min()) if len(r) else math.nan,
        "vr_max": float(points[:, 4].max()) if len(r) else math.nan,
    }
