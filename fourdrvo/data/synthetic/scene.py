"""Static world and moving objects laid out along the road of a clip.

Everything stands on the flat ground plane z = 0 of the world (odom) frame:

* facades: vertical wall segments (building blocks with gaps) 8-12 m either side of the road;
* fences / hedges in some gaps and stretches, 1-1.4 m high;
* poles (lamp posts, signs) every 15-35 m; parked cars along both kerbs;
* lane markings (dashed centre line, solid edge line) as flat ground quads;
* moving objects that follow the road at their own speed: oncoming cars, cars ahead in the ego
  lane (placed so they never overlap the ego vehicle), cyclists on the bike lane and pedestrians
  on the pavement, in both directions.

Lateral offsets are measured from the road centre line (the ego path), positive to the left.
The radar scatterers of static surfaces are sampled once here (world coordinates, base RCS in
dBsm by surface type); objects carry a scatterer template in their own box frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Tuple

import numpy as np

from fourdrvo.data.synthetic.trajectory import Trajectory

# surface / object kinds (also used to pick RCS and colours)
FACADE, FENCE, POLE, PARKED_CAR, CAR, CYCLIST, PEDESTRIAN, CLUTTER, GHOST, GROUND, TREE, KERB = range(12)
KIND_NAMES = ("facade", "fence", "pole", "parked_car", "car", "cyclist", "pedestrian", "clutter", "ghost", "ground",
              "tree", "kerb")

# base RCS (mean, std) in dBsm per kind; VoD spans about -57..+51 dBsm (notes 1.2)
RCS_MODEL = {FACADE: (2.0, 6.0), FENCE: (-2.0, 5.0), POLE: (8.0, 4.0), PARKED_CAR: (6.0, 6.0),
             CAR: (6.0, 6.0), CYCLIST: (-3.0, 4.0), PEDESTRIAN: (-8.0, 4.0), CLUTTER: (-15.0, 7.0),
             GROUND: (-14.0, 5.0), TREE: (-1.0, 5.0), KERB: (-9.0, 5.0)}
RCS_MIN, RCS_MAX = -57.0, 51.0

# object dimensions (length, width, height) ranges
DIMS = {CAR: ((3.8, 4.9), (1.65, 1.95), (1.4, 1.65)), PARKED_CAR: ((3.8, 4.9), (1.65, 1.95), (1.4, 1.7)),
        CYCLIST: ((1.6, 1.9), (0.5, 0.7), (1.6, 1.85)), PEDESTRIAN: ((0.4, 0.6), (0.4, 0.6), (1.6, 1.9)),
        POLE: ((0.12, 0.2), (0.12, 0.2), (3.5, 8.0)), TREE: ((0.3, 0.6), (0.3, 0.6), (5.0, 10.0))}

EGO_LANE, ONCOMING_LANE, BIKE_LANE = 0.0, 3.3, -2.7
PARKED_RIGHT, PARKED_LEFT = -4.4, 5.8
PAVEMENT_RIGHT, PAVEMENT_LEFT = -6.6, 7.9


class Road:
    """Arc-length parameterised road centre line (piecewise linear)."""

    def __init__(self, xy: np.ndarray, s: np.ndarray):
        self.xy, self.s = xy, s
        d = np.diff(xy, axis=0)
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        self._heading_s = 0.5 * (s[1:] + s[:-1])
        self._heading = heading

    def frame(self, s: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """``s[...]`` -> (points ``[..., 2]``, heading ``[...]``)."""
        s = np.asarray(s, dtype=np.float64)
        p = np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])], axis=-1)
        return p, np.interp(s, self._heading_s, self._heading)

    def offset(self, s: np.ndarray, d: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Point at arc length ``s`` and lateral offset ``d`` (left positive), and the road heading."""
        p, h = self.frame(s)
        n = np.stack([-np.sin(h), np.cos(h)], axis=-1)
        return p + np.asarray(d)[..., None] * n, h

    def distance(self, pts: np.ndarray) -> np.ndarray:
        """Distance of ``pts [N, 2]`` to the nearest centre-line vertex (0.5 m sampling)."""
        out = np.empty(len(pts))
        for i in range(0, len(pts), 256):
            d2 = ((pts[i:i + 256, None, :] - self.xy[None]) ** 2).sum(-1)
            out[i:i + 256] = np.sqrt(d2.min(1))
        return out


