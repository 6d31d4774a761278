"""Synthetic View-of-Delft-format dataset generation (clips of frames, written with VodWriter).

Determinism: clip ``c`` of seed ``S`` draws its trajectory, scene and per-frame detection counts
from ``default_rng([S, c, 0])``, its textures from ``default_rng([S, c, 1])``, frame ``k``'s radar
noise from ``default_rng([S, c, 2, k])`` and its domain randomisation (rig, scene type, driving
style, sensor noise, camera look) from ``default_rng([S, c, 4])``, so any split of the work over
processes writes the same bytes. A clip given by a :class:`ClipSpec` (the held-out test set,
``configs/synthetic_testset.json``) uses ``[spec.seed, 0, ...]`` instead.

Seed spaces: dataset seeds (``--seed``) are below :data:`TEST_SEED_BASE`, test-set clip seeds at
or above it, so no training or validation clip can equal a test clip; :class:`SynthConfig` refuses
a dataset seed in the test space unless ``allow_test_seeds`` is set.

Output safety: ``generate_dataset`` refuses a non-empty output folder; with ``overwrite=True`` it
first removes exactly the files listed in that folder's ``synth_manifest.json`` (written by an
earlier run, before any data file) and refuses if anything else is there.
"""
from __future__ import annotations

import json
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from fourdrvo.data.synthetic.camera import Renderer
from fourdrvo.data.synthetic.radar import PROFILES, RadarProfile, simulate_scan, surface_points
from fourdrvo.data.synthetic.rig import Rig, random_rig, vod_rig
from fourdrvo.data.synthetic.scene import PRESETS, Scene, build_scene
from fourdrvo.data.synthetic.trajectory import DrivingStyle, Trajectory, random_style, simulate_trajectory
from fourdrvo.data.synthetic.writer import MANIFEST, VodWriter, format_calib, format_pose, prepare_output
from fourdrvo.data.vod import VOD_IMAGE_SIZE, VOD_P2, VOD_T_CAM_LIDAR, VOD_T_CAM_RADAR, Calibration
from fourdrvo.geometry import euler_to_matrix, invert_pose, make_pose

#: dataset seeds live below this, test-set clip seeds at or above it
TEST_SEED_BASE = 1_000_000
#: scene types drawn per clip (old town and city streets are the most common in Delft)
SCENE_WEIGHTS = {"old_town": 0.25, "street": 0.35, "wide_road": 0.15, "campus": 0.15, "parking": 0.10}


@dataclass(frozen=True)
class ClipSpec:
    """One explicitly specified clip (the held-out test set): its seed (>= TEST_SEED_BASE), frame
    count, scene type, a manoeuvre script (see ``trajectory._maneuvers``), the initial speed and
    a description of what it covers."""

    name: str
    seed: int
    n_frames: int
    scene: str = "street"
    script: Tuple[dict, ...] = ()
    v0: float = 5.0
    covers: str = ""


