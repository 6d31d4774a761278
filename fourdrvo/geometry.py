"""Rigid-body geometry shared by the data reader, the model, the metrics and the baselines.

One convention everywhere (the reason this module exists):

* Poses are 4x4 homogeneous matrices ``T_a_b`` that map points from frame ``b`` into frame ``a``:
  ``p_a = T_a_b @ p_b``. Relative odometry poses are ``T_{k<-k+1}`` (frame k+1 into frame k), the
  trajectory is accumulated as ``P_{k+1} = P_k @ T_{k<-k+1}``.
* Euler angles are ``(rx, ry, rz)`` in radians = (roll about x, pitch about y, yaw about z) of the
  radar frame (x forward, y left, z up), composed as ``R = Rz(rz) @ Ry(ry) @ Rx(rx)`` (the "ZYX"
  or "yaw-pitch-roll" convention). ``matrix_to_euler`` returns pitch in [-pi/2, pi/2].
* Quaternions are ``(qx, qy, qz, qw)`` with ``qw >= 0`` (the TUM trajectory order).
* A trajectory of ``n`` frames is ``P[n, 4, 4]`` of absolute poses ``T_0_k`` (frame ``k`` into the
  frame of the first scan), float64; relative poses ``T_{k<-k+1}`` stack as ``rel[n-1, 4, 4]``.

Every function accepts numpy arrays or torch tensors with any leading batch shape and returns the
same kind; torch versions are differentiable (the model uses them in its pose head and loss).
"""
from __future__ import annotations

import math
from typing import Tuple, Union

import numpy as np
import torch

Array = Union[np.ndarray, torch.Tensor]


def _is_torch(x) -> bool:
    return isinstance(x, torch.Tensor)


def _stack(xs, axis, like):
    return torch.stack(xs, dim=axis) if _is_torch(like) else np.stack(xs, axis=axis)


def _check_last(x: Array, shape: Tuple[int, ...], name: str) -> None:
    if tuple(x.shape[len(x.shape) - len(shape):]) != shape:
        raise ValueError(f"{name}: expected shape [..., {', '.join(map(str, shape))}], got {tuple(x.shape)}")


