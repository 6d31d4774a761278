"""Camera rendering of the synthetic scene: textured planes drawn with exact homographies.

Every surface of the world is planar (ground, facades, fences, box faces), so each one is drawn
with ``cv2.warpPerspective`` of its texture by the homography ``H = K [R u, R v, R o + t]`` that
maps texture pixels onto the image, restricted to the bounding box of the polygon (clipped to the
near plane first) and masked by the projected polygon; surfaces are painted far to near. The
image is therefore an exact perspective view of the same world the radar sees, from the camera
pose ``T_world_cam = T_world_radar @ inv(T_cam_radar)``, so image motion carries the ego motion
and the objects' motion. Textures (tileable asphalt noise, facades with window grids, hedges and
fences) are procedural, deterministic per seed, and mip-mapped by depth to limit aliasing.
"""
from __future__ import annotations

from typing import List, Tuple

import cv2
import numpy as np

from fourdrvo.data.synthetic.scene import (CAR, CYCLIST, FACADE, FENCE, PARKED_CAR, PEDESTRIAN, POLE, TREE,
                                           Scene)
from fourdrvo.geometry import invert_pose

NEAR = 0.3            # m, near clipping plane
FAR = 160.0           # m
SUN = np.array([0.45, -0.35, 0.82]); SUN = SUN / np.linalg.norm(SUN)
GROUND_PPM = 64.0     # texels per metre of the ground tile
GROUND_TILE = 1024    # texels (16 m)
FACADE_PPM = 32.0
FENCE_PPM = 48.0


def _periodic_noise(rng, h, w, beta, channels=1):
    """Tileable 1/f^beta noise in [-1, 1] (FFT filtering is periodic by construction)."""
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx ** 2 + fy ** 2)
    f[0, 0] = 1.0
    out = []
    for _ in range(channels):
        spec = np.fft.rfft2(rng.standard_normal((h, w))) / f ** beta
        spec[0, 0] = 0
        n = np.fft.irfft2(spec, s=(h, w))
        out.append(n / (np.abs(n).max() + 1e-9))
    return np.stack(out, -1) if channels > 1 else out[0]


def _pyramid(img: np.ndarray, levels: int) -> List[np.ndarray]:
    out = [img]
    for _ in range(levels - 1):
        if min(out[-1].shape[:2]) < 8:
            break
        out.append(cv2.pyrDown(out[-1]))
    return out


def _ground_texture(rng) -> np.ndarray:
    n = GROUND_TILE
    base = _periodic_noise(rng, n, n, 1.1) * 22 + _periodic_noise(rng, n, n, 0.6) * 10
    img = np.full((n, n, 3), (92.0, 94.0, 98.0)) + base[..., None]
    # patches of repaired asphalt and paving (large, low-frequency features that track well)
    for _ in range(14):
        c = rng.integers(0, n, 2); r = rng.integers(30, 160, 2)
        col = rng.uniform(-25, 25) + np.array([0, 0, 0.0])
        m = np.zeros((n, n), np.uint8)
        cv2.ellipse(m, (int(c[0]), int(c[1])), (int(r[0]), int(r[1])), float(rng.uniform(0, 180)), 0, 360, 1, -1)
        img[m.astype(bool)] += col
    for _ in range(400):                       # stones / speckles
        c = rng.integers(0, n, 2)
        g = float(rng.uniform(50, 170))
        cv2.circle(img, (int(c[0]), int(c[1])), int(rng.integers(2, 6)), (g, g, g), -1)
    img = img + rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


_FACADE_COLORS = [(60, 70, 150), (120, 150, 190), (170, 175, 180), (215, 215, 220), (50, 60, 110), (140, 130, 120)]


