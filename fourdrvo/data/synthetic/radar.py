"""4D radar simulation: detections drawn anew every scan on the scene's extended surfaces.

A real automotive radar (the ZF FRGen21 of View-of-Delft) reports a few hundred peaks of its
range-azimuth-Doppler spectrum per scan; where on a wall a peak appears depends on the aspect
angle (specular glints sit where the surface faces the sensor), on fading and on which
resolution cell wins. So no scatterer is fixed in the world here. Per scan:

1. surfaces: every vertical face near the sensor (facades, fences and hedges, the four sides of
   parked cars, bicycles, poles and tree trunks, of the moving cars, cyclists and pedestrians)
   and the kerb lines; faces turned away from the sensor are dropped;
2. candidates: a Poisson number of points per face (``density`` per metre by kind, plus corner
   and wheel reflectors on cars) at uniformly random positions on the face, fresh every scan;
3. reflectivity: base RCS by kind + a specular lobe ``spec_gain * exp(-(incidence / spec_width)^2)``
   + ``20 log10 cos(incidence)`` (grazing surfaces fade), so the strong returns of a wall sit at
   the foot of the perpendicular from the sensor and slide along the wall as the car moves;
4. visibility: the field of view (azimuth, elevation, range) and occlusion by a 0.5 deg azimuth
   ray cast against facades (tall) and fences / cars (low: a ray above them passes);
5. detection: score = RCS - 10 * range_exponent * log10(r) + a Gumbel fading term; one detection
   per range-azimuth resolution cell (the strongest), then the scan's number of detections inside
   the camera field of view (``n_target``) and outside it are the top scores;
6. false returns: multipath ghosts (a detection mirrored behind a visible facade), sidelobes
   (copies of the strongest detections at the same range, a few degrees off in azimuth, much
   weaker), ground clutter and random clutter (some with random Doppler);
7. measurement noise on range, azimuth and (coarse) elevation, with a heavy-tailed share of
   elevation errors (ground-bounce multipath); ``v_r`` = radial velocity relative to the sensor
   (negative = approaching) + noise (extra spread on pedestrians and cyclists: limbs, wheels),
   ``v_r_compensated = v_r + u . v_sensor``; RCS = the detection's reflectivity + fluctuation.

Calibration mechanisms (``RadarProfile`` fields; each is inert at its neutral value, which leaves
the random stream unchanged too): ``specular_scale`` (gain of the specular lobes, 1),
``foliage_depth`` (hedges and tree crowns scatter from a volume, 0), ``height_spread`` (unresolved
elevation: heights pulled to the centroid of the face's band in view, 1) and ``cluster_mean``
(spurious angle peaks of every real return in its range-Doppler cell, 0).

Geometry is computed in a *level* frame (the radar origin, the radar's heading, world z up) so
that heights above the ground are exact whatever the radar's mounting pitch / roll; points are
reported in the radar frame (x forward, y left, z up).
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Dict, Tuple

import numpy as np

from fourdrvo.data.synthetic.scene import (BICYCLE, CAR, CLUTTER, CYCLIST, FACADE, FENCE, GHOST, GROUND, KERB,
                                           PARKED_CAR, PEDESTRIAN, POLE, RCS_MAX, RCS_MIN, RCS_MODEL, SIDELOBE,
                                           TREE, Scene)
from fourdrvo.data.preprocess import fov_mask
from fourdrvo.data.vod import Calibration


@dataclass(frozen=True)
class RadarProfile:
    """Sensor model. ``n_fov`` is the range of the per-frame number of detections that pass the
    camera field-of-view and |z| <= 3 m filter (VoD: about 180-300, notes 1.2)."""

    name: str = "vod"
    n_fov: Tuple[int, int] = (185, 295)
    out_fov_ratio: float = 0.35        # detections outside that filter, relative to n_fov
    max_range: float = 100.0
    az_fov_deg: float = 75.0
    el_fov_deg: float = 16.0
    range_res: float = 0.2             # m, one detection per range x azimuth cell
    az_res_deg: float = 1.5
    sigma_range: float = 0.10          # m
    # noise levels calibrated against VoD scan matching (docs/radar-realism.md): GICP collapses on
    # this scene model once the elevation error exceeds ~0.5 deg, so the coarse elevation shows as
    # a heavy tail rather than a large sigma; a large azimuth error is what makes ICP drift
    sigma_az_deg: float = 1.8
    sigma_el_deg: float = 0.35
    el_outlier_frac: float = 0.03      # share of detections with a gross elevation error
    el_outlier_deg: float = 2.0
    sigma_vr: float = 0.10             # m/s
    sigma_rcs: float = 3.0             # dB fluctuation per detection
    clutter_frac: float = 0.08
    ghost_frac: float = 0.05
    sidelobe_frac: float = 0.04
    # score = RCS - 10 * range_exponent * log10(r); 1.2 keeps the range median VoD-like (>= 18 m)
    # with the angle-peak clusters below, which spend the budget on fewer, nearer reflectors
    range_exponent: float = 1.2
    el_beam_db: float = 12.0           # antenna gain loss (dB) at the edge of the elevation field
    az_beam_db: float = 4.0            # ... and of the azimuth field
    score_temperature: float = 7.0     # dB scale of the Gumbel fading term (per candidate)
    # dB scale of a second Gumbel fading term shared by every candidate of one patch (patch_m of a
    # face) in a scan: whole reflectors fluctuate from scan to scan (a Swerling I target), so
    # consecutive scans see different patches of the same surfaces; 0: off (off in the vod profile,
    # docs/radar-realism.md)
    patch_fading_db: float = 0.0
    patch_m: float = 3.0
    density: float = 1.0               # scales the candidate density of every surface
    edge_share: float = 0.2            # share of wall candidates on the walls' vertical edges
    # smooth panels (facades, car bodies) are mirror-like at 77 GHz (roughness << 3.9 mm): this scales
    # the specular lobe gain of every kind, so more of a surface's returns sit at the foot of the
    # perpendicular from the sensor, which slides along the surface as the car moves
    specular_scale: float = 1.0
    # m: leaves and twigs scatter from the whole volume of a hedge (returns spread across its depth)
    # and of a tree's lower crown (spread around the trunk), so foliage has no surface to fit a plane to
    foliage_depth: float = 0.0
    # the few vertical antenna elements cannot resolve heights on one surface: a detection's elevation
    # is the centroid of the face's height band inside the elevation field, plus height_spread times
    # the candidate's offset from it (1: the candidate's own height, 0: the band's centroid)
    height_spread: float = 0.0
    # a strong return also shows as spurious angle peaks in its range-Doppler cell: every real
    # detection comes with Poisson(cluster_mean) more at its range and Doppler, spread in azimuth and
    # elevation by cluster_spread_deg (a blob across the line of sight, thin along it: range is
    # precise); the scan's count stays the same, so fewer distinct reflectors are seen
    cluster_mean: float = 1.5
    cluster_spread_deg: float = 1.5
    # angle accuracy grows with the signal-to-noise ratio (Cramer-Rao: sigma ~ 1 / sqrt(SNR)): a
    # detection's azimuth and elevation noise is sigma * 10^(-e (score - scan median) / 20), clipped to
    # 0.25-4x, so strong returns are precise and weak ones scatter; e = 0: every detection alike
    snr_angle_exponent: float = 0.0
    radar_height: float = 0.484        # m above ground (VoD's T_cam_radar and 1.30 m camera height)

    def __post_init__(self) -> None:
        """ValueError naming the field for a value the simulation cannot use (a profile built in
        Python or by a calibration run's ``--set``)."""
        def bad(field, why):
            raise ValueError(f"radar profile {self.name!r}: {field} {why}, got {getattr(self, field)!r}")

        lo_hi = self.n_fov
        if (not isinstance(lo_hi, tuple) or len(lo_hi) != 2
                or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in lo_hi)
                or not 0 <= lo_hi[0] <= lo_hi[1]):
            bad("n_fov", "must be two integers 0 <= low <= high")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("name", "n_fov"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                bad(f.name, "must be a finite number")
            if f.name in _POSITIVE and v <= 0:
                bad(f.name, "must be > 0")
            if f.name in _FRACTIONS and not 0.0 <= v <= 1.0:
                bad(f.name, "must be within [0, 1]")
            if f.name not in _POSITIVE and f.name not in _FRACTIONS and f.name != "radar_height" and v < 0:
                bad(f.name, "must be >= 0")
        if self.az_fov_deg > 180.0:
            bad("az_fov_deg", "must be <= 180 (a half-angle)")
        if self.el_fov_deg >= 90.0:
            bad("el_fov_deg", "must be < 90 (a half-angle)")


#: RadarProfile fields that must be > 0, and shares within [0, 1] (the rest: >= 0, radar_height any)
_POSITIVE = frozenset({"max_range", "az_fov_deg", "el_fov_deg", "range_res", "az_res_deg", "patch_m", "density"})
_FRACTIONS = frozenset({"el_outlier_frac", "clutter_frac", "ghost_frac", "sidelobe_frac", "edge_share",
                        "height_spread"})


PROFILES: Dict[str, RadarProfile] = {
    "vod": RadarProfile(),
    # the paper's in-house radar returns about twice as many points (sampled to N = 512)
    "dense": RadarProfile(name="dense", n_fov=(470, 610), max_range=100.0, sigma_az_deg=0.5,
                          sigma_el_deg=1.2, sigma_range=0.08, az_res_deg=1.0, density=2.0),
}

# per kind: candidates per metre of face, extra candidates per face, height band (m above the
# ground), specular gain (dB) and lobe width (deg)
_DENSITY = {FACADE: 3.0, FENCE: 2.0, KERB: 0.25, PARKED_CAR: 4.0, CAR: 4.0, BICYCLE: 3.0, CYCLIST: 4.0,
            PEDESTRIAN: 6.0, POLE: 3.0, TREE: 4.0}
_EXTRA = {PARKED_CAR: 1.0, CAR: 1.0, POLE: 0.6, TREE: 0.4, PEDESTRIAN: 0.4, CYCLIST: 0.5, BICYCLE: 0.3}
_BAND = {PARKED_CAR: (0.2, 1.1), CAR: (0.2, 1.1), BICYCLE: (0.2, 1.0), CYCLIST: (0.2, 1.8), PEDESTRIAN: (0.1, 1.8),
         POLE: (0.0, 6.0), TREE: (0.0, 2.6)}
_SPEC = {FACADE: (18.0, 5.0), FENCE: (10.0, 8.0), KERB: (6.0, 4.0), PARKED_CAR: (14.0, 8.0), CAR: (14.0, 8.0),
         BICYCLE: (4.0, 20.0), CYCLIST: (4.0, 20.0), PEDESTRIAN: (0.0, 30.0), POLE: (0.0, 90.0), TREE: (0.0, 90.0)}
_BLOCKS = (PARKED_CAR, CAR, CYCLIST)
_EDGE_SPACING = {FACADE: 1.6, FENCE: 2.0}     # m between vertical edges (window reveals / posts)
_FOCUS_BOOST = 3.0                               # candidate oversampling inside the camera sector
_FOCUS_HALF_DEG = 40.0                           # (VoD camera HFOV +-32 deg, plus margin)
_CELL_FILL = 1.0                                 # candidates per azimuth cell a face spans
_EDGE_GAIN = 6.0                                 # dB, an edge against the flat wall (off-specular)
_CROWN_BASE = 1.8                                # m, where a street tree's crown starts (volume scatter)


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
    """Box footprints -> 4 edge segments each, counter-clockwise (outward normal = (e_y, -e_x)):
    (a [4B, 2], b [4B, 2])."""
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


@dataclass
class _Faces:
    """Vertical faces of one scan (level frame): segment ends, height band, kind, the owning
    object's planar velocity ``v [S, 2]``, yaw rate ``w [S]`` and centre ``c [S, 2]``, and an
    outward normal ``n [S, 2]`` (zero: two-sided, e.g. walls) and ``hedge [S]`` (a fence that is a
    hedge: foliage, volume scatter)."""
    a: np.ndarray
    b: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    kind: np.ndarray
    v: np.ndarray
    w: np.ndarray
    c: np.ndarray
    n: np.ndarray
    hedge: np.ndarray


def _faces(scene: Scene, to_level, o_xy: np.ndarray, t: float, max_r: float):
    """Every face within ``max_r`` of the sensor, plus the occluder lists (tall, low + heights)."""
    A, B, Z0, Z1, K, V, W, C, N, H = [], [], [], [], [], [], [], [], [], []

    def add(a, b, z0, z1, kind, v=None, w=None, c=None, n=None, hedge=None):
        m = len(a)
        if m == 0:
            return
        A.append(a); B.append(b); Z0.append(z0); Z1.append(z1); K.append(kind)
        V.append(np.zeros((m, 2)) if v is None else v); W.append(np.zeros(m) if w is None else w)
        C.append(a if c is None else c); N.append(np.zeros((m, 2)) if n is None else n)
        H.append(np.zeros(m, bool) if hedge is None else hedge)

    near_w = np.minimum(np.linalg.norm(scene.wall_p0 - o_xy, axis=1),
                        np.linalg.norm(scene.wall_p1 - o_xy, axis=1)) < max_r + 10 if len(scene.wall_p0) else \
        np.zeros(0, bool)
    wa, wb = to_level(scene.wall_p0[near_w]), to_level(scene.wall_p1[near_w])
    wh, wk = scene.wall_h[near_w], scene.wall_kind[near_w]
    # fence style 0 is a hedge (the camera draws it with the hedge texture)
    add(wa, wb, np.zeros(len(wa)), np.minimum(wh, 8.0), wk, hedge=(wk == FENCE) & (scene.wall_style[near_w] == 0))
    tall = wk == FACADE
    occ_tall = (wa[tall], wb[tall])
    low_a, low_b, low_h = [wa[~tall]], [wb[~tall]], [wh[~tall]]
    if len(scene.kerb_p0):
        near_k = np.linalg.norm(scene.kerb_p0 - o_xy, axis=1) < max_r
        ka, kb = to_level(scene.kerb_p0[near_k]), to_level(scene.kerb_p1[near_k])
        add(ka, kb, np.full(len(ka), 0.02), np.full(len(ka), 0.14), np.full(len(ka), KERB))

    def add_boxes(c_w, yaw, dims, kinds, v=None, w=None):
        if len(c_w) == 0:
            return
        c = to_level(c_w)
        yaw_l = yaw - to_level.yaw
        a, b = _box_edges(c, yaw_l, dims)
        e = b - a
        n = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-9)
        k4 = np.repeat(kinds, 4)
        mid = 0.5 * (a + b)
        facing = (n * (-mid)).sum(1) > 0                          # the sensor is the origin
        band = np.array([_BAND[k] for k in k4]).reshape(-1, 2)
        z1 = np.minimum(band[:, 1], np.repeat(dims[:, 2], 4))
        vv = None if v is None else np.repeat(to_level.rot(v), 4, axis=0)
        ww = None if w is None else np.repeat(w, 4)
        cc = np.repeat(c, 4, axis=0)
        f = facing
        add(a[f], b[f], band[f, 0], z1[f], k4[f], None if vv is None else vv[f], None if ww is None else ww[f],
            cc[f], n[f])
        blk = np.isin(k4, _BLOCKS)
        low_a.append(a[blk]); low_b.append(b[blk]); low_h.append(np.repeat(dims[:, 2], 4)[blk])

    if len(scene.box_c):
        nb = np.linalg.norm(scene.box_c - o_xy, axis=1) < max_r + 5
        add_boxes(scene.box_c[nb], scene.box_yaw[nb], scene.box_dims[nb], scene.box_kind[nb])
    if len(scene.mov_s0):
        mc, myaw, mv, mw = scene.mover_state(t)
        nm = np.linalg.norm(mc - o_xy, axis=1) < max_r + 5
        add_boxes(mc[nm], myaw[nm], scene.mov_dims[nm], scene.mov_kind[nm], mv[nm], mw[nm])
    cat = lambda L, shape: np.concatenate(L) if L else np.zeros(shape)
    faces = _Faces(cat(A, (0, 2)), cat(B, (0, 2)), cat(Z0, (0,)), cat(Z1, (0,)), cat(K, (0,)).astype(int),
                   cat(V, (0, 2)), cat(W, (0,)), cat(C, (0, 2)), cat(N, (0, 2)), cat(H, (0,)).astype(bool))
    return faces, occ_tall, (np.concatenate(low_a), np.concatenate(low_b), np.concatenate(low_h))


