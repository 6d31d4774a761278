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
A :class:`ScenePreset` (old town, wide road, campus, parking lot) sets the street width, what lines
it and how busy it is; ``build_scene`` draws one per clip. The scene holds only geometry (surfaces
and objects): radar detections are drawn anew on those surfaces every scan (``radar.py``), so no
scatterer is fixed in the world.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Tuple

import numpy as np

from fourdrvo.data.synthetic.trajectory import Trajectory

# surface / object kinds (also used to pick RCS and colours)
FACADE, FENCE, POLE, PARKED_CAR, CAR, CYCLIST, PEDESTRIAN, CLUTTER, GHOST, GROUND, TREE, KERB, BICYCLE, \
    SIDELOBE = range(14)
KIND_NAMES = ("facade", "fence", "pole", "parked_car", "car", "cyclist", "pedestrian", "clutter", "ghost", "ground",
              "tree", "kerb", "parked_bicycle", "sidelobe")
#: kinds that move (their points carry a non-zero absolute radial velocity)
MOVING_KINDS = (CAR, CYCLIST, PEDESTRIAN)

# base RCS (mean, std) in dBsm per kind; VoD spans about -57..+51 dBsm (notes 1.2)
RCS_MODEL = {FACADE: (2.0, 6.0), FENCE: (-2.0, 5.0), POLE: (8.0, 4.0), PARKED_CAR: (6.0, 6.0),
             CAR: (6.0, 6.0), CYCLIST: (-3.0, 4.0), PEDESTRIAN: (-8.0, 4.0), CLUTTER: (-15.0, 7.0),
             GROUND: (-14.0, 5.0), TREE: (-1.0, 5.0), KERB: (-14.0, 5.0), BICYCLE: (-6.0, 4.0)}
RCS_MIN, RCS_MAX = -57.0, 51.0

# object dimensions (length, width, height) ranges
DIMS = {CAR: ((3.8, 4.9), (1.65, 1.95), (1.4, 1.65)), PARKED_CAR: ((3.8, 4.9), (1.65, 1.95), (1.4, 1.7)),
        CYCLIST: ((1.6, 1.9), (0.5, 0.7), (1.6, 1.85)), PEDESTRIAN: ((0.4, 0.6), (0.4, 0.6), (1.6, 1.9)),
        POLE: ((0.12, 0.2), (0.12, 0.2), (3.5, 8.0)), TREE: ((0.3, 0.6), (0.3, 0.6), (5.0, 10.0)),
        BICYCLE: ((1.6, 1.8), (0.35, 0.5), (0.95, 1.1))}

EGO_LANE = 0.0


@dataclass(frozen=True)
class ScenePreset:
    """What lines a street and how busy it is (offsets in m from the ego lane, left positive;
    rates per 100 m of road; probabilities per block)."""

    name: str
    facade_right: Tuple[float, float]          # lateral distance ranges of the facades
    facade_left: Tuple[float, float]
    facade_prob: float                         # a block is a facade (else maybe a fence / hedge)
    fence_prob: float
    facade_height: Tuple[float, float]
    parked_right: float                        # parked-car lines (offset); None-like = nan: none
    parked_left: float
    parked_prob: float                         # a stretch of kerb has a row of parked cars
    bicycle_rate: float                        # parked bicycles (rows) per 100 m
    pole_spacing: Tuple[float, float]
    tree_prob: float
    oncoming_lane: float
    bike_lane: float
    pavement_right: float
    pavement_left: float
    kerb_right: float
    kerb_left: float
    car_rate: float                            # oncoming cars per 100 m (ego-lane cars: half)
    cyclist_rate: float
    pedestrian_rate: float