def load_clip_specs(path: str) -> List[ClipSpec]:
    """``configs/synthetic_testset.json`` -> clip specs (ValueError naming the file and entry)."""
    with open(path) as f:
        try:
            doc = json.load(f)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
    out = []
    for i, c in enumerate(doc.get("clips", [])):
        try:
            spec = ClipSpec(name=str(c["name"]), seed=int(c["seed"]), n_frames=int(c["frames"]),
                            scene=str(c.get("scene", "street")), script=tuple(c.get("script", ())),
                            v0=float(c.get("v0", 5.0)), covers=str(c.get("covers", "")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: clips[{i}] is malformed ({exc!r}); needs name, seed, frames") from None
        if spec.seed < TEST_SEED_BASE:
            raise ValueError(f"{path}: clips[{i}] seed {spec.seed} is below TEST_SEED_BASE={TEST_SEED_BASE}")
        if spec.scene not in PRESETS:
            raise ValueError(f"{path}: clips[{i}] scene {spec.scene!r} unknown; choose from {sorted(PRESETS)}")
        out.append(spec)
    if not out:
        raise ValueError(f"{path}: no clips listed")
    return out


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
        randomize: draw the rig, scene type, driving style, radar noise levels and camera look
            per clip (True by default); False keeps VoD's rig (``T_cam_radar`` as given), the
            "street" scene, the default style and the profile's noise.
        clip_specs: explicit clips (the test set) instead of ``n_clips`` random ones.
        allow_test_seeds: permit a dataset ``seed`` >= TEST_SEED_BASE (the test-set space).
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
    randomize: bool = True
    clip_specs: Optional[Tuple[ClipSpec, ...]] = None
    allow_test_seeds: bool = False

    def __post_init__(self):
        if self.clip_specs is not None:
            self.clip_specs = tuple(self.clip_specs)
            self.n_clips = len(self.clip_specs)
        if self.seed >= TEST_SEED_BASE and not self.allow_test_seeds:
            raise ValueError(f"seed: {self.seed} is in the held-out test-set seed space (>= {TEST_SEED_BASE}); "
                             "training / validation data must use seeds below it (allow_test_seeds to override)")
        if self.seed < 0:
            raise ValueError(f"seed: must be >= 0, got {self.seed}")
        if self.clip_specs is None and (isinstance(self.n_clips, bool) or not isinstance(self.n_clips, int)
                                        or self.n_clips < 1):
            raise ValueError(f"n_clips: must be an integer >= 1, got {self.n_clips!r}")
        size = tuple(self.image_size) if isinstance(self.image_size, (tuple, list)) else ()
        if len(size) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 16
                                     for v in size):
            raise ValueError(f"image_size: expected two integers >= 16 (W, H), got {self.image_size!r}")
        self.image_size = (int(size[0]), int(size[1]))
        sp = tuple(self.split) if isinstance(self.split, (tuple, list)) else ()
        if len(sp) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1
                                   for v in sp) or abs(sum(sp) - 1.0) > 1e-6:
            raise ValueError(f"split: expected three fractions in [0, 1] summing to 1 (train, val, test), "
                             f"got {self.split!r}")
        self.split = tuple(float(v) for v in sp)

    def frames_of(self, c: int) -> int:
        return self.clip_specs[c].n_frames if self.clip_specs else self.n_frames

    def first_id_of(self, c: int) -> int:
        return self.first_frame_id + sum(self.frames_of(i) for i in range(c))

    def total_frames(self) -> int:
        return sum(self.frames_of(c) for c in range(self.n_clips))

    def clip_key(self, c: int) -> Tuple[int, int]:
        """The seed entropy prefix of clip c (see the module docstring)."""
        return (self.clip_specs[c].seed, 0) if self.clip_specs else (self.seed, c)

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
        if self.clip_specs:
            return [s.name for s in self.clip_specs]
        return [f"{self.clip_prefix}_{c:03d}" for c in range(self.n_clips)]

    def split_table(self) -> Dict[str, List[str]]:
        names = self.clip_names()
        if self.clip_specs:
            return {"train": [], "val": [], "test": names}
        n = len(names)
        # Rounded shares; from 2 (test) or 3 (val) clips on, a split with a share gets a clip even
        # where it rounds to none; a split that is everything (a validation set: 0 1 0) gets every clip.
        n_test = int(round(self.split[2] * n))
        n_test = max(n_test, 1) if n >= 2 and self.split[2] > 0 else n_test
        n_val = int(round(self.split[1] * n))
        n_val = max(1, n_val) if n >= 3 and self.split[1] > 0 else n_val
        n_val = min(n_val, n - n_test)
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