class _Level:
    """World -> level frame (radar origin, radar heading, world z up) for planar points."""

    def __init__(self, o_xy: np.ndarray, yaw: float):
        self.o, self.yaw = o_xy, yaw
        c, s = np.cos(yaw), np.sin(yaw)
        self.R = np.array([[c, -s], [s, c]])                      # level -> world

    def __call__(self, xy):
        return (np.asarray(xy) - self.o) @ self.R

    def rot(self, v):
        return np.asarray(v) @ self.R


def _sample_candidates(f: _Faces, rng: np.random.Generator, density: float, edge_share: float = 0.0,
                       az_res_deg: float = 1.5, specular_scale: float = 1.0, foliage_depth: float = 0.0,
                       height_spread: float = 1.0, sensor_z: float = 0.5, el_fov_deg: float = 16.0):
    """Fresh random points on the faces: positions (level frame, z above ground), kind, velocity
    (level frame, 3-vector), RCS (aspect-dependent) and where each sits: (face index, metres along
    the face).

    ``edge_share`` of the facade / fence candidates sit on the surface's vertical edges (window
    reveals, drainpipes, door frames, fence posts: every ``_EDGE_SPACING`` metres from the face's
    start), at a random height; edges scatter at every aspect (no specular lobe needed) and are
    what makes part of a wall's returns recur from scan to scan. ``specular_scale`` scales the
    specular lobe gains; ``foliage_depth`` (m) spreads hedge candidates uniformly across a hedge of
    that depth and tree candidates above ``_CROWN_BASE`` uniformly over a disc of that radius around
    the trunk (volume scatter: no surface). ``height_spread`` < 1 pulls every candidate's height
    (except the car corners, point-like) towards the centroid of its face's band seen from a sensor
    at ``sensor_z`` with an elevation field of +-``el_fov_deg``. None of them changes anything at its
    default (1, 0, 1), not even the random stream."""
    L = np.linalg.norm(f.b - f.a, axis=1)
    dens = np.array([_DENSITY.get(k, 1.0) for k in f.kind]) * density
    extra = np.array([_EXTRA.get(k, 0.0) for k in f.kind]) * density
    # a face near the sensor covers many azimuth cells: candidates also scale with the cells it spans
    span = np.abs(np.angle(np.exp(1j * (np.arctan2(f.b[:, 1], f.b[:, 0]) - np.arctan2(f.a[:, 1], f.a[:, 0])))))
    cells = span / np.deg2rad(az_res_deg)
    cnt = rng.poisson((L * dens + extra + _CELL_FILL * cells * density) * _FOCUS_BOOST)
    idx = np.repeat(np.arange(len(L)), cnt)
    u = rng.random(len(idx))
    # sampling effort goes where the scan's detections are counted: candidates outside the camera's
    # azimuth sector (which supplies only out_fov_ratio of them) are thinned back to the base density
    xy0 = f.a[idx] + u[:, None] * (f.b[idx] - f.a[idx])
    out_sec = np.abs(np.arctan2(xy0[:, 1], xy0[:, 0])) > np.deg2rad(_FOCUS_HALF_DEG)
    keep = ~out_sec | (rng.random(len(idx)) < 1.0 / _FOCUS_BOOST)
    idx, u = idx[keep], u[keep]
    n = len(idx)
    kind = f.kind[idx]
    car = np.isin(kind, (CAR, PARKED_CAR))
    # cars: a share of the candidates sits on corners and wheel arches (strong, stable reflectors)
    corner = car & (rng.random(n) < 0.3)
    u[corner] = np.array([0.03, 0.2, 0.8, 0.97])[rng.integers(4, size=int(corner.sum()))] + rng.normal(0, 0.02, int(corner.sum()))
    wall = np.isin(kind, (FACADE, FENCE))
    edge = wall & (rng.random(n) < edge_share)
    if edge.any():
        sp = np.where(kind[edge] == FACADE, _EDGE_SPACING[FACADE], _EDGE_SPACING[FENCE])
        Le = L[idx[edge]]
        j = np.floor(u[edge] * Le / sp + 0.5)
        u[edge] = j * sp / np.maximum(Le, 1e-9)
    u = np.clip(u, 0.0, 1.0)
    xy = f.a[idx] + u[:, None] * (f.b[idx] - f.a[idx])
    z = f.z0[idx] + rng.random(n) * (f.z1[idx] - f.z0[idx])
    z[corner] = rng.uniform(0.3, 0.7, int(corner.sum()))
    foliage = np.zeros(n, bool)
    if foliage_depth > 0.0:
        e0 = f.b[idx] - f.a[idx]
        n0 = np.stack([-e0[:, 1], e0[:, 0]], axis=1) / np.maximum(L[idx, None], 1e-9)
        hedge = f.hedge[idx]
        xy[hedge] += n0[hedge] * rng.uniform(-0.5, 0.5, (int(hedge.sum()), 1)) * foliage_depth
        crown = (kind == TREE) & (z > _CROWN_BASE)
        m = int(crown.sum())
        rad, ang = foliage_depth * np.sqrt(rng.random(m)), rng.uniform(-np.pi, np.pi, m)
        xy[crown] = f.c[idx[crown]] + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
        foliage = hedge | crown
    if height_spread < 1.0:
        reach = np.hypot(xy[:, 0], xy[:, 1]) * np.tan(np.deg2rad(el_fov_deg))
        top = np.minimum(f.z1[idx], sensor_z + reach)
        bot = np.maximum(f.z0[idx], sensor_z - reach)
        zc = np.where(top > bot, 0.5 * (top + bot), z)
        pull = ~corner
        z[pull] = zc[pull] + height_spread * (z[pull] - zc[pull])
    # velocity of a point of a rigid planar body: v_c + w x (p - c)
    d = xy - f.c[idx]
    w = f.w[idx]
    vel = np.zeros((n, 3))
    vel[:, 0] = f.v[idx, 0] - w * d[:, 1]
    vel[:, 1] = f.v[idx, 1] + w * d[:, 0]
    # incidence angle between the face normal and the line of sight (walls: their own normal)
    e = f.b[idx] - f.a[idx]
    nrm = np.stack([-e[:, 1], e[:, 0]], axis=1) / np.maximum(L[idx, None], 1e-9)
    los = -xy / np.maximum(np.linalg.norm(xy, axis=1, keepdims=True), 1e-9)
    cos_i = np.clip(np.abs((nrm * los).sum(1)), 0.0, 1.0)
    inc = np.degrees(np.arccos(cos_i))
    base = np.array([RCS_MODEL[k] for k in kind]).reshape(-1, 2)
    spec = np.array([_SPEC[k] for k in kind]).reshape(-1, 2)
    round_ = np.isin(kind, (POLE, TREE, PEDESTRIAN)) | foliage  # no preferred aspect
    spec[foliage, 0] = 0.0                                      # volume scatter has no specular lobe
    rcs = rng.normal(base[:, 0], base[:, 1]) + specular_scale * spec[:, 0] * np.exp(-(inc / spec[:, 1]) ** 2) + \
        np.where(round_, 0.0, 20.0 * np.log10(np.maximum(cos_i, 0.03)))
    rcs[corner] += rng.normal(12.0, 5.0, int(corner.sum()))
    rcs[edge] += _EDGE_GAIN - specular_scale * spec[edge, 0] * np.exp(-(inc[edge] / spec[edge, 1]) ** 2) - \
        20.0 * np.log10(np.maximum(cos_i[edge], 0.03)) * 0.5
    return np.concatenate([xy, z[:, None]], axis=1), kind, vel, rcs, (idx, u * L[idx])