PRESETS = {
    # narrow brick streets of an old town: facades 4-7 m from the lane, parked bicycles, few cars
    "old_town": ScenePreset("old_town", (3.6, 5.0), (5.5, 7.0), 0.92, 0.5, (6.0, 14.0), float("nan"), 4.6, 0.3,
                            6.0, (12.0, 25.0), 0.2, 2.9, -2.0, -3.2, 4.4, -2.0, 3.8, 0.6, 2.5, 2.5),
    # the default city street of the older generator (VoD's Delft suburbs)
    "street": ScenePreset("street", (8.2, 10.5), (9.6, 12.0), 0.82, 0.6, (5.0, 16.0), -4.4, 5.8, 0.55,
                          0.8, (15.0, 35.0), 0.5, 3.3, -2.7, -6.6, 7.9, -3.4, 4.7, 1.6, 1.6, 1.2),
    # wide arterial road: distant facades, central reservation fences, more and faster traffic
    "wide_road": ScenePreset("wide_road", (13.0, 22.0), (16.0, 26.0), 0.6, 0.7, (8.0, 25.0), -6.5, float("nan"),
                             0.25, 0.0, (20.0, 40.0), 0.6, 3.6, -4.2, -8.5, 11.0, -5.0, 7.2, 3.0, 1.0, 0.4),
    # campus: isolated buildings set back, hedges, trees, many cyclists and pedestrians
    "campus": ScenePreset("campus", (10.0, 25.0), (10.0, 25.0), 0.45, 0.7, (8.0, 20.0), float("nan"), float("nan"),
                          0.0, 3.0, (18.0, 35.0), 0.8, 3.1, -2.6, -5.5, 6.5, -3.2, 4.5, 0.5, 3.5, 3.0),
    # parking lot: rows of parked cars either side, few walls, slow traffic
    "parking": ScenePreset("parking", (18.0, 30.0), (18.0, 30.0), 0.35, 0.5, (4.0, 10.0), -3.6, 4.6, 0.9,
                           0.5, (20.0, 40.0), 0.3, 2.8, -2.2, -9.0, 9.5, -3.0, 4.0, 1.0, 0.4, 1.2),
}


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
    # kerb stones: ground-level line segments [K, 2] (radar targets only; not rendered)
    kerb_p0: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    kerb_p1: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    preset: str = "street"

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


