"""Synthetic View-of-Delft-format dataset generation (clips of frames, written with VodWriter).

Determinism: clip ``c`` of seed ``S`` draws its trajectory, scene and per-frame detection counts
from ``default_rng([S, c, 0])``, its textures from ``default_rng([S, c, 1])`` and frame ``k``'s radar
noise from ``default_rng([S, c, 2, k])``, so any split of the work over processes writes the same
bytes.
"""
from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from fourdrvo.data.synthetic.camera import Renderer
from fourdrvo.data.synthetic.radar import PROFILES, RadarProfile, simulate_scan
from fourdrvo.data.synthetic.scene import Scene, build_scene
from fourdrvo.data.synthetic.trajectory import Trajectory, simulate_trajectory
from fourdrvo.data.synthetic.writer import VodWriter, format_calib, format_pose
from fourdrvo.data.vod import VOD_IMAGE_SIZE, VOD_P2, VOD_T_CAM_LIDAR, VOD_T_CAM_RADAR, Calibration
from fourdrvo.geometry import euler_to_matrix, invert_pose, make_pose


@dataclass
class SynthConfig:
    """Generator settings.

    Attributes:
        n_clips, n_frames: clips and frames per clip; frame ids are consecutive from
            ``first_frame_id`` (clip c covers ``first + c * n_frames ...``).
        seed: everything is a function of it.
        profile: "vod" (150-350 points per frame in the camera FOV) or "dense" (about 512, the
            paper's in-house radar), or a RadarProfile.
        image_size: (width, height); P2 is VoD's scaled to it. Default VoD's 1936 x 1216.
        T_cam_radar: radar -> camera extrinsics written as Tr_velo_to_cam (default VoD's).
        missing_start_poses: write that many empty pose files at the start of every clip (the VoD
            quirk the reader fills from the next frame); 0 by default.
        lidar_points: size of the LiDAR stand-in scan (see ``_lidar_scan``); 0 writes empty scans.
        split: fractions (train, val, test) of the clips; the last clips are test, then val.
        render_scale: the camera image is rendered at this fraction of ``image_size`` and resized
            up to it (0.5 by default: keeps generation >= 5 frames/s at 1936 x 1216; the model's
            input is 640 x 400, below the rendered resolution).
    """

    n_clips: int = 4
    n_frames: int = 100
    seed: int = 0
    profile: object = "vod"
    image_size: Tuple[int, int] = VOD_IMAGE_SIZE
    T_cam_radar: np.ndarray = field(default_factory=lambda: VOD_T_CAM_RADAR.copy())
    jpeg_quality: int = 90
    missing_start_poses: int = 0
    lidar_points: int = 4096
    first_frame_id: int = 0
    clip_prefix: str = "synth"
    split: Tuple[float, float, float] = (0.6, 0.15, 0.25)
    density: float = 1.0
    render_scale: float = 0.5

    def radar_profile(self) -> RadarProfile:
        if isinstance(self.profile, RadarProfile):
            return self.profile
        if self.profile not in PROFILES:
            raise ValueError(f"unknown radar profile {self.profile!r}; choose from {sorted(PROFILES)}")
        return PROFILES[self.profile]

    def P2(self) -> np.ndarray:
        W, H = self.image_size
        P = VOD_P2.copy()
        P[0] *= W / VOD_IMAGE_SIZE[0]
        P[1] *= H / VOD_IMAGE_SIZE[1]
        return P

    def clip_names(self) -> List[str]:
        return [f"{self.clip_prefix}_{c:03d}" for c in range(self.n_clips)]

    def split_table(self) -> Dict[str, List[str]]:
        names = self.clip_names()
        n = len(names)
        n_test = int(round(self.split[2] * n)) if n >= 2 else 0
        n_val = max(1, int(round(self.split[1] * n))) if n >= 3 and self.split[1] > 0 else 0
        n_test = max(n_test, 1) if n >= 2 and self.split[2] > 0 else n_test
        n_train = n - n_val - n_test
        return {"train": names[:n_train], "val": names[n_train:n_train + n_val], "test": names[n_train + n_val:]}


@dataclass
class ClipTruth:
    """What the generator knows about a clip: ``T_odom_radar [M, 4, 4]`` true radar poses,
    ``frame_ids``; ``kinds`` per frame (scene kind of every written radar point) when kept."""

    name: str
    frame_ids: List[int]
    T_odom_radar: np.ndarray
    kinds: List[np.ndarray] = field(default_factory=list)


