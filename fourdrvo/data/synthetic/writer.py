"""Writes frames in the exact View-of-Delft layout (see fourdrvo.data.vod for the format).

``radar/training/{velodyne,calib,image_2,pose}``, ``lidar/training/{velodyne,calib,image_2,pose}``,
``clips/<name>.txt`` (one frame id per line, CMFlow style) and ``clips/split.json``.
"""
from __future__ import annotations

import json
import os
from typing import Dict, Iterable, List

import numpy as np

from fourdrvo.data.vod import frame_stem
from fourdrvo.io import write_file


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
        write_file(self._path("radar", "velodyne", frame_id, ".bin"), radar.tobytes())
        write_file(self._path("lidar", "velodyne", frame_id, ".bin"), np.ascontiguousarray(lidar, dtype="<f4").tobytes())
        for sensor, calib in (("radar", radar_calib), ("lidar", lidar_calib)):
            write_file(self._path(sensor, "calib", frame_id, ".txt"), calib)
            write_file(self._path(sensor, "pose", frame_id, ".json"), pose)
            write_file(self._path(sensor, "image_2", frame_id, ".jpg"), jpeg)

    def write_clip(self, name: str, frame_ids: Iterable[int]) -> None:
        write_file(os.path.join(self.root, "clips", f"{name}.txt"), "".join(f"{frame_stem(i)}\n" for i in frame_ids))

    def write_split(self, split: Dict[str, List[str]]) -> None:
        write_file(os.path.join(self.root, "clips", "split.json"), json.dumps(split, indent=1) + "\n")
