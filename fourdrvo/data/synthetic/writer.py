"""Writes frames in the exact View-of-Delft layout (see fourdrvo.data.vod for the format).

``radar/training/{velodyne,calib,image_2,pose}``, ``lidar/training/{velodyne,calib,image_2,pose}``,
``clips/<name>.txt`` (one frame id per line, CMFlow style), ``clips/<name>.rig.json`` (the clip's
sensor rig, see ``rig.py``) and ``clips/split.json``; ``synth_manifest.json`` at the root lists
every file of the dataset (written before the first data file, ``"complete": true`` at the end),
so that a later ``--overwrite`` removes exactly those and nothing a user put there. Every file is
written to a temporary name and renamed into place (a reader never sees half a file).
"""
from __future__ import annotations

import json
import os
from typing import Dict, Iterable, List, Sequence, Union

import numpy as np

from fourdrvo.data.vod import frame_stem
from fourdrvo.io import TEMP_PREFIX, write_file

MANIFEST = "synth_manifest.json"


def _atomic_write(path: str, data: Union[bytes, str]) -> None:
    # Per file write-then-rename, without the fsync of io.atomic_write: a dataset is thousands of
    # files, and the manifest's "complete" flag (set last) tells whether all of them were written.
    # io.write_file names the file in a disk error.
    tmp = os.path.join(os.path.dirname(path), f"{TEMP_PREFIX}{os.path.basename(path)}.{os.getpid()}")
    try:
        write_file(tmp, data)
    except OSError:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    try:
        os.replace(tmp, path)
    except OSError as exc:
        os.remove(tmp)
        raise OSError(exc.errno, f"{path}: {exc.strerror}") from exc


def _written_name(rel: str) -> str:
    """The file a temporary file of :func:`_atomic_write` was going to become (else ``rel``)."""
    d, _, b = rel.rpartition("/")
    if b.startswith(TEMP_PREFIX):
        b = b[len(TEMP_PREFIX):].rpartition(".")[0]
    return f"{d}/{b}" if d else b


def _write_manifest(root: str, files: Sequence[str], complete: bool) -> None:
    doc = {"writer": "fourdrvo synth", "complete": complete, "files": list(files)}
    _atomic_write(os.path.join(root, MANIFEST), (json.dumps(doc, indent=0) + "\n").encode())


def _walk_files(root: str) -> List[str]:
    out = []
    for d, _, fs in os.walk(root):
        out += [os.path.relpath(os.path.join(d, f), root).replace(os.sep, "/") for f in fs]
    return sorted(out)


def prepare_output(root: str, files: Sequence[str], overwrite: bool) -> None:
    """Make ``root`` ready for a dataset of ``files`` (relative paths) and write its manifest.

    An absent or empty folder is used as is. A non-empty one is refused unless ``overwrite``; then
    its ``synth_manifest.json`` must exist and list every file in it (else: refused, nothing
    removed), and exactly those files are removed (and the folders left empty by that).
    Raises ``FileExistsError`` naming the folder and the reason.
    """
    root = os.fspath(root)
    if os.path.exists(root) and not os.path.isdir(root):
        raise FileExistsError(f"--out: {root} exists and is not a folder")
    present = _walk_files(root) if os.path.isdir(root) else []
    if present:
        if not overwrite:
            raise FileExistsError(f"--out: {root} is not empty; choose an empty folder, or pass --overwrite to "
                                  f"replace a dataset fourdrvo synth wrote there (only the files its {MANIFEST} lists "
                                  "are removed)")
        man = os.path.join(root, MANIFEST)
        if not os.path.isfile(man):
            raise FileExistsError(f"--out: {root} has no {MANIFEST}: it was not written by fourdrvo synth, so "
                                  "--overwrite removes nothing there; choose another folder")
        try:
            with open(man) as f:
                listed = set(json.load(f)["files"])
        except (ValueError, KeyError, TypeError) as exc:
            raise FileExistsError(f"--out: {man} is unreadable ({exc!r}); nothing removed") from None
        # temporary files of an interrupted write of a listed file are ours too
        foreign = [p for p in present if p not in listed and _written_name(p) not in listed]
        if foreign:
            raise FileExistsError(f"--out: {root} holds {len(foreign)} file(s) fourdrvo synth did not write "
                                  f"(e.g. {foreign[0]}); nothing removed, move them away first")
        for p in present:
            os.remove(os.path.join(root, p))
        for d, _, _ in sorted(os.walk(root), key=lambda x: -len(x[0])):
            if d != root and not os.listdir(d):
                os.rmdir(d)
    os.makedirs(root, exist_ok=True)
    _write_manifest(root, files, complete=False)