class ClipSimulator:
    """Trajectory + world + renderer of one clip; ``frame(k)`` produces frame k's files."""

    def __init__(self, cfg: SynthConfig, clip_index: int, with_images: bool = True):
        self.cfg, self.c = cfg, clip_index
        self.profile = cfg.radar_profile()
        rng = np.random.default_rng([cfg.seed, clip_index, 0])
        self.traj: Trajectory = simulate_trajectory(rng, cfg.n_frames)
        self.scene: Scene = build_scene(rng, self.traj, density=cfg.density)
        lo, hi = self.profile.n_fov
        x = np.empty(cfg.n_frames)
        x[0] = rng.standard_normal()
        for k in range(1, cfg.n_frames):          # smoothly varying detection count (AR(1))
            x[k] = 0.9 * x[k - 1] + np.sqrt(1 - 0.81) * rng.standard_normal()
        self.n_target = np.round((lo + hi) / 2 + (hi - lo) / 2 * np.tanh(0.8 * x)).astype(int)
        self.T_cam_radar = np.asarray(cfg.T_cam_radar, dtype=np.float64)
        self.T_body_radar = make_pose(np.eye(3), np.array([0.0, 0.0, self.profile.radar_height]))
        self.T_odom_radar = self.traj.T_world_body @ self.T_body_radar
        self.P2 = cfg.P2()
        self.calib = Calibration(P2=self.P2, T_cam_radar=self.T_cam_radar)
        # fixed map and UTM frames (VoD ships all three; only odomToCamera is used for odometry)
        self.T_map_odom = make_pose(euler_to_matrix(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])),
                                    np.array([rng.uniform(-500, 500), rng.uniform(-500, 500), 0.0]))
        self.T_utm_map = make_pose(euler_to_matrix(np.array([0.0, 0.0, np.deg2rad(1.1)])),
                                   np.array([593412.0, 5762384.0, 2.1]))
        W, H = cfg.image_size
        self.render_size = (max(16, int(round(W * cfg.render_scale))), max(16, int(round(H * cfg.render_scale))))
        K_render = self.P2[:, :3].copy()
        K_render[0] *= self.render_size[0] / W
        K_render[1] *= self.render_size[1] / H
        self.renderer = Renderer(self.scene, K_render, self.render_size,
                                 np.random.default_rng([cfg.seed, clip_index, 1])) if with_images else None
        self.radar_calib = format_calib(self.P2, self.T_cam_radar)
        self.lidar_calib = format_calib(self.P2, VOD_T_CAM_LIDAR)

    def frame_id(self, k: int) -> int:
        return self.cfg.first_frame_id + self.c * self.cfg.n_frames + k

    def radar(self, k: int) -> Tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng([self.cfg.seed, self.c, 2, k])
        v_world = self.traj.v_world[k]         # the radar sits above the body origin: same velocity
        return simulate_scan(self.scene, self.T_odom_radar[k], v_world, float(self.traj.times[k]),
                             int(self.n_target[k]), rng, self.profile, self.calib, self.cfg.image_size)

    def image(self, k: int) -> np.ndarray:
        T_world_cam = self.T_odom_radar[k] @ invert_pose(self.T_cam_radar)
        img = self.renderer.render(T_world_cam, float(self.traj.times[k]))
        if self.render_size != tuple(self.cfg.image_size):
            img = cv2.resize(img, tuple(self.cfg.image_size), interpolation=cv2.INTER_LINEAR)
        return img

    def _lidar_scan(self, k: int) -> np.ndarray:
        """Geometry-only LiDAR stand-in float32 ``[M, 4]`` (x, y, z, reflectance) in the LiDAR
        frame: static scatterers within 60 m plus a ground ring. It exists so the lidar/ folder is
        complete for tools that expect it; fourdrvo never reads it."""
        n = self.cfg.lidar_points
        if n <= 0:
            return np.zeros((0, 4), np.float32)
        rng = np.random.default_rng([self.cfg.seed, self.c, 3, k])
        T_world_lidar = self.T_odom_radar[k] @ invert_pose(self.T_cam_radar) @ VOD_T_CAM_LIDAR
        o = T_world_lidar[:3, 3]
        sc = self.scene.sc_pos
        pts = sc[np.linalg.norm(sc[:, :2] - o[None, :2], axis=1) < 60.0]
        r = np.sqrt(rng.uniform(4.0, 900.0, n)); a = rng.uniform(-np.pi, np.pi, n)
        ground = np.stack([o[0] + r * np.cos(a), o[1] + r * np.sin(a), np.zeros(n)], axis=1)
        pts = np.concatenate([pts, ground])
        pts = pts[rng.permutation(len(pts))[:n]]
        p_l = (pts - o[None]) @ T_world_lidar[:3, :3]
        out = np.zeros((len(p_l), 4), np.float32)
        out[:, :3] = p_l
        out[:, 3] = rng.uniform(0.0, 1.0, len(p_l))
        return out

    def pose_text(self, k: int) -> str:
        if k < self.cfg.missing_start_poses:
            return ""
        T_odom_cam = self.T_odom_radar[k] @ invert_pose(self.T_cam_radar)
        T_map_cam = self.T_map_odom @ T_odom_cam
        return format_pose(T_odom_cam, T_map_cam, self.T_utm_map @ T_map_cam)

    def write_frame(self, writer: VodWriter, k: int, keep_kinds: bool = False) -> Optional[np.ndarray]:
        pts, kinds = self.radar(k)
        if self.renderer is not None:
            ok, buf = cv2.imencode(".jpg", self.image(k), [cv2.IMWRITE_JPEG_QUALITY, int(self.cfg.jpeg_quality)])
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            jpeg = buf.tobytes()
        else:
            jpeg = b""
        writer.write_frame(self.frame_id(k), pts, jpeg, self.radar_calib, self.lidar_calib, self.pose_text(k),
                           self._lidar_scan(k))
        return kinds if keep_kinds else None