def euler_to_matrix(euler: Array) -> Array:
    """``euler[..., 3]`` (rx, ry, rz) radians -> ``R[..., 3, 3] = Rz @ Ry @ Rx``."""
    _check_last(euler, (3,), "euler")
    if _is_torch(euler):
        return _euler_to_matrix_torch(euler)
    rx, ry, rz = euler[..., 0], euler[..., 1], euler[..., 2]
    cx, sx = np.cos(rx), np.sin(rx)
    cy, sy = np.cos(ry), np.sin(ry)
    cz, sz = np.cos(rz), np.sin(rz)
    rows = [
        [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
        [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
        [-sy, cy * sx, cy * cx],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def _euler_to_matrix_torch(euler: torch.Tensor) -> torch.Tensor:
    """Torch ``euler_to_matrix`` as the product of the three elementary rotations, built by one
    ``stack``: ~13 dispatched ops instead of ~35 for the entry-by-entry formula (the model's
    eager forward, which calls this at every level, is bound by per-op dispatch). Same values up
    to rounding (a product entry is the same two-term sum); zero angles give exactly the
    identity, and a product with it is exact."""
    c, s = torch.cos(euler), torch.sin(euler)
    (cx, cy, cz), (sx, sy, sz), (nx, ny, nz) = c.unbind(-1), s.unbind(-1), (-s).unbind(-1)
    o, i = torch.zeros_like(cx), torch.ones_like(cx)
    Rx, Ry, Rz = torch.stack([i, o, o, o, cx, nx, o, sx, cx,      # Rx(rx)
                              cy, o, sy, o, i, o, ny, o, cy,      # Ry(ry)
                              cz, nz, o, sz, cz, o, o, o, i],     # Rz(rz)
                             -1).unflatten(-1, (3, 3, 3)).unbind(-3)
    return Rz @ Ry @ Rx


def matrix_to_euler(R: Array) -> Array:
    """``R[..., 3, 3]`` -> ``(rx, ry, rz)`` with ``R = Rz(rz) Ry(ry) Rx(rx)``; ry in [-pi/2, pi/2].

    At gimbal lock (|ry| = pi/2) rx is set to 0 and the remaining angle goes to rz.
    """
    _check_last(R, (3, 3), "R")
    lib = torch if _is_torch(R) else np
    sy = -R[..., 2, 0]
    sy = lib.clip(sy, -1.0, 1.0) if not _is_torch(R) else sy.clamp(-1.0, 1.0)
    ry = lib.arcsin(sy) if not _is_torch(R) else torch.asin(sy)
    atan2 = np.arctan2 if not _is_torch(R) else torch.atan2
    cy = lib.sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2)
    rx = atan2(R[..., 2, 1], R[..., 2, 2])
    rz = atan2(R[..., 1, 0], R[..., 0, 0])
    locked = cy < 1e-9
    if (locked.any() if _is_torch(R) else np.any(locked)):
        rx_l = lib.zeros_like(rx)
        rz_l = atan2(-R[..., 0, 1], R[..., 1, 1])
        rx = lib.where(locked, rx_l, rx)
        rz = lib.where(locked, rz_l, rz)
    return _stack([rx, ry, rz], -1, R)


def matrix_to_euler_traceable(R: torch.Tensor) -> torch.Tensor:
    """Torch-only ``matrix_to_euler`` without data-dependent control flow (for the model's forward).

    Same convention and values as ``matrix_to_euler``; the gimbal-lock branch is always computed
    and selected with ``torch.where`` (no ``.any()`` host sync), so it runs under CUDA-graph capture
    and ``torch.compile(fullgraph=True)``. ``sin(ry)`` is clamped just inside [-1, 1] so the
    gradient of ``asin`` stays finite.
    """
    _check_last(R, (3, 3), "R")
    eps = 1e-6 if R.dtype != torch.float64 else 1e-12
    # r[3 * i + j] = R[..., i, j]: one unbind instead of a select per entry (dispatch-bound forward).
    r = R.flatten(-2).unbind(-1)
    ry = torch.asin((-r[6]).clamp(-1.0 + eps, 1.0 - eps))
    locked = r[0] ** 2 + r[3] ** 2 < 1e-18
    # The three atan2 of both branches in one call: rx and rz away from gimbal lock, rz at it.
    # Each unselected branch gets harmless arguments (0, 1): atan2(0, 0) has a NaN gradient that
    # torch.where would otherwise propagate (0 * NaN).
    live = torch.stack([~locked, ~locked, locked], -1)
    ang = torch.atan2(torch.where(live, torch.stack([r[7], r[3], -r[1]], -1), 0.0),
                      torch.where(live, torch.stack([r[8], r[0], r[4]], -1), 1.0))
    rx_free, rz_free, rz_lock = ang.unbind(-1)
    rx = torch.where(locked, 0.0, rx_free)
    rz = torch.where(locked, rz_lock, rz_free)
    return torch.stack([rx, ry, rz], -1)


def orthonormalize(R: Array) -> Array:
    """Nearest rotation matrix (SVD projection, det = +1) to each ``R[..., 3, 3]``.

    Rotations read from text files or produced by a network are not exactly orthonormal; composing
    or taking ``acos`` of them silently hides errors, so every evaluation path calls this first.
    """
    _check_last(R, (3, 3), "R")
    if _is_torch(R):
        U, _, Vh = torch.linalg.svd(R)
        d = torch.sign(torch.linalg.det(U @ Vh))
        D = torch.ones(R.shape[:-2] + (3,), dtype=R.dtype, device=R.device)
        D[..., 2] = d
        return U @ (D.unsqueeze(-1) * Vh)
    U, _, Vh = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vh))
    D = np.ones(R.shape[:-2] + (3,), dtype=R.dtype)
    D[..., 2] = d
    return U @ (D[..., :, None] * Vh)


def make_pose(R: Array, t: Array) -> Array:
    """``R[..., 3, 3]``, ``t[..., 3]`` -> ``T[..., 4, 4]``."""
    _check_last(R, (3, 3), "R")
    _check_last(t, (3,), "t")
    if _is_torch(R):
        top = torch.cat([R, t.unsqueeze(-1).to(R.dtype)], dim=-1)
        bottom = torch.zeros(R.shape[:-2] + (1, 4), dtype=R.dtype, device=R.device)
        bottom[..., 0, 3] = 1.0
        return torch.cat([top, bottom], dim=-2)
    T = np.zeros(R.shape[:-2] + (4, 4), dtype=np.result_type(R, t))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def pose_from_euler_t(euler: Array, t: Array) -> Array:
    return make_pose(euler_to_matrix(euler), t)