def _fmt(x: float) -> str:
    # repr round-trips float64 exactly; VoD files use plain decimal notation
    return repr(float(x))


def format_calib(P2: np.ndarray, T_cam_sensor: np.ndarray) -> str:
    """The 7-line KITTI calib text: P0..P3 (all = P2), R0_rect = I, Tr_velo_to_cam = T_cam_sensor[:3],
    Tr_imu_to_velo empty (as in VoD). Single spaces, one entry per line."""
    p = " ".join(_fmt(v) for v in np.asarray(P2, dtype=np.float64).reshape(-1))
    tr = " ".join(_fmt(v) for v in np.asarray(T_cam_sensor, dtype=np.float64)[:3].reshape(-1))
    lines = [f"P0: {p}", f"P1: {p}", f"P2: {p}", f"P3: {p}",
             "R0_rect: 1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0", f"Tr_velo_to_cam: {tr}", "Tr_imu_to_velo:"]
    return "\n".join(lines) + "\n"


def format_pose(odom_to_camera: np.ndarray, map_to_camera: np.ndarray, utm_to_camera: np.ndarray) -> str:
    """Three JSON objects, one per line (camera -> world, row-major 4x4)."""
    out = []
    for key, T in (("odomToCamera", odom_to_camera), ("mapToCamera", map_to_camera), ("UTMToCamera", utm_to_camera)):
        out.append(json.dumps({key: [float(v) for v in np.asarray(T, dtype=np.float64).reshape(-1)]}))
    return "\n".join(out) + "\n"


class VodWriter:
    """Writes one VoD root. Folders are created on construction."""

    SUBDIRS = ("velodyne", "calib", "image_2", "pose")

    def __init__(self, root: str):
        self.root = os.fspath(root)
        for sensor in ("radar", "lidar"):
            for sub in self.SUBDIRS:
                os.makedirs(os.path.join(self.root, sensor, "training", sub), exist_ok=True)
        os.makedirs(os.path.join(self.root, "clips"), exist_ok=True)

    def _path(self, sensor, sub, frame_id, ext):
        return os.path.join(self.root, sensor, "training", sub, frame_stem(frame_id) + ext)

    def write_frame(self, frame_id: int, radar: np.ndarray, jpeg: bytes, radar_calib: str, lidar_calib: str,
                    pose: str, lidar: np.ndarray) -> None:
        """radar float32 ``[N, 7]``; lidar float32 ``[M, 4]``; jpeg = encoded image bytes (written to
        both image_2 folders, as VoD ships identical copies); pose text goes to both pose folders."""
        radar = np.ascontiguousarray(radar, dtype="<f4")
        if radar.ndim != 2 or radar.shape[1] != 7:
            raise ValueError(f"radar must be [N, 7], got {radar.shape}")
        _atomic_write(self._path("radar", "velodyne", frame_id, ".bin"), radar.tobytes())
        _atomic_write(self._path("lidar", "velodyne", frame_id, ".bin"),
                      np.ascontiguousarray(lidar, dtype="<f4").tobytes())
        for sensor, calib in (("radar", radar_calib), ("lidar", lidar_calib)):
            _atomic_write(self._path(sensor, "calib", frame_id, ".txt"), calib.encode())
            _atomic_write(self._path(sensor, "pose", frame_id, ".json"), pose.encode())
            _atomic_write(self._path(sensor, "image_2", frame_id, ".jpg"), jpeg)

    def write_text(self, rel: str, text: str) -> None:
        """A text file at ``rel`` (relative to the root; its folder must exist)."""
        _atomic_write(os.path.join(self.root, rel), text.encode())

    def write_clip(self, name: str, frame_ids: Iterable[int]) -> None:
        self.write_text(f"clips/{name}.txt", "".join(f"{frame_stem(i)}\n" for i in frame_ids))

    def write_split(self, split: Dict[str, List[str]]) -> None:
        self.write_text("clips/split.json", json.dumps(split, indent=1) + "\n")

    def finish_manifest(self, files: Sequence[str]) -> None:
        """Mark the dataset complete (every listed file is written)."""
        _write_manifest(self.root, files, complete=True)