@dataclass(frozen=True)
class CameraLook:
    """Per-clip camera rendition: exposure gain, per-channel (BGR) colour gains, gamma, Gaussian
    blur (sigma in rendered pixels; 0 = none) and sensor noise (std, grey levels)."""

    gain: float = 1.0
    colour: Tuple[float, float, float] = (1.0, 1.0, 1.0)
    gamma: float = 1.0
    blur: float = 0.0
    noise: float = 0.0

    def apply(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.blur > 0.05:
            img = cv2.GaussianBlur(img, (0, 0), self.blur)
        lut = np.arange(256, dtype=np.float64) / 255.0
        # one 3-channel table: cv2.LUT maps each channel through its own column
        table = np.stack([np.clip(255.0 * (lut ** self.gamma) * self.gain * self.colour[ch], 0, 255).astype(np.uint8)
                          for ch in range(3)], axis=1)
        img = cv2.LUT(img, table[:, None, :])
        if self.noise > 0.05:
            n = rng.normal(0.0, self.noise, img.shape[:2]).astype(np.float32)
            out = img.astype(np.float32)
            out += n[..., None]
            img = np.clip(out, 0, 255, out=out).astype(np.uint8)
        return img


def random_look(rng: np.random.Generator) -> CameraLook:
    return CameraLook(gain=float(rng.uniform(0.65, 1.35)), colour=tuple(float(v) for v in rng.uniform(0.88, 1.12, 3)),
                      gamma=float(rng.uniform(0.8, 1.25)), blur=float(rng.choice([0.0, rng.uniform(0.3, 1.6)])),
                      noise=float(rng.uniform(0.0, 5.0)))


def random_noise_profile(rng: np.random.Generator, base: RadarProfile) -> RadarProfile:
    """The base profile with this clip's sensor noise levels and false-return rates (a spread
    around the base values: sensors, weather and mounting differ between drives)."""
    f = lambda lo, hi: float(rng.uniform(lo, hi))
    share = lambda v: min(v, 1.0)       # a base share near 1 stays a share
    return replace(base, sigma_range=base.sigma_range * f(0.7, 1.4), sigma_az_deg=base.sigma_az_deg * f(0.7, 1.4),
                   sigma_el_deg=base.sigma_el_deg * f(0.85, 1.2), sigma_vr=base.sigma_vr * f(0.6, 1.6),
                   el_outlier_frac=share(base.el_outlier_frac * f(0.5, 1.5)),
                   clutter_frac=share(base.clutter_frac * f(0.6, 1.6)),
                   ghost_frac=share(base.ghost_frac * f(0.5, 1.6)), sidelobe_frac=share(base.sidelobe_frac * f(0.5, 1.6)),
                   score_temperature=base.score_temperature * f(0.8, 1.2))


class ClipSimulator:
    """Trajectory + world + rig + renderer of one clip; ``frame(k)`` produces frame k's files.

    Attributes set per clip: ``rig`` (:class:`fourdrvo.data.synthetic.rig.Rig`), ``scene_type``,
    ``style`` (driving), ``profile`` (radar noise levels), ``look`` (camera), ``T_cam_radar``.
    """

    def __init__(self, cfg: SynthConfig, clip_index: int, with_images: bool = True):
        self.cfg, self.c = cfg, clip_index
        key = list(cfg.clip_key(clip_index))
        spec = cfg.clip_specs[clip_index] if cfg.clip_specs else None
        self.n_frames = cfg.frames_of(clip_index)
        base = cfg.radar_profile()
        rr = np.random.default_rng(key + [4])
        if cfg.randomize:
            self.rig: Rig = random_rig(rr)
            names = list(SCENE_WEIGHTS)
            self.scene_type = spec.scene if spec else str(rr.choice(names, p=list(SCENE_WEIGHTS.values())))
            self.style: DrivingStyle = random_style(rr)
            self.profile = random_noise_profile(rr, base)
            self.look = random_look(rr)
            self.T_cam_radar = self.rig.T_cam_radar()
        else:
            self.rig = replace(vod_rig(), radar_height=base.radar_height)
            self.scene_type = spec.scene if spec else "street"
            self.style = DrivingStyle()
            self.profile = base
            self.look = CameraLook()
            self.T_cam_radar = np.asarray(cfg.T_cam_radar, dtype=np.float64)
        self.profile = replace(self.profile, radar_height=self.rig.radar_height)
        rng = np.random.default_rng(key + [0])
        self.traj: Trajectory = simulate_trajectory(rng, self.n_frames, style=self.style,
                                                    script=spec.script if spec else (),
                                                    v0=spec.v0 if spec else None)
        self.scene: Scene = build_scene(rng, self.traj, density=cfg.density, preset=self.scene_type)
        lo, hi = self.profile.n_fov
        x = np.empty(self.n_frames)
        x[0] = rng.standard_normal()
        for k in range(1, self.n_frames):          # smoothly varying detection count (AR(1))
            x[k] = 0.9 * x[k - 1] + np.sqrt(1 - 0.81) * rng.standard_normal()
        self.n_target = np.round((lo + hi) / 2 + (hi - lo) / 2 * np.tanh(0.8 * x)).astype(int)
        self.T_body_radar = self.rig.T_body_radar()
        self.T_body_cam = self.T_body_radar @ invert_pose(self.T_cam_radar)
        self.T_odom_radar = self.traj.T_world_body @ self.T_body_radar
        # radar velocity: the body's plus the yaw-rate lever-arm term w x r (r = body -> radar, world)
        r_w = np.einsum("kij,j->ki", self.traj.T_world_body[:, :3, :3], self.T_body_radar[:3, 3])
        w = self.traj.yaw_rate
        self.v_radar_world = self.traj.v_world + np.stack([-w * r_w[:, 1], w * r_w[:, 0], np.zeros_like(w)], axis=1)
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
                                 np.random.default_rng(key + [1])) if with_images else None
        self.radar_calib = format_calib(self.P2, self.T_cam_radar)
        self.lidar_calib = format_calib(self.P2, VOD_T_CAM_LIDAR)
        self._key = key

    def rig_record(self) -> str:
        """The clip's ``clips/<name>.rig.json``: rig, scene type, style and radar noise levels."""
        d = json.loads(self.rig.to_json())
        d["scene_type"] = self.scene_type
        d["driving_style"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(self.style).items()}
        d["radar_profile"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(self.profile).items()}
        d["camera_look"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(self.look).items()}
        return json.dumps(d, indent=1) + "\n"

    def frame_id(self, k: int) -> int:
        return self.cfg.first_id_of(self.c) + k

    def radar(self, k: int) -> Tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng(self._key + [2, k])
        return simulate_scan(self.scene, self.T_odom_radar[k], self.v_radar_world[k], float(self.traj.times[k]),
                             int(self.n_target[k]), rng, self.profile, self.calib, self.cfg.image_size)

    def image(self, k: int) -> np.ndarray:
        T_world_cam = self.T_odom_radar[k] @ invert_pose(self.T_cam_radar)
        img = self.renderer.render(T_world_cam, float(self.traj.times[k]))
        img = self.look.apply(img, np.random.default_rng(self._key + [5, k]))
        if self.render_size != tuple(self.cfg.image_size):
            img = cv2.resize(img, tuple(self.cfg.image_size), interpolation=cv2.INTER_LINEAR)
        return img

    def _lidar_scan(self, k: int) -> np.ndarray:
        """Geometry-only LiDAR stand-in float32 ``[M, 4]`` (x, y, z, reflectance) in the LiDAR
        frame: points on the surfaces within 60 m plus a ground ring. It exists so the lidar/
        folder is complete for tools that expect it; fourdrvo never reads it."""
        n = self.cfg.lidar_points
        if n <= 0:
            return np.zeros((0, 4), np.float32)
        rng = np.random.default_rng(self._key + [3, k])
        T_world_lidar = self.T_odom_radar[k] @ invert_pose(self.T_cam_radar) @ VOD_T_CAM_LIDAR
        o = T_world_lidar[:3, 3]
        pts = surface_points(self.scene, self.T_odom_radar[k], float(self.traj.times[k]), rng)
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


