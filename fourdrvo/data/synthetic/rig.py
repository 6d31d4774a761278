"""The sensor rig of one clip: where the radar and the camera sit on the car, drawn per clip.

Frames (fourdrvo.geometry convention, ``T_a_b`` maps frame-b points into frame a):

* body: origin on the ground under the rear-axle centre, x forward, y left, z up (the point the
  trajectory integrates, so a non-skidding car's velocity there is along x);
* radar: x forward, y left, z up, mounted ``lever_arm`` metres ahead of the rear axle at
  ``radar_height`` above the ground with a small mounting yaw / pitch / roll;
* camera: x right, y down, z forward, behind the windscreen.

``T_cam_radar = inv(T_body_cam) @ T_body_radar`` is what the calib files carry
(``Tr_velo_to_cam``); the pose files carry ``odomToCamera = T_world_body @ T_body_cam``, so the
VoD reader's ``T_odom_radar = odomToCamera @ T_cam_radar = T_world_body @ T_body_radar`` is the
simulated radar pose exactly.

The nominal rig is View-of-Delft's (radar 1.44 m ahead of and 0.98 m below the camera, 0.48 m
above the ground, camera pitched ~6 deg down against the radar; the Prius' radar sits ~3.5 m
ahead of its rear axle). :func:`random_rig` perturbs every part of it per clip; ``to_json`` is the
per-clip record written to ``clips/<name>.rig.json``.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np

from fourdrvo.data.vod import VOD_T_CAM_RADAR
from fourdrvo.geometry import euler_to_matrix, invert_pose, make_pose

#: VoD's radar height above the ground (m): camera at 1.30 m (pose files), radar 0.98 m lower
VOD_RADAR_HEIGHT = 0.484
#: radar -> rear-axle distance of VoD's Prius (m), the nominal lever arm
VOD_LEVER_ARM = 3.5


@dataclass(frozen=True)
class Rig:
    """One clip's mounting (lengths m, angles deg)."""

    lever_arm: float = VOD_LEVER_ARM        # radar ahead of the rear axle (x, body frame)
    radar_lateral: float = 0.0              # radar y offset (body frame)
    radar_height: float = VOD_RADAR_HEIGHT
    radar_roll: float = 0.0                 # mounting angles of the radar against the body
    radar_pitch: float = 0.0
    radar_yaw: float = 0.0
    cam_jitter_rot: tuple = (0.0, 0.0, 0.0)     # deg, camera rotation jitter (roll, pitch, yaw in radar axes)
    cam_jitter_t: tuple = (0.0, 0.0, 0.0)       # m, camera position jitter (radar axes)

    def T_body_radar(self) -> np.ndarray:
        R = euler_to_matrix(np.deg2rad(np.array([self.radar_roll, self.radar_pitch, self.radar_yaw])))
        return make_pose(R, np.array([self.lever_arm, self.radar_lateral, self.radar_height]))

    def T_body_cam(self) -> np.ndarray:
        """VoD's camera placement relative to a level, unrotated radar at this rig's position,
        perturbed by the jitter (the camera is not rigidly tied to the radar across cars)."""
        base = make_pose(np.eye(3), np.array([self.lever_arm, self.radar_lateral, self.radar_height]))
        jit = make_pose(euler_to_matrix(np.deg2rad(np.array(self.cam_jitter_rot))), np.array(self.cam_jitter_t))
        return base @ jit @ invert_pose(VOD_T_CAM_RADAR)

    def T_cam_radar(self) -> np.ndarray:
        return invert_pose(self.T_body_cam()) @ self.T_body_radar()

    def to_json(self) -> str:
        d = asdict(self)
        d["T_body_radar"] = [float(v) for v in self.T_body_radar().reshape(-1)]
        d["T_cam_radar"] = [float(v) for v in self.T_cam_radar().reshape(-1)]
        d["units"] = "m, deg; body = rear-axle centre on the ground, x forward, y left, z up"
        return json.dumps(d, indent=1) + "\n"


def vod_rig() -> Rig:
    """View-of-Delft's rig: ``T_cam_radar`` is exactly VoD's calibration."""
    return Rig()


def random_rig(rng: np.random.Generator) -> Rig:
    """A rig for one clip: lever arm 0-4 m, radar height 0.35-0.75 m, mounting roll / pitch up to
    +-3 deg and yaw +-2 deg, camera jitter of ~0.5 deg and a few centimetres."""
    return Rig(lever_arm=float(rng.uniform(0.0, 4.0)), radar_lateral=float(rng.uniform(-0.3, 0.3)),
               radar_height=float(rng.uniform(0.35, 0.75)),
               radar_roll=float(rng.uniform(-3.0, 3.0)), radar_pitch=float(rng.uniform(-3.0, 3.0)),
               radar_yaw=float(rng.uniform(-2.0, 2.0)),
               cam_jitter_rot=tuple(float(v) for v in rng.normal(0.0, 0.5, 3)),
               cam_jitter_t=tuple(float(v) for v in rng.normal(0.0, 0.03, 3)))