def _occluded(p: np.ndarray, occ_tall, occ_low, o_z: float, az_fov: float) -> np.ndarray:
    """bool: level-frame points hidden behind a facade, or behind a low object the ray passes
    below (ray height at the occluder < the occluder's height)."""
    bin_w = np.deg2rad(0.5)
    n_bins = int(np.ceil(2 * az_fov / bin_w))
    centers = -az_fov + (np.arange(n_bins) + 0.5) * bin_w
    dirs = np.stack([np.cos(centers), np.sin(centers)], axis=1)
    hit_tall = _ray_hits(dirs, *occ_tall)
    tall_hit = hit_tall.min(1) if hit_tall.shape[1] else np.full(n_bins, np.inf)
    la, lb, lh = occ_low
    hit_low = _ray_hits(dirs, la, lb)
    if hit_low.shape[1]:
        j = hit_low.argmin(1)
        low_hit = hit_low[np.arange(n_bins), j]
        low_hgt = lh[j]
    else:
        low_hit = np.full(n_bins, np.inf); low_hgt = np.zeros(n_bins)
    rh = np.hypot(p[:, 0], p[:, 1])
    az = np.arctan2(p[:, 1], p[:, 0])
    b = np.clip(((az + az_fov) / bin_w).astype(int), 0, n_bins - 1)
    margin = 0.3
    occl = rh > tall_hit[b] + margin
    with np.errstate(divide="ignore", invalid="ignore"):
        ray_z = o_z + (p[:, 2] - o_z) * low_hit[b] / np.maximum(rh, 1e-6)
    occl |= (rh > low_hit[b] + margin) & (ray_z < low_hgt[b])
    return occl, hit_tall, tall_hit