def euler_t_from_pose(T: Array) -> Tuple[Array, Array]:
    """``T[..., 4, 4]`` -> ``(euler[..., 3], t[..., 3])`` (rotation orthonormalised first)."""
    _check_last(T, (4, 4), "T")
    return matrix_to_euler(orthonormalize(T[..., :3, :3])), T[..., :3, 3]


def invert_pose(T: Array) -> Array:
    """Closed-form inverse of rigid ``T[..., 4, 4]`` (assumes an orthonormal rotation)."""
    _check_last(T, (4, 4), "T")
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = R.transpose(-1, -2) if _is_torch(T) else np.swapaxes(R, -1, -2)
    return make_pose(Rt, -(Rt @ t[..., None])[..., 0])


def transform_points(T: Array, points: Array) -> Array:
    """Apply ``T[..., 4, 4]`` to ``points[..., N, 3]``: ``p' = R p + t``."""
    _check_last(T, (4, 4), "T")
    _check_last(points, (3,), "points")
    R = T[..., :3, :3]
    t = T[..., None, :3, 3]
    Rt = R.transpose(-1, -2) if _is_torch(T) else np.swapaxes(R, -1, -2)
    return points @ Rt + t


def rotation_angle(R: Array) -> Array:
    """Geodesic angle (radians) of ``R[..., 3, 3]``, robust near 0 and pi (atan2 of sin and cos)."""
    _check_last(R, (3, 3), "R")
    lib = torch if _is_torch(R) else np
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cos = (tr - 1.0) / 2.0
    w = _stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1, R)
    sin = lib.sqrt((w ** 2).sum(-1)) / 2.0 if _is_torch(R) else np.sqrt((w ** 2).sum(-1)) / 2.0
    return torch.atan2(sin, cos) if _is_torch(R) else np.arctan2(sin, cos)