#: thread pools that would otherwise start one thread per core in every worker process
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
              "VECLIB_MAXIMUM_THREADS")


def _init_worker():
    # The env (THREAD_ENV = 1) was set before the process started, so numpy's BLAS read it at
    # import; OpenCV and torch (if something imported it) are capped here.
    cv2.setNumThreads(1)
    import sys
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _work(args):
    cfg, out, c, k0, k1 = args
    sim = ClipSimulator(cfg, c)
    w = VodWriter(out)
    for k in range(k0, k1):
        sim.write_frame(w, k)
    return k1 - k0


def planned_files(cfg: SynthConfig) -> List[str]:
    """Every file (relative to the output root) a run of ``cfg`` writes, the manifest included."""
    from fourdrvo.data.vod import frame_stem

    files = [MANIFEST]
    for c, name in enumerate(cfg.clip_names()):
        files += [f"clips/{name}.txt", f"clips/{name}.rig.json"]
        for k in range(cfg.frames_of(c)):
            stem = frame_stem(cfg.first_id_of(c) + k)
            for sensor in ("radar", "lidar"):
                files += [f"{sensor}/training/velodyne/{stem}.bin", f"{sensor}/training/calib/{stem}.txt",
                          f"{sensor}/training/image_2/{stem}.jpg", f"{sensor}/training/pose/{stem}.json"]
    files.append("clips/split.json")
    return files


