"""4D radar simulation: which scatterers return, with what noise, Doppler and RCS.

Per frame (all in the radar frame: x forward, y left, z up):

1. candidates: static wall scatterers, parked cars and poles, and the moving objects' scatterers
   (with their world velocity, including the yaw-rate term), within ``max_range`` and the radar's
   azimuth / elevation field of view;
2. occlusion: a 0.5 deg azimuth ray cast against facades (tall) and cars, cyclists and fences
   (low: a point above them stays visible);
3. detection: a Gumbel-top-k draw on ``RCS - 10 * range_exponent * log10(r)`` (a radar-equation
   like score with a random fading term) picks the frame's number of detections, separately for
   points that will pass the camera field-of-view / |z| <= 3 m filter and for the rest;
4. clutter (ground and random returns) and multipath ghosts (a real detection mirrored behind a
   visible facade, RCS reduced) are added;
5. measurement noise on range, azimuth and elevation; ``v_r`` = radial component of the point's
   velocity relative to the sensor (negative = approaching) + noise, and ``v_r_compensated`` =
   ``v_r + u . v_sensor`` (the radial component of the absolute velocity, from the true ego motion);
   RCS = base RCS by surface + per-detection fluctuation; time = 0.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Dict, Optional, Tuple

import numpy as np

from fourdrvo.data.synthetic.scene import (CAR, CLUTTER, CYCLIST, FACADE, FENCE, GHOST, GROUND, PARKED_CAR,
                                           PEDESTRIAN, POLE, RCS_MAX, RCS_MIN, RCS_MODEL, Scene)
from fourdrvo.data.preprocess import fov_mask
from fourdrvo.data.vod import Calibration


@dataclass(frozen=True)
class RadarProfile:
    """Sensor model. ``n_fov`` is the range of the per-frame number of detections that pass the
    camera field-of-view and |z| <= 3 m filter (VoD: about 180-230, notes 1.2)."""

    name: str = "vod"
    n_fov: Tuple[int, int] = (185, 295)
    out_fov_ratio: float = 0.35        # detections outside that filter, relative to n_fov
    max_range: float = 95.0
    az_fov_deg: float = 75.0
    el_fov_deg: float = 16.0
    sigma_range: float = 0.10          # m (range resolution 0.2 m)
    sigma_az_deg: float = 0.6
    sigma_el_deg: float = 1.2          # the ZF FRGen21 elevation is coarse
    sigma_vr: float = 0.08             # m/s
    sigma_rcs: float = 3.0             # dB fluctuation per detection
    clutter_frac: float = 0.06
    ghost_frac: float = 0.04
    range_exponent: float = 1.6        # score = RCS - 10 * range_exponent * log10(r)
    score_temperature: float = 7.0     # dB scale of the Gumbel fading term
    radar_height: float = 0.484        # m above ground (from VoD's T_cam_radar and 1.30 m camera height)


PROFILES: Dict[str, RadarProfile] = {
    "vod": RadarProfile(),
    # the paper's in-house radar returns about twice as many points (sampled to N = 512)
    "dense": RadarProfile(name="dense", n_fov=(440, 580), max_range=100.0, sigma_az_deg=0.4,
                          sigma_el_deg=0.8, sigma_range=0.08),
}


def _rot2(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return c, s


def _ray_hits(dirs: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance along unit rays ``dirs [R, 2]`` from the origin to segments ``a, b [S, 2]``
    (inf where missed) -> ``[R, S]``."""
    if len(a) == 0:
        return np.full((len(dirs), 0), np.inf)
    e = b - a                                                     # [S, 2]
    denom = dirs[:, None, 0] * e[None, :, 1] - dirs[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[None, :, 0] * e[None, :, 1] - a[None, :, 1] * e[None, :, 0]) / denom
        u = (a[None, :, 0] * dirs[:, None, 1] - a[None, :, 1] * dirs[:, None, 0]) / denom
    ok = (np.abs(denom) > 1e-12) & (u >= 0) & (u <= 1) & (t > 0)
    return np.where(ok, t, np.inf)