def matrix_to_quaternion(R: Array) -> np.ndarray:
    """``R[..., 3, 3]`` (numpy) -> ``(qx, qy, qz, qw)`` with qw >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    _check_last(R, (3, 3), "R")
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, m in enumerate(flat):
        tr = np.trace(m)
        if tr > 0:
            s = math.sqrt(tr + 1.0) * 2
            q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
        elif m[1, 1] > m[2, 2]:
            s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
        else:
            s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
        q = np.asarray(q)
        q /= np.linalg.norm(q)
        out[i] = -q if q[3] < 0 else q
    return out.reshape(R.shape[:-2] + (4,))


def quaternion_to_matrix(q: Array) -> np.ndarray:
    """``(qx, qy, qz, qw)[..., 4]`` (numpy, normalised here) -> ``R[..., 3, 3]``."""
    q = np.asarray(q, dtype=np.float64)
    _check_last(q, (4,), "q")
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def project_points(K: Array, T_cam_radar: Array, points: Array) -> Tuple[Array, Array]:
    """Pinhole projection (paper eq. 2) of radar points into the image.

    Args:
        K: ``[..., 3, 3]`` intrinsics (or ``[..., 3, 4]`` P matrix: its left 3x3 is used; VoD's
            P2 has a zero 4th column).
        T_cam_radar: ``[..., 4, 4]`` radar-to-camera extrinsics.
        points: ``[..., N, 3]`` radar-frame points.
    Returns:
        ``uv[..., N, 2]`` pixel coordinates (x right, y down; pixel centres at integer + 0.5 in the
        ``align_corners=False`` sense) and ``depth[..., N]`` (camera z). Points with depth <= 0
        get uv computed from a clamped depth so no Inf/NaN is produced; callers mask them.
    """
    Km = K[..., :3, :3]
    pc = transform_points(T_cam_radar, points)
    depth = pc[..., 2]
    if _is_torch(pc):
        z = depth.clamp(min=1e-6).unsqueeze(-1)
    else:
        z = np.maximum(depth, 1e-6)[..., None]
    Kt = Km.transpose(-1, -2) if _is_torch(Km) else np.swapaxes(Km, -1, -2)
    uvw = (pc / z) @ Kt
    return uvw[..., :2], depth


# ----------------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------------
def as_poses(poses, name: str = "poses", allow_empty: bool = False) -> np.ndarray:
    """Validate and convert to ``float64[n, 4, 4]``.

    Raises ``ValueError`` naming ``name`` when the shape is wrong, the array is empty (unless
    ``allow_empty``), or any entry is NaN/Inf.
    """
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected an array of shape [n, 4, 4], got {arr.shape}")
    if arr.shape[0] == 0 and not allow_empty:
        raise ValueError(f"{name}: empty trajectory (0 poses)")
    bad = ~np.isfinite(arr).all(axis=(1, 2))
    if bad.any():
        idx = np.flatnonzero(bad)
        raise ValueError(f"{name}: {idx.size} pose(s) contain NaN/Inf, first at index {int(idx[0])}")
    return arr


def orthonormalize_poses(poses: np.ndarray) -> np.ndarray:
    """Copy of ``poses[..., 4, 4]`` with each rotation block projected onto SO(3) (SVD)."""
    out = np.array(poses, dtype=np.float64, copy=True)
    out[..., :3, :3] = orthonormalize(out[..., :3, :3])
    out[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    return out


# ----------------------------------------------------------------------------------------------
# relative <-> absolute
# ----------------------------------------------------------------------------------------------
def relative_to_absolute(rel, start: Optional[np.ndarray] = None, name: str = "rel") -> np.ndarray:
    """Accumulate ``rel[n-1, 4, 4]`` (``T_{k<-k+1}``) into ``P[n, 4, 4]`` with ``P_{k+1} = P_k @ rel_k``.

    Every relative rotation is orthonormalised first: a network or a ``%f`` text file gives
    slightly non-orthonormal matrices, and their products drift off SO(3). ``start`` is ``P_0``
    (identity by default). ``rel`` may be empty (a one-frame trajectory).
    """
    rel = orthonormalize_poses(as_poses(rel, name, allow_empty=True))
    P = np.empty((rel.shape[0] + 1, 4, 4))
    P[0] = np.eye(4) if start is None else as_poses(np.asarray(start)[None], "start")[0]
    for k in range(rel.shape[0]):
        P[k + 1] = P[k] @ rel[k]
    return P


def absolute_to_relative(P, name: str = "poses") -> np.ndarray:
    """``P[n, 4, 4]`` -> ``rel[n-1, 4, 4]`` with ``rel_k = inv(P_k) @ P_{k+1}`` (= ``T_{k<-k+1}``)."""
    P = orthonormalize_poses(as_poses(P, name))
    return invert_pose(P[:-1]) @ P[1:]


# SO(3) / SE(3) exponential-map helpers (numpy, one float64 vector or matrix at a time)
#
# Used by the classical baselines (constant-twist motion of the Doppler fit, rotation bounds)
# and the map refiner. Unlike the functions above they take no batch dimension and no torch
# tensors: they are called per frame on small float64 arrays.
# ----------------------------------------------------------------------------------------------
def so3_hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric ``[w]_x[3, 3]`` of ``w[3]``: ``so3_hat(w) @ p == np.cross(w, p)``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``phi[3]`` (rad), Rodrigues."""
    th = float(np.linalg.norm(phi))
    K = so3_hat(phi)
    if th < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th ** 2 * K @ K


def rotation_vectors(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis x angle, radians) ``[..., 3]`` of ``R[..., 3, 3]`` (numpy; angles below
    pi): :func:`so3_log` over a batch, accurate near 0 (the angle from :func:`rotation_angle`)."""
    w = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    th = rotation_angle(R)
    s = np.linalg.norm(w, axis=-1)
    scale = np.where(s > 1e-12, th / np.maximum(s, 1e-12), 1.0)
    return w * scale[..., None]


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector ``phi[3]`` (rad) of ``R[3, 3]`` (angle < pi; inaccurate close to pi,
    where ``sin`` of the angle vanishes)."""
    c = max(min(0.5 * (np.trace(R) - 1.0), 1.0), -1.0)
    th = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) * 0.5
    if th < 1e-9:
        return w
    return w * th / math.sin(th)


def so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    """``V(phi)`` with ``t = V(phi) @ (v * dt)`` for a constant body twist (SE(3) exponential)."""
    th = float(np.linalg.norm(phi))
    K = so3_hat(phi)
    if th < 1e-6:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return np.eye(3) + (1 - math.cos(th)) / th ** 2 * K + (th - math.sin(th)) / th ** 3 * K @ K


def constant_twist_pose(R: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
    """``T_{k<-k+1}`` of a constant body twist with rotation ``R`` over the interval and body velocity
    ``v[3]`` (m/s, sensor frame): ``t = V(log R) v dt``."""
    return make_pose(R, so3_left_jacobian(so3_log(R)) @ (np.asarray(v, np.float64) * dt))