def surface_points(scene: Scene, T_world_sensor: np.ndarray, t: float, rng: np.random.Generator,
                   density: float = 4.0, max_range: float = 60.0) -> np.ndarray:
    """World points ``[M, 3]`` drawn on every face within ``max_range`` that faces the sensor (no
    occlusion, no noise): a geometry stand-in for a dense scanner (the LiDAR folder)."""
    o = T_world_sensor[:3, 3]
    yaw = float(np.arctan2(T_world_sensor[1, 0], T_world_sensor[0, 0]))
    lev = _Level(o[:2], yaw)
    faces, _, _ = _faces(scene, lev, o[:2], t, max_range)
    pl = _sample_candidates(faces, rng, density)[0]
    pl = pl[np.linalg.norm(pl[:, :2], axis=1) < max_range]
    return np.concatenate([pl[:, :2] @ lev.R.T + o[:2], pl[:, 2:3]], axis=1)


def _measure(pts: np.ndarray, rng: np.random.Generator, profile: RadarProfile,
             angle_scale: np.ndarray | None = None) -> np.ndarray:
    """Measurement noise in spherical coordinates: range, azimuth and (coarse, heavy-tailed)
    elevation; ``angle_scale`` ``[N]`` multiplies each point's angle noise (None: 1)."""
    n = len(pts)
    if n == 0:
        return np.zeros((0, 3))
    k = 1.0 if angle_scale is None else angle_scale
    r = np.linalg.norm(pts, axis=1) + rng.normal(0, profile.sigma_range, n)
    a = np.arctan2(pts[:, 1], pts[:, 0]) + rng.normal(0, np.deg2rad(profile.sigma_az_deg), n) * k
    sig_e = np.where(rng.random(n) < profile.el_outlier_frac, profile.el_outlier_deg, profile.sigma_el_deg)
    e = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])) + rng.normal(0, 1.0, n) * np.deg2rad(sig_e) * k
    r = np.maximum(r, 0.5)
    return np.stack([r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)], axis=1)