def _box_edges(c, yaw, dims):
    """Box footprints -> 4 edge segments each: (a [4B, 2], b [4B, 2])."""
    if len(c) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    l, w = dims[:, 0] / 2, dims[:, 1] / 2
    co, si = np.cos(yaw), np.sin(yaw)
    corners = []
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        corners.append(np.stack([c[:, 0] + co * sx * l - si * sy * w, c[:, 1] + si * sx * l + co * sy * w], axis=1))
    corners = np.stack(corners, axis=1)                             # [B, 4, 2]
    a = corners.reshape(-1, 2)
    b = np.roll(corners, -1, axis=1).reshape(-1, 2)
    return a, b


def simulate_scan(scene: Scene, T_world_radar: np.ndarray, v_radar_world: np.ndarray, t: float,
                  n_target: int, rng: np.random.Generator, profile: RadarProfile, calib: Calibration,
                  image_size: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray]:
    """One radar scan.

    Args:
        T_world_radar: float64 ``[4, 4]`` true radar pose; ``v_radar_world`` ``[3]`` its velocity.
        n_target: detections wanted inside the camera FOV / |z| <= 3 m filter (incl. clutter/ghosts).
        calib, image_size: used for that filter (fourdrvo.data.preprocess.fov_mask).
    Returns:
        ``points`` float32 ``[N, 7]`` (x, y, z, RCS, v_r, v_r_compensated, time) and ``kind`` int
        ``[N]`` (scene kinds; CLUTTER / GHOST for the false returns).
    """
    R = T_world_radar[:3, :3]
    o = T_world_radar[:3, 3]
    max_r = profile.max_range
    pos_w, vel_w, rcs, kind = [scene.sc_pos], [np.zeros_like(scene.sc_pos)], [scene.sc_rcs], [scene.sc_kind]
    # static boxes near the sensor
    near = np.nonzero(np.linalg.norm(scene.box_c - o[None, :2], axis=1) < max_r + 5)[0] if len(scene.box_c) else []
    for i in near:
        loc, r = scene.box_sc[i]
        co, si = _rot2(scene.box_yaw[i])
        p = np.stack([scene.box_c[i, 0] + co * loc[:, 0] - si * loc[:, 1],
                      scene.box_c[i, 1] + si * loc[:, 0] + co * loc[:, 1], loc[:, 2]], axis=1)
        pos_w.append(p); vel_w.append(np.zeros_like(p)); rcs.append(r); kind.append(np.full(len(p), scene.box_kind[i]))
    # moving objects
    mc, myaw, mv, mw = scene.mover_state(t) if len(scene.mov_s0) else (np.zeros((0, 2)),) * 4
    near_m = np.nonzero(np.linalg.norm(mc - o[None, :2], axis=1) < max_r + 5)[0] if len(mc) else []
    for i in near_m:
        loc, r = scene.mov_sc[i]
        co, si = _rot2(myaw[i])
        dx = co * loc[:, 0] - si * loc[:, 1]
        dy = si * loc[:, 0] + co * loc[:, 1]
        p = np.stack([mc[i, 0] + dx, mc[i, 1] + dy, loc[:, 2]], axis=1)
        v = np.stack([mv[i, 0] - mw[i] * dy, mv[i, 1] + mw[i] * dx, np.zeros_like(dx)], axis=1)
        pos_w.append(p); vel_w.append(v); rcs.append(r); kind.append(np.full(len(p), scene.mov_kind[i]))
    pos_w = np.concatenate(pos_w); vel_w = np.concatenate(vel_w)
    rcs = np.concatenate(rcs); kind = np.concatenate(kind).astype(int)

    # ---- radar frame, FOV
    p = (pos_w - o[None]) @ R                   # = R^T (p_w - o)
    v_obj = vel_w @ R
    v_sen = R.T @ v_radar_world
    rh = np.hypot(p[:, 0], p[:, 1])
    rr = np.linalg.norm(p, axis=1)
    az = np.arctan2(p[:, 1], p[:, 0])
    el = np.arctan2(p[:, 2], rh)
    keep = (rr > 1.0) & (rr < max_r) & (np.abs(az) < np.deg2rad(profile.az_fov_deg)) & \
           (np.abs(el) < np.deg2rad(profile.el_fov_deg))

    # ---- occlusion by a 0.5 deg azimuth ray cast
    bin_w = np.deg2rad(0.5)
    n_bins = int(np.ceil(2 * np.deg2rad(profile.az_fov_deg) / bin_w))
    centers = -np.deg2rad(profile.az_fov_deg) + (np.arange(n_bins) + 0.5) * bin_w
    dirs = np.stack([np.cos(centers), np.sin(centers)], axis=1)

    def to_r2(xy):
        q = np.concatenate([xy - o[None, :2], np.zeros((len(xy), 1))], axis=1) @ R
        return q[:, :2]

    tall = scene.wall_kind == FACADE
    wd0 = np.linalg.norm(scene.wall_p0 - o[None, :2], axis=1)
    wd1 = np.linalg.norm(scene.wall_p1 - o[None, :2], axis=1)
    wnear = np.minimum(wd0, wd1) < max_r + 10
    ti = tall & wnear
    hit_tall = _ray_hits(dirs, to_r2(scene.wall_p0[ti]), to_r2(scene.wall_p1[ti]))
    tall_hit = hit_tall.min(1) if hit_tall.shape[1] else np.full(n_bins, np.inf)
    low_a, low_b, low_h = [], [], []
    fi = (~tall) & wnear
    low_a.append(scene.wall_p0[fi]); low_b.append(scene.wall_p1[fi]); low_h.append(scene.wall_h[fi])
    blocking = [i for i in near if scene.box_kind[i] == PARKED_CAR]
    if blocking:
        a, b = _box_edges(scene.box_c[blocking], scene.box_yaw[blocking], scene.box_dims[blocking])
        low_a.append(a); low_b.append(b); low_h.append(np.repeat(scene.box_dims[blocking, 2], 4))
    blocking_m = [i for i in near_m if scene.mov_kind[i] in (CAR, CYCLIST)]
    if blocking_m:
        a, b = _box_edges(mc[blocking_m], myaw[blocking_m], scene.mov_dims[blocking_m])
        low_a.append(a); low_b.append(b); low_h.append(np.repeat(scene.mov_dims[blocking_m, 2], 4))
    la, lb, lh = np.concatenate(low_a), np.concatenate(low_b), np.concatenate(low_h)
    hit_low = _ray_hits(dirs, to_r2(la), to_r2(lb))
    if hit_low.shape[1]:
        j = hit_low.argmin(1)
        low_hit = hit_low[np.arange(n_bins), j]
        low_hgt = lh[j]
    else:
        low_hit = np.full(n_bins, np.inf); low_hgt = np.zeros(n_bins)
    b = np.clip(((az + np.deg2rad(profile.az_fov_deg)) / bin_w).astype(int), 0, n_bins - 1)
    margin = 0.3
    occl = rh > tall_hit[b] + margin
    behind_low = rh > low_hit[b] + margin
    with np.errstate(divide="ignore", invalid="ignore"):
        ray_z = p[:, 2] * low_hit[b] / np.maximum(rh, 1e-6)      # ray height (radar frame) at the occluder
    occl |= behind_low & (ray_z < low_hgt[b] - profile.radar_height)
    keep &= ~occl

    idx = np.nonzero(keep)[0]
    in_f = fov_mask(p[idx], calib, image_size, z_max=3.0)

    # ---- false returns budget
    n_target = int(n_target)
    n_clutter = int(rng.poisson(profile.clutter_frac * n_target))
    n_ghost = int(rng.poisson(profile.ghost_frac * n_target))
    n_real_in = max(n_target - n_clutter - n_ghost, 0)
    n_real_out = int(round(profile.out_fov_ratio * n_target))

    score = rcs[idx] - 10.0 * profile.range_exponent * np.log10(rr[idx]) + \
        profile.score_temperature * rng.gumbel(size=len(idx))

    def top(mask, k):
        cand = idx[mask]
        if k >= len(cand):
            return cand
        sc = score[mask]
        return cand[np.argpartition(-sc, k)[:k]]

    sel = np.concatenate([top(in_f, n_real_in), top(~in_f, n_real_out)])
    # if the scene is too open to supply enough real returns, the shortfall becomes ground clutter
    shortfall = max(0, n_real_in - int(in_f.sum()))

    pts = p[sel]
    u = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    vr_true = ((v_obj[sel] - v_sen[None]) * u).sum(1)
    rcs_sel = rcs[sel]
    kind_sel = kind[sel]

    # ---- ghosts: mirror a real detection across a visible facade line
    g_pts, g_vr, g_rcs = [], [], []
    if n_ghost and len(sel) and ti.any():
        a_r = to_r2(scene.wall_p0[ti]); b_r = to_r2(scene.wall_p1[ti])
        vis_walls = np.unique(hit_tall.argmin(1)[np.isfinite(tall_hit)])
        for _ in range(n_ghost if len(vis_walls) else 0):
            k = int(rng.integers(len(sel)))
            w = int(vis_walls[rng.integers(len(vis_walls))])
            a2, b2 = a_r[w], b_r[w]
            n = np.array([-(b2 - a2)[1], (b2 - a2)[0]]); n /= np.linalg.norm(n)
            dist_src = (pts[k, :2] - a2) @ n
            dist_sen = (-a2) @ n
            if np.sign(dist_src) != np.sign(dist_sen):
                continue                               # source behind that wall: no reflection path
            g = pts[k].copy()
            g[:2] = pts[k, :2] - 2 * dist_src * n
            if np.linalg.norm(g) >= max_r:
                continue
            g_pts.append(g); g_vr.append(vr_true[k]); g_rcs.append(rcs_sel[k] - rng.uniform(6.0, 18.0))
    # ---- clutter: ground returns (static) and random returns, mostly inside the camera FOV
    n_ground = n_clutter // 2 + shortfall
    n_rand = n_clutter - n_clutter // 2
    n_clutter = n_ground + n_rand
    cam_half = np.deg2rad(30.0)
    az_c = np.where(rng.random(n_clutter) < 0.8, rng.uniform(-cam_half, cam_half, n_clutter),
                    rng.uniform(-np.deg2rad(profile.az_fov_deg), np.deg2rad(profile.az_fov_deg), n_clutter))
    r_c = np.concatenate([rng.uniform(3.0, 25.0, n_ground), 2.0 + rng.gamma(2.0, 12.0, n_rand)])
    r_c = np.minimum(r_c, max_r - 1.0)
    z_c = np.concatenate([np.full(n_ground, -profile.radar_height) + rng.normal(0, 0.05, n_ground),
                          rng.normal(0.3, 1.0, n_rand)])
    c_pts = np.stack([r_c * np.cos(az_c), r_c * np.sin(az_c), z_c], axis=1)
    uc = c_pts / np.linalg.norm(c_pts, axis=1, keepdims=True)
    c_vr = -(uc @ v_sen)
    rnd = np.arange(n_clutter) >= n_ground
    c_vr[rnd] += np.where(rng.random(n_rand) < 0.4, rng.normal(0, 2.5, n_rand), 0.0)
    c_rcs = np.concatenate([rng.normal(*RCS_MODEL[GROUND], n_ground), rng.normal(*RCS_MODEL[CLUTTER], n_rand)])

    all_pts = np.concatenate([pts, np.array(g_pts).reshape(-1, 3), c_pts])
    all_vr = np.concatenate([vr_true, np.array(g_vr), c_vr])
    all_rcs = np.concatenate([rcs_sel, np.array(g_rcs), c_rcs])
    all_kind = np.concatenate([kind_sel, np.full(len(g_pts), GHOST), np.full(n_clutter, CLUTTER)])

    # ---- measurement noise in spherical coordinates
    n = len(all_pts)
    r = np.linalg.norm(all_pts, axis=1) + rng.normal(0, profile.sigma_range, n)
    a = np.arctan2(all_pts[:, 1], all_pts[:, 0]) + rng.normal(0, np.deg2rad(profile.sigma_az_deg), n)
    e = np.arctan2(all_pts[:, 2], np.hypot(all_pts[:, 0], all_pts[:, 1])) + \
        rng.normal(0, np.deg2rad(profile.sigma_el_deg), n)
    r = np.maximum(r, 0.5)
    xyz = np.stack([r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)], axis=1)
    v_r = all_vr + rng.normal(0, profile.sigma_vr, n)
    um = xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
    v_comp = v_r + um @ v_sen
    rcs_m = np.clip(all_rcs + rng.normal(0, profile.sigma_rcs, n), RCS_MIN, RCS_MAX)
    out = np.zeros((n, 7), dtype=np.float32)
    out[:, :3] = xyz
    out[:, 3] = rcs_m
    out[:, 4] = v_r
    out[:, 5] = v_comp
    order = rng.permutation(n)       # a real scan is not sorted by object
    return out[order], all_kind[order]