def build_scene(rng: np.random.Generator, traj: Trajectory, density: float = 1.0,
                preset: "ScenePreset | str" = "street") -> Scene:
    """Lay out a world around the clip's road (deterministic given ``rng``) in the style of
    ``preset`` (a :class:`ScenePreset` or a key of :data:`PRESETS`)."""
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"preset: unknown scene type {preset!r}; choose from {sorted(PRESETS)}")
        preset = PRESETS[preset]
    P = preset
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
        rng_d = P.facade_right if side < 0 else P.facade_left
        kerb = abs(P.kerb_right if side < 0 else P.kerb_left)
        while s < s_hi:
            length = rng.uniform(8.0, 35.0)
            if rng.random() < P.facade_prob * min(1.0, density):
                d = side * rng.uniform(*rng_d)
                add_run(s, min(s + length, s_hi), d, rng.uniform(*P.facade_height), FACADE, int(rng.integers(6)))
            elif rng.random() < P.fence_prob:
                d = side * rng.uniform(kerb + 1.5, max(kerb + 2.0, min(rng_d[0], kerb + 5.0)))
                add_run(s, min(s + length, s_hi), d, rng.uniform(0.8, 1.6), FENCE, int(rng.integers(2)))
            s += length + (rng.uniform(0.0, 10.0) if rng.random() < 0.4 else 0.0)

    # ---------------------------------------------------------------- static boxes
    b_c, b_yaw, b_dims, b_kind = [], [], [], []

    def add_box(s, d, kind, yaw_off=0.0):
        p, h = road.offset(np.array([s]), np.array([d]))
        if road.distance(p)[0] < abs(d) - 0.8:
            return
        dims = [rng.uniform(*r) for r in DIMS[kind]]
        b_c.append(p[0]); b_yaw.append(h[0] + yaw_off); b_dims.append(dims); b_kind.append(kind)

    for side in (-1.0, 1.0):
        kerb = P.kerb_right if side < 0 else P.kerb_left
        d_pole = kerb + side * 0.6
        s = s_lo + rng.uniform(0, 20)
        while s < s_hi:
            add_box(s, d_pole + rng.uniform(-0.3, 0.3), POLE)
            s += rng.uniform(*P.pole_spacing) / max(density, 0.2)
        s = s_lo + rng.uniform(0, 15)
        while s < s_hi:           # street trees on the pavement, in rows with gaps
            if rng.random() < P.tree_prob:
                add_box(s, d_pole + side * rng.uniform(0.4, 1.5), TREE)
            s += rng.uniform(7.0, 14.0) / max(density, 0.2)
        d_park = P.parked_right if side < 0 else P.parked_left
        if np.isfinite(d_park):
            s = s_lo + rng.uniform(0, 10)
            while s < s_hi:
                if rng.random() < P.parked_prob:
                    n_row = int(rng.integers(1, 8))
                    for _ in range(n_row):
                        add_box(s, d_park + rng.uniform(-0.2, 0.2), PARKED_CAR, rng.normal(0, 0.04))
                        s += rng.uniform(5.2, 6.5)
                s += rng.uniform(4.0, 30.0)
        # parked bicycles: racks of 3-12 bikes across the pavement, against the facades
        n_racks = int(rng.poisson(P.bicycle_rate * (s_hi - s_lo) / 100.0 / 2.0))
        for _ in range(n_racks):
            s0 = rng.uniform(s_lo, s_hi)
            d_b = kerb + side * rng.uniform(0.8, 1.6)
            for j in range(int(rng.integers(3, 13))):
                add_box(s0 + 0.65 * j, d_b, BICYCLE, np.pi / 2 + rng.normal(0, 0.15))

    # ---------------------------------------------------------------- moving objects
    m_s0, m_speed, m_dir, m_d, m_dims, m_kind = [], [], [], [], [], []
    ego_s = traj.s
    times = traj.times

    def add_mover(kind, d, direction, speed, s_range):
        s0 = rng.uniform(*s_range)
        if kind == CAR and direction > 0 and abs(d - EGO_LANE) < 1.5:
            # same lane as the ego car: keep it well ahead of the ego at every frame
            gap = s0 + speed * times - ego_s
            if gap.min() < 9.0:
                return
        m_s0.append(s0); m_speed.append(speed); m_dir.append(direction); m_d.append(d)
        m_dims.append([rng.uniform(*r) for r in DIMS[kind]]); m_kind.append(kind)

    span = (s_lo - 60.0, s_hi + 60.0)
    n_per_100m = lambda rate: int(rng.poisson(rate * (span[1] - span[0]) / 100.0 * density))
    v_hi = 16.0 if P.name == "wide_road" else 12.0
    for _ in range(n_per_100m(P.car_rate)):
        add_mover(CAR, P.oncoming_lane + rng.uniform(-0.3, 0.3), -1.0, rng.uniform(3.0, v_hi),
                  (span[0], span[1] + v_hi * t_end))
    for _ in range(n_per_100m(P.car_rate / 2)):
        add_mover(CAR, EGO_LANE + rng.uniform(-0.2, 0.2), 1.0, rng.uniform(3.0, v_hi), (float(ego_s[0]) + 10.0, span[1]))
    for _ in range(n_per_100m(P.cyclist_rate)):
        direction = rng.choice([-1.0, 1.0])
        add_mover(CYCLIST, P.bike_lane + rng.uniform(-0.4, 0.4) + (0.0 if direction > 0 else -0.8), direction,
                  rng.uniform(2.5, 6.5), span)
    for _ in range(n_per_100m(P.pedestrian_rate)):
        side = rng.choice([P.pavement_right, P.pavement_left])
        add_mover(PEDESTRIAN, side + rng.uniform(-0.5, 0.5), rng.choice([-1.0, 1.0]), rng.uniform(0.8, 1.7), span)

    # ---------------------------------------------------------------- lane markings
    quads = []
    def strip(s_a, s_b, d, width):
        ss = np.array([s_a, s_b, s_b, s_a]); dd = np.array([d - width / 2, d - width / 2, d + width / 2, d + width / 2])
        p, _ = road.offset(ss, dd)
        quads.append(p)
    s = s_lo - (s_lo % 6.0)
    while s < s_hi:
        strip(s, s + 3.0, P.oncoming_lane / 2, 0.12)          # dashed centre line
        s += 6.0
    s = s_lo
    while s < s_hi:
        strip(s, s + 4.0, -1.9, 0.15)          # solid edge line (in pieces so it follows turns)
        strip(s, s + 4.0, P.oncoming_lane + 1.7, 0.15)
        s += 4.0
    markings = np.array(quads) if quads else np.zeros((0, 4, 2))
    if len(markings):
        ok = road.distance(markings.reshape(-1, 2)).reshape(-1, 4).max(1) < P.oncoming_lane + 2.3
        markings = markings[ok]

    # ---------------------------------------------------------------- kerbs (radar only)
    k_p0, k_p1 = [], []
    for d in (preset.kerb_right, preset.kerb_left):
        ss = np.arange(s_lo, s_hi, 4.0)
        pts, _ = road.offset(ss, np.full(len(ss), d))
        ok = road.distance(pts) > abs(d) - 0.5
        for i in range(len(ss) - 1):
            if ok[i] and ok[i + 1]:
                k_p0.append(pts[i]); k_p1.append(pts[i + 1])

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
        markings=markings, kerb_p0=np.array(k_p0).reshape(-1, 2), kerb_p1=np.array(k_p1).reshape(-1, 2),
        preset=preset.name,
    )