def simulate_scan(scene: Scene, T_world_radar: np.ndarray, v_radar_world: np.ndarray, t: float,
                  n_target: int, rng: np.random.Generator, profile: RadarProfile, calib: Calibration,
                  image_size: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray]:
    """One radar scan.

    Args:
        T_world_radar: float64 ``[4, 4]`` true radar pose; ``v_radar_world`` ``[3]`` its velocity.
        n_target: detections wanted inside the camera FOV / |z| <= 3 m filter (incl. false returns).
        calib, image_size: used for that filter (fourdrvo.data.preprocess.fov_mask).
    Returns:
        ``points`` float32 ``[N, 7]`` (x, y, z, RCS, v_r, v_r_compensated, time) and ``kind`` int
        ``[N]`` (scene kinds; CLUTTER / GHOST / SIDELOBE for the false returns).
    """
    R = T_world_radar[:3, :3]
    o = T_world_radar[:3, 3]
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    lev = _Level(o[:2], yaw)
    # level frame (x = radar heading, z = world up, origin at the radar) -> radar frame
    c, s = np.cos(yaw), np.sin(yaw)
    R_wl = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R_rl = R.T @ R_wl
    max_r = profile.max_range
    az_fov = np.deg2rad(profile.az_fov_deg)

    faces, occ_tall, occ_low = _faces(scene, lev, o[:2], t, max_r)
    pl, kind, vel_l, rcs, (face, along) = _sample_candidates(faces, rng, profile.density, profile.edge_share, profile.az_res_deg,
                                              profile.specular_scale, profile.foliage_depth,
                                              profile.height_spread, float(o[2]), profile.el_fov_deg)
    ground_z = pl[:, 2].copy()
    pl[:, 2] -= o[2]                                              # heights -> relative to the radar
    p = pl @ R_rl.T                                               # radar frame
    rh = np.hypot(p[:, 0], p[:, 1])
    rr = np.linalg.norm(p, axis=1)
    az = np.arctan2(p[:, 1], p[:, 0])
    el = np.arctan2(p[:, 2], rh)
    keep = (rr > 1.0) & (rr < max_r) & (np.abs(az) < az_fov) & (np.abs(el) < np.deg2rad(profile.el_fov_deg))
    occl, hit_tall, tall_hit = _occluded(np.concatenate([pl[:, :2], ground_z[:, None]], axis=1), occ_tall, occ_low,
                                         float(o[2]), az_fov)
    keep &= ~occl
    idx = np.nonzero(keep)[0]
    # two-way antenna pattern: the gain falls off towards the edges of the elevation / azimuth field
    beam = -profile.el_beam_db * (el[idx] / np.deg2rad(profile.el_fov_deg)) ** 2 - \
        profile.az_beam_db * (az[idx] / az_fov) ** 2
    score = rcs[idx] + beam - 10.0 * profile.range_exponent * np.log10(rr[idx]) + \
        profile.score_temperature * rng.gumbel(size=len(idx))
    if profile.patch_fading_db > 0.0:
        patch = face[idx] * 1_000_000 + np.floor(along[idx] / profile.patch_m).astype(np.int64)
        _, which = np.unique(patch, return_inverse=True)
        score = score + profile.patch_fading_db * rng.gumbel(size=int(which.max()) + 1 if len(which) else 0)[which]
    # one detection per range x azimuth resolution cell: the strongest candidate
    cell = np.floor(rr[idx] / profile.range_res).astype(np.int64) * 100000 + \
        np.floor(np.degrees(az[idx]) / profile.az_res_deg).astype(np.int64)
    order = np.argsort(-score)
    _, first = np.unique(cell[order], return_index=True)
    win = np.sort(order[first])
    idx, score = idx[win], score[win]
    angle_scale = None
    if profile.snr_angle_exponent > 0.0 and len(score):
        angle_scale = np.clip(10.0 ** (-profile.snr_angle_exponent * (score - np.median(score)) / 20.0), 0.25, 4.0)
    # measured positions (noise before the field-of-view filter, as on the real sensor)
    meas = _measure(p[idx], rng, profile, angle_scale)
    in_f = fov_mask(meas, calib, image_size, z_max=3.0)

    # ---- budget
    n_target = int(n_target)
    n_clutter = int(rng.poisson(profile.clutter_frac * n_target))
    n_ghost = int(rng.poisson(profile.ghost_frac * n_target))
    n_side = int(rng.poisson(profile.sidelobe_frac * n_target))
    n_real_in = max(n_target - n_clutter - n_ghost - n_side, 0)
    n_real_out = int(round(profile.out_fov_ratio * n_target))
    if profile.cluster_mean > 0.0:              # the angle-peak copies below fill the rest
        n_real_in = int(round(n_real_in / (1.0 + profile.cluster_mean)))
        n_real_out = int(round(n_real_out / (1.0 + profile.cluster_mean)))

    def top(mask, k):
        cand = np.nonzero(mask)[0]
        if k >= len(cand):
            return cand
        return cand[np.argpartition(-score[mask], k)[:k]]

    j = np.concatenate([top(in_f, n_real_in), top(~in_f, n_real_out)])
    sel = idx[j]
    meas_sel = meas[j]
    scale_sel = None if angle_scale is None else angle_scale[j]
    # if the scene is too open to supply enough real returns, the shortfall becomes ground clutter
    shortfall = max(0, n_real_in - int(in_f.sum()))

    v_obj = vel_l @ R_rl.T
    v_sen = R.T @ v_radar_world
    pts = p[sel]
    u = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    vr_true = ((v_obj[sel] - v_sen[None]) * u).sum(1)
    rcs_sel = rcs[sel]
    kind_sel = kind[sel]
    vr_true = vr_true + np.where(np.isin(kind_sel, (PEDESTRIAN, CYCLIST)), rng.normal(0, 0.6, len(sel)), 0.0)

    # ---- ghosts: mirror a real detection across a visible facade line (level frame, planar)
    g_pts, g_vr, g_rcs = [], [], []
    ta, tb = occ_tall
    if n_ghost and len(sel) and len(ta):
        vis_walls = np.unique(hit_tall.argmin(1)[np.isfinite(tall_hit)])
        src = pl[sel]
        for _ in range(n_ghost if len(vis_walls) else 0):
            k = int(rng.integers(len(sel)))
            w = int(vis_walls[rng.integers(len(vis_walls))])
            a2, b2 = ta[w], tb[w]
            nn = np.array([-(b2 - a2)[1], (b2 - a2)[0]]); nn /= np.linalg.norm(nn)
            dist_src = (src[k, :2] - a2) @ nn
            dist_sen = (-a2) @ nn
            if np.sign(dist_src) != np.sign(dist_sen):
                continue                               # source behind that wall: no reflection path
            g = src[k].copy()
            g[:2] = src[k, :2] - 2 * dist_src * nn
            if np.linalg.norm(g) >= max_r:
                continue
            g_pts.append(R_rl @ g); g_vr.append(vr_true[k]); g_rcs.append(rcs_sel[k] - rng.uniform(6.0, 18.0))
    # ---- sidelobes of the strongest detections: same range and Doppler, a few degrees off
    s_pts, s_vr, s_rcs = [], [], []
    if n_side and len(sel):
        strong = np.argsort(-rcs_sel)[:max(1, len(sel) // 10)]
        k = strong[rng.integers(len(strong), size=n_side)]
        off = rng.choice([-1.0, 1.0], n_side) * rng.uniform(2.5, 9.0, n_side)
        r_k = np.linalg.norm(pts[k], axis=1)
        a_k = np.arctan2(pts[k, 1], pts[k, 0]) + np.deg2rad(off)
        e_k = np.arcsin(np.clip(pts[k, 2] / r_k, -1, 1))
        s_pts = np.stack([r_k * np.cos(e_k) * np.cos(a_k), r_k * np.cos(e_k) * np.sin(a_k), r_k * np.sin(e_k)], 1)
        s_vr = vr_true[k]
        s_rcs = rcs_sel[k] - rng.uniform(13.0, 25.0, n_side)
    # ---- clutter: ground returns (static) and random returns, mostly inside the camera FOV
    n_ground = n_clutter // 2 + shortfall
    n_rand = n_clutter - n_clutter // 2
    n_clutter = n_ground + n_rand
    cam_half = np.deg2rad(30.0)
    az_c = np.where(rng.random(n_clutter) < 0.8, rng.uniform(-cam_half, cam_half, n_clutter),
                    rng.uniform(-az_fov, az_fov, n_clutter))
    r_c = np.concatenate([rng.uniform(3.0, 25.0, n_ground), 2.0 + rng.gamma(2.0, 12.0, n_rand)])
    r_c = np.minimum(r_c, max_r - 1.0)
    z_c = np.concatenate([np.full(n_ground, -o[2]) + rng.normal(0, 0.05, n_ground), rng.normal(0.3, 1.0, n_rand)])
    c_pts = np.stack([r_c * np.cos(az_c), r_c * np.sin(az_c), z_c], axis=1) @ R_rl.T
    uc = c_pts / np.linalg.norm(c_pts, axis=1, keepdims=True)
    c_vr = -(uc @ v_sen)
    rnd = np.arange(n_clutter) >= n_ground
    c_vr[rnd] += np.where(rng.random(n_rand) < 0.4, rng.normal(0, 2.5, n_rand), 0.0)
    c_rcs = np.concatenate([rng.normal(*RCS_MODEL[GROUND], n_ground), rng.normal(*RCS_MODEL[CLUTTER], n_rand)])

    # ---- spurious angle peaks of the real detections (same range and Doppler, a blob across the line of sight)
    if profile.cluster_mean > 0.0 and len(sel):
        k = np.repeat(np.arange(len(sel)), rng.poisson(profile.cluster_mean, len(sel)))
        r_k = np.linalg.norm(pts[k], axis=1)
        sd = np.deg2rad(profile.cluster_spread_deg)
        a_k = np.arctan2(pts[k, 1], pts[k, 0]) + rng.normal(0.0, sd, len(k))
        e_k = np.arcsin(np.clip(pts[k, 2] / r_k, -1, 1)) + rng.normal(0.0, sd, len(k))
        q_k = np.stack([r_k * np.cos(e_k) * np.cos(a_k), r_k * np.cos(e_k) * np.sin(a_k), r_k * np.sin(e_k)], 1)
        meas_sel = np.concatenate([meas_sel, _measure(q_k, rng, profile, None if scale_sel is None else scale_sel[k])])
        vr_true = np.concatenate([vr_true, vr_true[k]])
        rcs_sel = np.concatenate([rcs_sel, rcs_sel[k] - rng.uniform(3.0, 10.0, len(k))])
        kind_sel = np.concatenate([kind_sel, kind_sel[k]])
    false_pts = np.concatenate([np.array(g_pts).reshape(-1, 3), np.asarray(s_pts).reshape(-1, 3), c_pts])
    xyz = np.concatenate([meas_sel, _measure(false_pts, rng, profile)])
    all_vr = np.concatenate([vr_true, np.array(g_vr), np.asarray(s_vr), c_vr])
    all_rcs = np.concatenate([rcs_sel, np.array(g_rcs), np.asarray(s_rcs), c_rcs])
    all_kind = np.concatenate([kind_sel, np.full(len(g_pts), GHOST), np.full(len(s_vr), SIDELOBE),
                               np.full(n_clutter, CLUTTER)])
    n = len(xyz)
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