def _facade_texture(rng, style: int) -> np.ndarray:
    spacing = rng.uniform(2.6, 4.0)
    n_win = 4
    w = int(round(n_win * spacing * FACADE_PPM))
    h = int(16.5 * FACADE_PPM)
    base = np.array(_FACADE_COLORS[style % len(_FACADE_COLORS)], dtype=np.float64) * rng.uniform(0.85, 1.1)
    img = base[None, None] + _periodic_noise(rng, h, w, 1.0)[..., None] * 18 + rng.normal(0, 5, (h, w, 3))
    if style % 3 == 0:                          # brick courses (every ~0.3 m, visible up close)
        for y in range(0, h, int(0.3 * FACADE_PPM)):
            img[y:y + 1] *= 0.8
    floor_h = rng.uniform(2.9, 3.5)
    ww, wh = rng.uniform(1.0, 1.6), rng.uniform(1.3, 1.8)
    px = lambda m: int(round(m * FACADE_PPM))
    for f in range(6):
        z_lo = 0.9 + f * floor_h                 # window sill height above ground
        for k in range(n_win):
            if f == 0 and k == int(rng.integers(n_win)):   # a door on the ground floor
                x0 = px(k * spacing + spacing / 2 - 0.5); x1 = x0 + px(1.0)
                y1 = h - 1; y0 = h - px(2.2)
                cv2.rectangle(img, (x0, y0), (x1, y1), tuple(float(v) for v in rng.uniform(20, 90, 3)), -1)
                continue
            x0 = px(k * spacing + (spacing - ww) / 2); x1 = x0 + px(ww)
            y1 = h - px(z_lo); y0 = y1 - px(wh)
            if y0 < 0:
                continue
            glass = np.array([70, 55, 40]) * rng.uniform(0.6, 1.6) + rng.normal(0, 10, 3)
            frame = base * 0.55 if style % 2 else np.array([225, 225, 225])
            cv2.rectangle(img, (x0 - 3, y0 - 3), (x1 + 3, y1 + 3), tuple(float(v) for v in frame), -1)
            cv2.rectangle(img, (x0, y0), (x1, y1), tuple(float(v) for v in glass), -1)
            if rng.random() < 0.5:               # curtains / blinds make windows distinct
                yc = y0 + int((y1 - y0) * rng.uniform(0.2, 0.7))
                cv2.rectangle(img, (x0, y0), (x1, yc), tuple(float(v) for v in rng.uniform(120, 230, 3)), -1)
            cv2.line(img, ((x0 + x1) // 2, y0), ((x0 + x1) // 2, y1), tuple(float(v) for v in frame), 2)
    return np.clip(img, 0, 255).astype(np.uint8)


def _fence_texture(rng, style: int) -> np.ndarray:
    w, h = int(2.0 * FENCE_PPM), int(1.5 * FENCE_PPM)
    if style == 0:       # hedge
        g = _periodic_noise(rng, h, w, 0.8, channels=1)
        img = np.array([40, 95, 50.0])[None, None] * (1 + 0.45 * g[..., None]) + rng.normal(0, 8, (h, w, 3))
    else:                # wooden / metal slats
        img = np.full((h, w, 3), (60.0, 90.0, 120.0)) + rng.normal(0, 6, (h, w, 3))
        for x in range(0, w, int(0.25 * FENCE_PPM)):
            img[:, x:x + 3] *= 0.5
    return np.clip(img, 0, 255).astype(np.uint8)


def _clip(poly: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Clip a convex polygon ``[n, 3]`` (camera frame) to lo <= z <= hi (Sutherland-Hodgman)."""
    for bound, keep_ge in ((lo, True), (hi, False)):
        if len(poly) == 0:
            return poly
        z = poly[:, 2]
        inside = z >= bound if keep_ge else z <= bound
        if inside.all():
            continue
        if not inside.any():
            return poly[:0]
        out = []
        n = len(poly)
        for i in range(n):
            a, b = poly[i], poly[(i + 1) % n]
            ia, ib = inside[i], inside[(i + 1) % n]
            if ia:
                out.append(a)
            if ia != ib:
                t = (bound - a[2]) / (b[2] - a[2])
                out.append(a + t * (b - a))
        poly = np.array(out)
    return poly


class Renderer:
    """Renders a :class:`Scene` from camera poses.

    Args:
        scene: the world.
        K: float64 ``[3, 3]`` intrinsics of the output image; ``size``: (width, height).
        rng: texture randomness (deterministic per seed).
    """

    def __init__(self, scene: Scene, K: np.ndarray, size: Tuple[int, int], rng: np.random.Generator):
        self.scene, self.K, self.size = scene, np.asarray(K, dtype=np.float64), size
        self.f = float(K[0, 0])
        self.ground = _pyramid(_ground_texture(rng), 7)
        self.facades = [_pyramid(_facade_texture(rng, s), 6) for s in range(6)]
        self.fences = [_pyramid(_fence_texture(rng, s), 4) for s in range(2)]
        W, H = size
        v = np.linspace(0, 1, H)[:, None, None]
        top, hor = np.array([200.0, 150.0, 110.0]), np.array([235.0, 225.0, 215.0])
        sky = top * (1 - v) + hor * v
        clouds = cv2.resize(_periodic_noise(rng, 64, 96, 1.2), (W, H), interpolation=cv2.INTER_CUBIC)
        self.sky = np.clip(np.broadcast_to(sky, (H, W, 3)) + 18 * clouds[..., None], 0, 255).astype(np.uint8)
        self.exposure = rng.uniform(0.85, 1.1)
        # the static geometry as arrays, built once: each frame then culls, transforms and clips
        # all of it with a few array operations instead of per-polygon Python
        sc = scene
        n_w = len(sc.wall_p0)
        z = np.zeros(n_w)
        self._wall_quads = np.stack([np.stack([sc.wall_p0[:, 0], sc.wall_p0[:, 1], z], 1),
                                     np.stack([sc.wall_p1[:, 0], sc.wall_p1[:, 1], z], 1),
                                     np.stack([sc.wall_p1[:, 0], sc.wall_p1[:, 1], sc.wall_h], 1),
                                     np.stack([sc.wall_p0[:, 0], sc.wall_p0[:, 1], sc.wall_h], 1)], 1) \
            if n_w else np.zeros((0, 4, 3))
        self._static_faces = self._face_table(sc.box_c, sc.box_yaw, sc.box_dims, sc.box_kind, sc.box_color)

    # ------------------------------------------------------------------ drawing primitives
    def _project(self, Pc):
        uv = Pc @ self.K.T
        return uv[:, :2] / uv[:, 2:3]

    def _bbox(self, uv):
        W, H = self.size
        x0 = max(int(np.floor(uv[:, 0].min())), 0); x1 = min(int(np.ceil(uv[:, 0].max())) + 1, W)
        y0 = max(int(np.floor(uv[:, 1].min())), 0); y1 = min(int(np.ceil(uv[:, 1].max())) + 1, H)
        return x0, y0, x1, y1

    def _mask(self, uv, x0, y0, w, h):
        m = np.zeros((h, w), np.uint8)
        pts = np.round((uv - (x0, y0)) * 16).astype(np.int32)
        cv2.fillConvexPoly(m, pts, 1, lineType=cv2.LINE_8, shift=4)
        return m

    def _textured(self, img, Pc, O_c, U_c, V_c, pyr, ppm, shade, depth_for_level, aniso=1.0):
        """Draw a clipped camera-frame polygon ``Pc`` of the plane ``X = O + a U + b V`` (a, b in
        level-0 texels; U, V in metres per texel, camera frame) textured with pyramid ``pyr``."""
        uv = self._project(Pc)
        x0, y0, x1, y1 = self._bbox(uv)
        if x1 <= x0 or y1 <= y0:
            return
        tpp = depth_for_level * ppm / self.f * aniso          # texels per pixel at level 0
        L = int(np.clip(np.floor(np.log2(max(tpp, 1e-6)) + 0.5), 0, len(pyr) - 1))
        s = 2.0 ** L
        M = np.stack([U_c * s, V_c * s, O_c], axis=1)          # level-L texel -> camera ray
        Hm = self.K @ M
        Hm = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ Hm
        w, h = x1 - x0, y1 - y0
        warped = cv2.warpPerspective(pyr[L], Hm, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        if shade != 1.0:
            warped = cv2.convertScaleAbs(warped, alpha=shade)
        roi = img[y0:y1, x0:x1]
        cv2.copyTo(warped, self._mask(uv, x0, y0, w, h), roi)   # in place: roi is a view of img

    def _flat(self, img, Pc, color):
        uv = self._project(Pc)
        x0, y0, x1, y1 = self._bbox(uv)
        if x1 <= x0 or y1 <= y0:
            return
        pts = np.round(uv * 16).astype(np.int32)
        cv2.fillConvexPoly(img, pts, tuple(float(c) for c in color), lineType=cv2.LINE_AA, shift=4)

    # ------------------------------------------------------------------ frame
    def render(self, T_world_cam: np.ndarray, t: float) -> np.ndarray:
        """uint8 BGR ``[H, W, 3]`` image seen from ``T_world_cam`` at scene time ``t``."""
        sc = self.scene
        T_cw = invert_pose(T_world_cam)
        R, tr = T_cw[:3, :3], T_cw[:3, 3]
        cam = T_world_cam[:3, 3]
        to_c = lambda X: X @ R.T + tr
        img = self.sky.copy()

        # ground: a large square around the camera, split in depth bands so that each band uses a
        # mip level suited to its distance (the ground is seen at grazing angles: anisotropic)
        tile_m = GROUND_TILE / GROUND_PPM
        g0 = np.floor(cam[:2] / tile_m) * tile_m
        O = to_c(np.array([g0[0], g0[1], 0.0]))
        U = R @ np.array([1.0, 0, 0]) / GROUND_PPM
        V = R @ np.array([0, 1.0, 0]) / GROUND_PPM
        sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * FAR
        ground = to_c(np.concatenate([cam[None, :2] + sq, np.zeros((4, 1))], axis=1))
        height = max(cam[2], 0.2)
        for lo, hi in ((NEAR, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 40.0), (40.0, 80.0), (80.0, FAR)):
            P = _clip(ground, lo, hi)
            if len(P) >= 3:
                zm = 0.5 * (lo + hi)
                aniso = np.sqrt(zm / height)       # geometric mean of the two footprint axes
                self._textured(img, P, O, U, V, self.ground, GROUND_PPM, 1.0, zm, aniso)
        # lane markings
        if len(sc.markings):
            mk = sc.markings
            near = np.linalg.norm(mk[:, 0] - cam[None, :2], axis=1) < 90
            for q in mk[near]:
                P = _clip(to_c(np.concatenate([q, np.zeros((4, 1))], axis=1)), NEAR, FAR)
                if len(P) >= 3:
                    self._flat(img, P, (215, 220, 220))

        # vertical polygons, sorted far to near
        items = []     # (depth, kind, payload)
        rng_cull = 130.0
        if len(self._wall_quads):
            near_w = np.minimum(np.linalg.norm(sc.wall_p0 - cam[:2], axis=1),
                                np.linalg.norm(sc.wall_p1 - cam[:2], axis=1)) <= rng_cull
            idx = np.nonzero(near_w)[0]
            for i, Pc in zip(idx, self._clipped(self._wall_quads[idx] @ R.T + tr)):
                if Pc is not None:
                    items.append((float(Pc[:, 2].mean()), "wall", (int(i), Pc)))
        faces, centres, normals, colors, owner_c = self._static_faces
        if len(sc.mov_s0):
            mc, myaw, _, _ = sc.mover_state(t)
            mf = self._face_table(mc, myaw, sc.mov_dims, sc.mov_kind, sc.mov_color)
            faces, centres, normals, colors, owner_c = (np.concatenate([a, b]) for a, b in
                                                        zip((faces, centres, normals, colors, owner_c), mf))
        if len(faces):
            # distance culling by the owning object's centre, then back-face culling
            vis = np.linalg.norm(owner_c - cam[:2], axis=1) <= rng_cull
            vis &= np.einsum("fj,fj->f", normals, cam[None] - centres) > 0
            idx = np.nonzero(vis)[0]
            shade = 0.55 + 0.45 * np.maximum(0.0, normals[idx] @ SUN)
            for j, Pc in enumerate(self._clipped(faces[idx] @ R.T + tr)):
                if Pc is not None:
                    items.append((float(Pc[:, 2].mean()), "flat", (Pc, colors[idx[j]] * shade[j])))
        items.sort(key=lambda it: -it[0])
        for depth, kind, payload in items:
            if kind == "flat":
                self._flat(img, *payload)
                continue
            i, Pc = payload
            p0, p1 = sc.wall_p0[i], sc.wall_p1[i]
            d = (p1 - p0) / np.linalg.norm(p1 - p0)
            n = np.array([-d[1], d[0], 0.0])
            shade = 0.6 + 0.4 * abs(float(n @ SUN))
            if sc.wall_kind[i] == FACADE:
                pyr, ppm, tex_h = self.facades[sc.wall_style[i] % 6], FACADE_PPM, 16.5
            else:
                pyr, ppm, tex_h = self.fences[sc.wall_style[i] % 2], FENCE_PPM, 1.5
            # texture row 0 is at height tex_h; columns run along the wall from its block start
            o_w = np.array([p0[0] - d[0] * sc.wall_soff[i], p0[1] - d[1] * sc.wall_soff[i], tex_h])
            self._textured(img, Pc, to_c(o_w), R @ np.array([d[0], d[1], 0.0]) / ppm,
                           R @ np.array([0, 0, -1.0]) / ppm, pyr, ppm, shade, depth)
        if self.exposure != 1.0:
            img = cv2.convertScaleAbs(img, alpha=self.exposure)
        return img

    @staticmethod
    def _clipped(polys: np.ndarray):
        """Camera-frame polygons ``[F, n, 3]`` clipped to NEAR <= z <= FAR: one array per polygon,
        None where fewer than 3 vertices remain (the common all-inside case is not clipped)."""
        z = polys[..., 2]
        inside = (z >= NEAR).all(1) & (z <= FAR).all(1)
        out = []
        for f in range(len(polys)):
            P = polys[f] if inside[f] else _clip(polys[f], NEAR, FAR)
            out.append(P if len(P) >= 3 else None)
        return out

    def _face_table(self, centers, yaws, dims, kinds, colors):
        """Every face of the objects as arrays in the painting order of the object list (object,
        part, face): world quads ``[F, 4, 3]``, their centroids ``[F, 3]`` (back-face culling),
        outward normals ``[F, 3]``, part colours ``[F, 3]`` and the owning object's centre ``[F, 2]``
        (distance culling)."""
        quads, normals, cols, owners = [], [], [], []
        for c, yaw, d, kind, color in zip(centers, yaws, dims, kinds, colors):
            for (cx, cy), ang, (l, w), z0, z1, col in self._box_parts(c, yaw, d, kind, color):
                for face, n in self._box_faces(cx, cy, ang, l, w, z0, z1):
                    quads.append(face); normals.append(n); cols.append(np.asarray(col, float)); owners.append(c)
        if not quads:
            return np.zeros((0, 4, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 2))
        quads = np.array(quads)
        return quads, quads.mean(1), np.array(normals), np.array(cols), np.array(owners, dtype=float)

    @staticmethod
    def _box_parts(c, yaw, dims, kind, color):
        """An object as boxes: ((cx, cy), yaw, (length, width), z0, z1, colour)."""
        l, w, h = dims
        co, si = np.cos(yaw), np.sin(yaw)
        if kind in (CAR, PARKED_CAR):
            glass = np.asarray(color, float) * 0.25 + np.array([45, 35, 30])
            back = -0.12 * l
            return [((c[0], c[1]), yaw, (l, w), 0.22, 0.55 * h, color),
                    ((c[0] + co * back, c[1] + si * back), yaw, (0.55 * l, 0.92 * w), 0.55 * h, h, glass),
                    ((c[0], c[1]), yaw, (0.8 * l, 0.96 * w), 0.0, 0.22, (25, 25, 25))]
        if kind == TREE:
            return [((c[0], c[1]), yaw, (l, w), 0.0, 2.6, (40, 60, 80)),
                    ((c[0], c[1]), yaw + 0.6, (3.0, 3.0), 2.6, h, (50, 110, 60))]
        if kind == CYCLIST:
            return [((c[0], c[1]), yaw, (l, 0.12), 0.0, 0.95, (40, 40, 40)),
                    ((c[0], c[1]), yaw, (0.45, w), 0.95, h, color)]
        return [((c[0], c[1]), yaw, (l, w), 0.0, h, color)]

    @staticmethod
    def _box_faces(cx, cy, yaw, l, w, z0, z1):
        co, si = np.cos(yaw), np.sin(yaw)
        fx, fy = np.array([co, si]), np.array([-si, co])
        cs = [np.array([cx, cy]) + sx * l / 2 * fx + sy * w / 2 * fy for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
        faces = []
        for k in range(4):
            a, b = cs[k], cs[(k + 1) % 4]
            e = b - a
            n = np.array([e[1], -e[0], 0.0]); n /= np.linalg.norm(n)
            faces.append((np.array([[a[0], a[1], z0], [b[0], b[1], z0], [b[0], b[1], z1], [a[0], a[1], z1]]), n))
        faces.append((np.array([[p[0], p[1], z1] for p in cs]), np.array([0, 0, 1.0])))
        return faces