@dataclass
class Scene:
    road: Road
    # walls: facades and fences, vertical rectangles from (p0, z=0) to (p1, z=h)
    wall_p0: np.ndarray            # [W, 2]
    wall_p1: np.ndarray            # [W, 2]
    wall_h: np.ndarray             # [W]
    wall_kind: np.ndarray          # [W] FACADE / FENCE
    wall_style: np.ndarray         # [W] texture style index
    wall_soff: np.ndarray          # [W] texture offset along the wall (m), continuous inside a block
    # static boxes: parked cars and poles
    box_c: np.ndarray              # [B, 2]
    box_yaw: np.ndarray            # [B]
    box_dims: np.ndarray           # [B, 3] length, width, height
    box_kind: np.ndarray           # [B]
    box_color: np.ndarray          # [B, 3] BGR uint8
    # moving objects following the road
    mov_s0: np.ndarray             # [M] arc length at t = 0
    mov_speed: np.ndarray          # [M] m/s (>= 0)
    mov_dir: np.ndarray            # [M] +1 with the ego direction, -1 oncoming
    mov_d: np.ndarray              # [M] lateral offset
    mov_dims: np.ndarray           # [M, 3]
    mov_kind: np.ndarray           # [M]
    mov_color: np.ndarray          # [M, 3]
    # lane markings: ground quads [Q, 4, 2]
    markings: np.ndarray
    # static radar scatterers (world) and their base RCS / kind
    sc_pos: np.ndarray             # [S, 3]
    sc_rcs: np.ndarray             # [S]
    sc_kind: np.ndarray            # [S]
    # per-object scatterer templates in the box frame (x along length, y along width, z up)
    box_sc: List[Tuple[np.ndarray, np.ndarray]] = field(default_factory=list)   # static boxes
    mov_sc: List[Tuple[np.ndarray, np.ndarray]] = field(default_factory=list)   # moving objects

    def mover_state(self, t: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Moving objects at time ``t``: centres ``[M, 2]``, yaw ``[M]``, velocity ``[M, 2]``,
        yaw rate ``[M]`` (velocities by central differences of the exact road-following motion)."""
        def at(tt):
            s = self.mov_s0 + self.mov_dir * self.mov_speed * tt
            p, h = self.road.offset(s, self.mov_d)
            return p, h + np.where(self.mov_dir < 0, np.pi, 0.0)
        eps = 1e-3
        p, yaw = at(t)
        pa, ya = at(t + eps)
        pb, yb = at(t - eps)
        return p, yaw, (pa - pb) / (2 * eps), (ya - yb) / (2 * eps)


def _rcs(rng, kind, n):
    m, s = RCS_MODEL[kind]
    return np.clip(rng.normal(m, s, n), RCS_MIN, RCS_MAX)


def _box_template(rng, kind, dims) -> Tuple[np.ndarray, np.ndarray]:
    """Radar scatterers on an object's surface, box frame; cars get a few strong corner returns."""
    l, w, h = dims
    n = {CAR: 16, PARKED_CAR: 14, CYCLIST: 6, PEDESTRIAN: 4, POLE: 3, TREE: 10}[kind]
    # points on the box perimeter (uniform by length), heights in the reflective band
    per = 2 * (l + w)
    u = rng.uniform(0, per, n)
    x = np.where(u < l, u - l / 2, np.where(u < l + w, l / 2, np.where(u < 2 * l + w, l / 2 - (u - l - w), -l / 2)))
    y = np.where(u < l, -w / 2, np.where(u < l + w, -w / 2 + (u - l), np.where(u < 2 * l + w, w / 2, w / 2 - (u - 2 * l - w))))
    zmax = min(h, 4.0) if kind in (POLE, PEDESTRIAN, CYCLIST, TREE) else min(h, 1.1)
    z = rng.uniform(0.25, zmax, n)
    rcs = _rcs(rng, CAR if kind == PARKED_CAR else kind, n)
    if kind in (CAR, PARKED_CAR):
        strong = rng.random(n) < 0.12
        rcs[strong] = np.clip(rng.normal(22.0, 7.0, strong.sum()), RCS_MIN, RCS_MAX)
    return np.stack([x, y, z], axis=1), rcs


def _color(rng, kind) -> np.ndarray:
    if kind in (CAR, PARKED_CAR):
        palette = np.array([[40, 40, 40], [200, 200, 205], [30, 30, 150], [140, 60, 20], [230, 230, 230],
                            [60, 110, 40], [90, 90, 95], [20, 130, 200], [150, 150, 150]], dtype=np.float64)
        c = palette[rng.integers(len(palette))] * rng.uniform(0.85, 1.1)
    elif kind == POLE:
        c = np.array([95, 100, 100]) * rng.uniform(0.8, 1.2)
    else:
        c = rng.uniform(30, 200, 3)
    return np.clip(c, 0, 255).astype(np.uint8)


def build_scene(rng: np.random.Generator, traj: Trajectory, density: float = 1.0) -> Scene:
    """Lay out a world around the clip's road (deterministic given ``rng``)."""
    road = Road(traj.road_xy, traj.road_s)
    s_lo = float(traj.s.min()) - 40.0
    s_hi = float(traj.s.max()) + 140.0
    t_end = float(traj.times[-1])

    # ---------------------------------------------------------------- walls
    w_p0, w_p1, w_h, w_kind, w_style, w_soff = [], [], [], [], [], []

    def add_run(s_a, s_b, d, h, kind, style):
        # a block follows the road: split into <= 6 m straight pieces; skip pieces that would cut
        # into the road on the inside of a turn (intersections look open there, as in a city)
        n = max(1, int(np.ceil((s_b - s_a) / 6.0)))
        ss = np.linspace(s_a, s_b, n + 1)
        pts, _ = road.offset(ss, np.full(n + 1, d))
        ok = road.distance(pts) > abs(d) - 0.8
        soff = 0.0
        for i in range(n):
            seg = np.linalg.norm(pts[i + 1] - pts[i])
            if ok[i] and ok[i + 1] and seg > 0.3:
                w_p0.append(pts[i]); w_p1.append(pts[i + 1]); w_h.append(h); w_kind.append(kind)
                w_style.append(style); w_soff.append(soff)
            soff += seg

    for side in (-1.0, 1.0):
        s = s_lo
        while s < s_hi:
            length = rng.uniform(8.0, 35.0)
            if rng.random() < 0.82 * min(1.0, density):
                d = side * (rng.uniform(8.2, 10.5) if side < 0 else rng.uniform(9.6, 12.0))
                add_run(s, min(s + length, s_hi), d, rng.uniform(5.0, 16.0), FACADE, int(rng.integers(6)))
            elif rng.random() < 0.6:
                d = side * (rng.uniform(6.6, 7.4) if side < 0 else rng.uniform(7.9, 8.8))
                add_run(s, min(s + length, s_hi), d, rng.uniform(1.0, 1.4), FENCE, int(rng.integers(2)))
            s += length + (rng.uniform(0.0, 10.0) if rng.random() < 0.4 else 0.0)

    # ---------------------------------------------------------------- static boxes
    b_c, b_yaw, b_dims, b_kind = [], [], [], []

    def add_box(s, d, kind, yaw_off=0.0):
        p, h = road.offset(np.array([s]), np.array([d]))
        if road.distance(p)[0] < abs(d) - 0.8:
            return
        dims = [rng.uniform(*r) for r in DIMS[kind]]
        b_c.append(p[0]); b_yaw.append(h[0] + yaw_off); b_dims.append(dims); b_kind.append(kind)

    for side, d_pole in ((-1.0, -5.8), (1.0, 7.0)):
        s = s_lo + rng.uniform(0, 20)
        while s < s_hi:
            add_box(s, d_pole + rng.uniform(-0.3, 0.3), POLE)
            s += rng.uniform(15.0, 35.0) / max(density, 0.2)
        s = s_lo + rng.uniform(0, 15)
        while s < s_hi:           # street trees on the pavement, in rows with gaps
            if rng.random() < 0.5:
                add_box(s, d_pole + side * rng.uniform(0.4, 1.0), TREE)
            s += rng.uniform(7.0, 14.0) / max(density, 0.2)
        s = s_lo + rng.uniform(0, 10)
        d_park = PARKED_RIGHT if side < 0 else PARKED_LEFT
        while s < s_hi:
            if rng.random() < 0.55:
                n_row = int(rng.integers(1, 6))
                for _ in range(n_row):
                    add_box(s, d_park + rng.uniform(-0.2, 0.2), PARKED_CAR, rng.normal(0, 0.04))
                    s += rng.uniform(5.2, 6.5)
            s += rng.uniform(6.0, 30.0)

    # ---------------------------------------------------------------- moving objects
    m_s0, m_speed, m_dir, m_d, m_dims, m_kind = [], [], [], [], [], []
    ego_s = traj.s
    times = traj.times

    def add_mover(kind, d, direction, speed, s_range):
        s0 = rng.uniform(*s_range)
        if kind == CAR and d == EGO_LANE:
            # same lane as the ego car: keep it well ahead of the ego at every frame
            gap = s0 + speed * times - ego_s
            if gap.min() < 9.0:
                return
        m_s0.append(s0); m_speed.append(speed); m_dir.append(direction); m_d.append(d)
        m_dims.append([rng.uniform(*r) for r in DIMS[kind]]); m_kind.append(kind)

    span = (s_lo - 60.0, s_hi + 60.0)
    n_per_100m = lambda rate: int(rng.poisson(rate * (span[1] - span[0]) / 100.0 * density))
    for _ in range(n_per_100m(1.6)):
        add_mover(CAR, ONCOMING_LANE + rng.uniform(-0.3, 0.3), -1.0, rng.uniform(3.0, 12.0), (span[0], span[1] + 12.0 * t_end))
    for _ in range(n_per_100m(0.8)):
        add_mover(CAR, EGO_LANE + rng.uniform(-0.2, 0.2), 1.0, rng.uniform(3.0, 12.0), (float(ego_s[0]) + 10.0, span[1]))
    for _ in range(n_per_100m(1.6)):
        direction = rng.choice([-1.0, 1.0])
        add_mover(CYCLIST, BIKE_LANE + rng.uniform(-0.4, 0.4) + (0.0 if direction > 0 else -1.0), direction,
                  rng.uniform(2.5, 6.5), span)
    for _ in range(n_per_100m(1.2)):
        side = rng.choice([PAVEMENT_RIGHT, PAVEMENT_LEFT])
        add_mover(PEDESTRIAN, side + rng.uniform(-0.5, 0.5), rng.choice([-1.0, 1.0]), rng.uniform(0.8, 1.7), span)

    # ---------------------------------------------------------------- lane markings
    quads = []
    def strip(s_a, s_b, d, width):
        ss = np.array([s_a, s_b, s_b, s_a]); dd = np.array([d - width / 2, d - width / 2, d + width / 2, d + width / 2])
        p, _ = road.offset(ss, dd)
        quads.append(p)
    s = s_lo - (s_lo % 6.0)
    while s < s_hi:
        strip(s, s + 3.0, 1.65, 0.12)          # dashed centre line
        s += 6.0
    s = s_lo
    while s < s_hi:
        strip(s, s + 4.0, -1.9, 0.15)          # solid edge line (in pieces so it follows turns)
        strip(s, s + 4.0, 5.0, 0.15)
        s += 4.0
    markings = np.array(quads) if quads else np.zeros((0, 4, 2))
    if len(markings):
        ok = road.distance(markings.reshape(-1, 2)).reshape(-1, 4).max(1) < 5.6
        markings = markings[ok]

    # ---------------------------------------------------------------- static wall scatterers
    sc_pos, sc_rcs, sc_kind = [], [], []
    for p0, p1, h, kind in zip(w_p0, w_p1, w_h, w_kind):
        L = np.linalg.norm(p1 - p0)
        n = max(1, int(L / (0.2 if kind == FACADE else 0.35)))
        u = (np.arange(n) + rng.random(n)) / n
        xy = p0[None] + u[:, None] * (p1 - p0)[None]
        # most returns come from the lower storey (the radar's elevation field is narrow)
        z = np.where(rng.random(n) < 0.8, rng.uniform(0.15, min(h, 4.0), n), rng.uniform(0.15, min(h, 9.0), n))
        sc_pos.append(np.concatenate([xy, z[:, None]], axis=1)); sc_rcs.append(_rcs(rng, kind, n))
        sc_kind.append(np.full(n, kind))
    # kerbs and road-surface irregularities (drains, patches): weak static returns near the ground
    for d in (-3.4, 4.7):
        ss = np.arange(s_lo, s_hi, 0.6) + rng.uniform(0, 0.6, int(np.ceil((s_hi - s_lo) / 0.6)))[:len(np.arange(s_lo, s_hi, 0.6))]
        xy, _ = road.offset(ss, np.full(len(ss), d) + rng.normal(0, 0.1, len(ss)))
        ok = road.distance(xy) > abs(d) - 0.5
        xy = xy[ok]
        sc_pos.append(np.concatenate([xy, rng.uniform(0.02, 0.15, (len(xy), 1))], axis=1))
        sc_rcs.append(_rcs(rng, KERB, len(xy))); sc_kind.append(np.full(len(xy), KERB))
    ss = rng.uniform(s_lo, s_hi, int((s_hi - s_lo) * 0.4))
    xy, _ = road.offset(ss, rng.uniform(-3.0, 4.5, len(ss)))
    sc_pos.append(np.concatenate([xy, np.zeros((len(xy), 1))], axis=1))
    sc_rcs.append(_rcs(rng, GROUND, len(xy))); sc_kind.append(np.full(len(xy), GROUND))
    sc_pos = np.concatenate(sc_pos) if sc_pos else np.zeros((0, 3))
    sc_rcs = np.concatenate(sc_rcs) if sc_rcs else np.zeros(0)
    sc_kind = np.concatenate(sc_kind) if sc_kind else np.zeros(0, dtype=int)

    box_dims = np.array(b_dims).reshape(-1, 3)
    box_kind = np.array(b_kind, dtype=int)
    mov_dims = np.array(m_dims).reshape(-1, 3)
    mov_kind = np.array(m_kind, dtype=int)
    return Scene(
        road=road,
        wall_p0=np.array(w_p0).reshape(-1, 2), wall_p1=np.array(w_p1).reshape(-1, 2), wall_h=np.array(w_h),
        wall_kind=np.array(w_kind, dtype=int), wall_style=np.array(w_style, dtype=int), wall_soff=np.array(w_soff),
        box_c=np.array(b_c).reshape(-1, 2), box_yaw=np.array(b_yaw), box_dims=box_dims, box_kind=box_kind,
        box_color=np.array([_color(rng, k) for k in box_kind]).reshape(-1, 3),
        mov_s0=np.array(m_s0), mov_speed=np.array(m_speed), mov_dir=np.array(m_dir), mov_d=np.array(m_d),
        mov_dims=mov_dims, mov_kind=mov_kind, mov_color=np.array([_color(rng, k) for k in mov_kind]).reshape(-1, 3),
        markings=markings, sc_pos=sc_pos, sc_rcs=sc_rcs, sc_kind=sc_kind,
        box_sc=[_box_template(rng, k, d) for k, d in zip(box_kind, box_dims)],
        mov_sc=[_box_template(rng, k, d) for k, d in zip(mov_kind, mov_dims)],
    )