def generate_dataset(out: str, cfg: SynthConfig, workers: int = 1, progress: bool = True,
                     keep_kinds: bool = False, overwrite: bool = False) -> List[ClipTruth]:
    """Write ``cfg.n_clips`` clips under ``out`` (VoD layout + clips/ with ``<name>.txt``,
    ``<name>.rig.json`` and ``split.json``, + ``synth_manifest.json``).

    ``out`` must be empty or absent; with ``overwrite`` a folder an earlier run wrote is replaced
    (only the files of its manifest are removed; anything else there makes it refuse). Returns the
    generator's ground truth per clip (true ``T_odom_radar`` per frame). With ``workers > 1``
    clips are cut into chunks of frames that run in separate processes.
    """
    from tqdm import tqdm

    for c in range(cfg.n_clips):
        if cfg.frames_of(c) < 2:
            raise ValueError("n_frames must be >= 2 (odometry needs frame pairs)")
    cfg.radar_profile()
    files = planned_files(cfg)
    prepare_output(out, files, overwrite)
    writer = VodWriter(out)
    truths = []
    bar = tqdm(total=cfg.total_frames(), unit="frame", desc="synth", disable=not progress)
    sims = []
    if workers <= 1:
        for c in range(cfg.n_clips):
            sim = ClipSimulator(cfg, c)
            kinds = []
            for k in range(sim.n_frames):
                kk = sim.write_frame(writer, k, keep_kinds)
                if keep_kinds:
                    kinds.append(kk)
                bar.update(1)
            sims.append(sim)
            truths.append(ClipTruth(cfg.clip_names()[c], [sim.frame_id(k) for k in range(sim.n_frames)],
                                    sim.T_odom_radar.copy(), kinds))
    else:
        # as few tasks as keep every worker busy: each task pays a process start and a scene build
        tasks = []
        for c in range(cfg.n_clips):
            nf = cfg.frames_of(c)
            per_clip = max(1, -(-workers // cfg.n_clips))
            chunk = max(-(-nf // per_clip), 1)
            tasks += [(cfg, out, c, k0, min(k0 + chunk, nf)) for k0 in range(0, nf, chunk)]
        saved = {k: os.environ.get(k) for k in THREAD_ENV}
        os.environ.update({k: "1" for k in THREAD_ENV})
        try:
            # spawn, not fork: forking a process that already runs OpenCV / torch thread pools can deadlock
            with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=_init_worker) as ex:
                for n in ex.map(_work, tasks):
                    bar.update(n)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        for c in range(cfg.n_clips):
            sim = ClipSimulator(cfg, c, with_images=False)
            sims.append(sim)
            truths.append(ClipTruth(cfg.clip_names()[c], [sim.frame_id(k) for k in range(sim.n_frames)],
                                    sim.T_odom_radar.copy()))
    bar.close()
    for t, sim in zip(truths, sims):
        writer.write_clip(t.name, t.frame_ids)
        writer.write_text(f"clips/{t.name}.rig.json", sim.rig_record())
    writer.write_split(cfg.split_table())
    writer.finish_manifest(files)
    return truths
