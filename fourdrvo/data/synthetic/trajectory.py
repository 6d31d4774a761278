"""Ego trajectory: straight drives, stops and turns on flat ground, sampled at the frame rate.

The vehicle is integrated at 100 Hz as a unicycle (arc length s, heading psi, speed v, path
curvature kappa) driven by a random sequence of manoeuvres. Limits keep it VoD-like
(notes/model-and-data.md 1.5: ~0.3 m/frame typical, <= 1.5 m/frame, yaw <= ~5 deg/frame):
speed 0..15 m/s, acceleration -3..+2 m/s^2, lateral acceleration <= 3 m/s^2, yaw rate <= 0.85 rad/s
(4.9 deg per 0.1 s frame). Small smooth roll/pitch (suspension) and a 1 cm bounce make the poses
full 6-DoF. The body origin is the rear-axle centre on the ground (the unicycle's turning point).

Manoeuvres come from a per-clip :class:`DrivingStyle` (cruise speeds, how often and how long it
stops, with occasional long standstills at traffic lights, how sharp it turns), or from a fixed
``script`` (the held-out test clips) continued by the style once the script is used up.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fourdrvo.geometry import euler_to_matrix, make_pose

FRAME_DT = 0.1          # s, VoD frames are treated as 10 Hz (notes section 8)
SUBSTEPS = 10           # integration steps per frame
V_MAX = 15.0            # m/s
YAW_RATE_MAX = 0.85     # rad/s  (= 4.87 deg per frame)
A_LAT_MAX = 3.0         # m/s^2
A_MAX, A_MIN = 2.0, -3.0
DKAPPA_DS = 0.04        # 1/m^2, curvature ramp (clothoid-like entry/exit)


@dataclass
class Trajectory:
    """Ego motion of one clip.

    Attributes:
        T_world_body: float64 ``[M, 4, 4]`` body -> world per frame (body: x forward, y left,
            z up, origin on the ground under the radar).
        v_world: float64 ``[M, 3]`` world velocity of the body origin per frame.
        s: float64 ``[M]`` arc length travelled along the road at each frame.
        road_xy: float64 ``[R, 2]`` road centre line (the driven path, extended by straight roads
            before the start and after the end) sampled every ``road_step`` metres.
        road_s: float64 ``[R]`` arc length of ``road_xy`` (same origin as ``s``).
        times: float64 ``[M]`` frame times (s).
        yaw_rate: float64 ``[M]`` body yaw rate (rad/s) at each frame.
    """

    T_world_body: np.ndarray
    v_world: np.ndarray
    s: np.ndarray
    road_xy: np.ndarray
    road_s: np.ndarray
    times: np.ndarray
    yaw_rate: np.ndarray = None


@dataclass(frozen=True)
class DrivingStyle:
    """How a clip is driven (drawn per clip by :func:`random_style`)."""

    cruise: tuple = (1.5, 6.5)        # m/s, typical straight-road speeds
    fast_prob: float = 0.2            # share of straights driven at up to V_MAX
    p_turn: float = 0.35
    p_stop: float = 0.15
    hold: tuple = (0.8, 3.5)          # s, a short stop (stop-and-go)
    long_hold_prob: float = 0.3       # share of stops that are a standstill at a red light
    long_hold: tuple = (5.0, 20.0)
    turn_angle_deg: tuple = (20.0, 95.0)
    turn_radius: tuple = (7.0, 30.0)


def random_style(rng: np.random.Generator) -> DrivingStyle:
    """A driving style for one clip: calm suburb to stop-and-go town traffic."""
    lo = rng.uniform(1.0, 3.0)
    return DrivingStyle(cruise=(lo, lo + rng.uniform(2.5, 7.0)), fast_prob=rng.uniform(0.0, 0.35),
                        p_turn=rng.uniform(0.15, 0.45), p_stop=rng.uniform(0.05, 0.3),
                        hold=(0.5, rng.uniform(1.5, 4.0)), long_hold_prob=rng.uniform(0.0, 0.5),
                        long_hold=(4.0, rng.uniform(8.0, 25.0)), turn_angle_deg=(15.0, rng.uniform(60.0, 100.0)),
                        turn_radius=(rng.uniform(5.0, 9.0), rng.uniform(15.0, 35.0)))


def _maneuvers(rng: np.random.Generator, style: DrivingStyle, script=()):
    """Endless manoeuvre generator: the ``script`` items first (dicts with ``kind`` = straight
    (length m, speed m/s), turn (angle_deg, signed, left positive; radius m; speed m/s) or stop
    (hold s)), then random ones of ``style``: (kind, parameter dict)."""
    for item in script:
        item = dict(item)
        kind = item.pop("kind")
        if kind == "turn":
            item["angle"] = np.deg2rad(item.pop("angle_deg"))
        if kind not in ("straight", "turn", "stop"):
            raise ValueError(f"script: unknown manoeuvre kind {kind!r} (straight, turn, stop)")
        yield kind, item
    while True:
        u = rng.random()
        if u < 1.0 - style.p_turn - style.p_stop:
            v = rng.uniform(*style.cruise) if rng.random() >= style.fast_prob else rng.uniform(style.cruise[1], V_MAX)
            yield "straight", {"length": rng.uniform(15.0, 70.0), "speed": v}
        elif u < 1.0 - style.p_stop:
            yield "turn", {"angle": np.deg2rad(rng.uniform(*style.turn_angle_deg)) * rng.choice([-1.0, 1.0]),
                           "radius": rng.uniform(*style.turn_radius), "speed": rng.uniform(2.5, 7.0)}
        else:
            long = rng.random() < style.long_hold_prob
            yield "stop", {"hold": rng.uniform(*(style.long_hold if long else style.hold))}


def simulate_trajectory(rng: np.random.Generator, n_frames: int, road_step: float = 0.5,
                        road_extension: float = 250.0, style: DrivingStyle = DrivingStyle(), script=(),
                        v0=None) -> Trajectory:
    """Simulate ``n_frames`` frames of ego motion (deterministic given ``rng``); ``script`` and
    ``style`` as in :func:`_maneuvers`, ``v0`` the initial speed (m/s; random 0-8 by default)."""
    h = FRAME_DT / SUBSTEPS
    n_sub = (n_frames - 1) * SUBSTEPS + 1
    x, y = rng.uniform(-200.0, 200.0, size=2)
    psi = rng.uniform(-np.pi, np.pi)
    v = rng.uniform(0.0, 8.0) if v0 is None else float(v0)
    kappa = 0.0
    s = 0.0
    man = _maneuvers(rng, style, script)
    kind, par = next(man)
    prog = 0.0          # progress inside the manoeuvre (distance, heading or time)
    hold_t = 0.0
    stop_phase = 0
    xs = np.empty(n_sub); ys = np.empty(n_sub); psis = np.empty(n_sub); vs = np.empty(n_sub); ss = np.empty(n_sub)
    wz = np.zeros(n_sub)
    path_pts = [(x, y, s)]
    for i in range(n_sub):
        xs[i], ys[i], psis[i], vs[i], ss[i] = x, y, psi, v, s
        # --- manoeuvre logic: target speed and curvature
        if kind == "straight":
            v_t, k_t = par["speed"], 0.0
            if prog >= par["length"]:
                kind, par = next(man); prog = 0.0; stop_phase = 0
        if kind == "turn":
            R = par["radius"]
            v_t = min(par["speed"], np.sqrt(A_LAT_MAX * R), 0.95 * YAW_RATE_MAX * R)
            k_t = np.sign(par["angle"]) / R
            # leave enough heading for the curvature ramp-down
            ramp = kappa * kappa / (2.0 * DKAPPA_DS)
            if abs(prog) + ramp >= abs(par["angle"]):
                kind, par = next(man)
                prog = 0.0; stop_phase = 0
                v_t, k_t = par.get("speed", v), 0.0
        if kind == "stop":
            k_t = 0.0
            if stop_phase == 0:
                v_t = 0.0
                if v < 0.05:
                    stop_phase, hold_t = 1, 0.0
            if stop_phase == 1:
                v_t = 0.0
                hold_t += h
                if hold_t >= par["hold"]:
                    kind, par = next(man); prog = 0.0; stop_phase = 0
                    v_t = par.get("speed", 0.0)
                    k_t = 0.0
        # --- longitudinal control
        a = np.clip(1.2 * (v_t - v), A_MIN, A_MAX)
        v = float(np.clip(v + a * h, 0.0, V_MAX))
        if kind == "stop" and v_t == 0.0 and v < 0.05:
            v = 0.0
        # --- lateral: ramp curvature, then respect the yaw-rate and lateral-acceleration limits
        dk = np.clip(k_t - kappa, -DKAPPA_DS * max(v * h, 1e-3), DKAPPA_DS * max(v * h, 1e-3))
        kappa += dk
        k_lim = min(YAW_RATE_MAX / max(v, 1e-6), A_LAT_MAX / max(v * v, 1e-6))
        k_eff = float(np.clip(kappa, -k_lim, k_lim))
        ds = v * h
        wz[i] = k_eff * v
        psi_new = psi + k_eff * ds
        # midpoint integration of the unicycle
        pm = 0.5 * (psi + psi_new)
        x += ds * np.cos(pm)
        y += ds * np.sin(pm)
        if kind == "turn":
            prog += k_eff * ds
        else:
            prog += ds
        psi = psi_new
        s += ds
        if s - path_pts[-1][2] >= road_step:
            path_pts.append((x, y, s))

    idx = np.arange(n_frames) * SUBSTEPS
    times = idx * h
    # velocity of the body origin at each frame: derivative of the (smooth) integrated path
    vx = vs[idx] * np.cos(psis[idx]); vy = vs[idx] * np.sin(psis[idx])
    # small smooth roll/pitch (suspension) and bounce, plus pitch from acceleration
    t = times
    ph = rng.uniform(0, 2 * np.pi, size=6)
    # road-induced sway grows with speed (a car standing at a light does not sway: exact zero motion)
    sway = np.clip(vs[idx] / 2.0, 0.0, 1.0)
    roll = sway * (np.deg2rad(0.35) * np.sin(2 * np.pi * 0.23 * t + ph[0]) +
                   np.deg2rad(0.15) * np.sin(2 * np.pi * 0.71 * t + ph[1]))
    pitch = sway * (np.deg2rad(0.30) * np.sin(2 * np.pi * 0.19 * t + ph[2]) +
                    np.deg2rad(0.12) * np.sin(2 * np.pi * 0.83 * t + ph[3]))
    acc = np.gradient(vs[idx], FRAME_DT) if n_frames > 1 else np.zeros(1)
    acc = np.where(vs[idx] > 0.0, acc, 0.0)
    pitch = pitch - np.deg2rad(0.25) * np.clip(acc, -3, 3)      # nose dives when braking
    z = sway * 0.01 * np.sin(2 * np.pi * 0.9 * t + ph[4])
    vz = np.gradient(z, FRAME_DT) if n_frames > 1 else np.zeros(1)
    eul = np.stack([roll, pitch, psis[idx]], axis=1)
    T = make_pose(euler_to_matrix(eul), np.stack([xs[idx], ys[idx], z], axis=1))
    v_world = np.stack([vx, vy, vz], axis=1)

    # road centre line = driven path extended with straight roads at both ends
    P = np.array(path_pts)
    if len(P) < 2:
        P = np.array([[xs[0], ys[0], 0.0], [xs[0] + np.cos(psis[0]) * road_step, ys[0] + np.sin(psis[0]) * road_step, road_step]])
    d0 = P[1, :2] - P[0, :2]; d0 /= np.linalg.norm(d0)
    d1 = P[-1, :2] - P[-2, :2]; d1 /= np.linalg.norm(d1)
    n_ext = int(road_extension / road_step)
    k = np.arange(1, n_ext + 1) * road_step
    before = P[0, :2][None] - k[::-1, None] * d0[None]
    after = P[-1, :2][None] + k[:, None] * d1[None]
    road_xy = np.concatenate([before, P[:, :2], after])
    road_s = np.concatenate([P[0, 2] - k[::-1], P[:, 2], P[-1, 2] + k])
    return Trajectory(T_world_body=T, v_world=v_world, s=ss[idx], road_xy=road_xy, road_s=road_s, times=times,
                      yaw_rate=wz[idx])