def _work(args):
    cfg, out, c, k0, k1 = args
    cv2.setNumThreads(1)
    sim = ClipSimulator(cfg, c)
    w = VodWriter(out)
    for k in range(k0, k1):
        sim.write_frame(w, k)
    return k1 - k0


def generate_dataset(out: str, cfg: SynthConfig, workers: int = 1, progress: bool = True,
                     keep_kinds: bool = False) -> List[ClipTruth]:
    """Write ``cfg.n_clips`` clips of ``cfg.n_frames`` frames under ``out`` (VoD layout + clips/).

    Returns the generator's ground truth per clip (true ``T_odom_radar`` per frame). With
    ``workers > 1`` clips are cut into chunks of frames that run in separate processes.
    """
    from tqdm import tqdm

    if cfg.n_frames < 2:
        raise ValueError("n_frames must be >= 2 (odometry needs frame pairs)")
    cfg.radar_profile()
    writer = VodWriter(out)
    truths = []
    bar = tqdm(total=cfg.n_clips * cfg.n_frames, unit="frame", desc="synth", disable=not progress)
    if workers <= 1:
        for c in range(cfg.n_clips):
            sim = ClipSimulator(cfg, c)
            kinds = []
            for k in range(cfg.n_frames):
                kk = sim.write_frame(writer, k, keep_kinds)
                if keep_kinds:
                    kinds.append(kk)
                bar.update(1)
            truths.append(ClipTruth(cfg.clip_names()[c], [sim.frame_id(k) for k in range(cfg.n_frames)],
                                    sim.T_odom_radar.copy(), kinds))
    else:
        # as few tasks as keep every worker busy: each task pays a process start and a scene build
        per_clip = max(1, -(-workers // cfg.n_clips))
        chunk = -(-cfg.n_frames // per_clip)
        tasks = [(cfg, out, c, k0, min(k0 + chunk, cfg.n_frames))
                 for c in range(cfg.n_clips) for k0 in range(0, cfg.n_frames, chunk)]
        # spawn, not fork: forking a process that already runs OpenCV / torch thread pools can deadlock
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as ex:
            for n in ex.map(_work, tasks):
                bar.update(n)
        for c in range(cfg.n_clips):
            sim = ClipSimulator(cfg, c, with_images=False)
            truths.append(ClipTruth(cfg.clip_names()[c], [sim.frame_id(k) for k in range(cfg.n_frames)],
                                    sim.T_odom_radar.copy()))
    bar.close()
    for t in truths:
        writer.write_clip(t.name, t.frame_ids)
    writer.write_split(cfg.split_table())
    return truths
