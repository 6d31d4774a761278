"""Trajectory conversion and file I/O (KITTI and TUM formats), pure numpy.

Conventions (see :mod:`fourdrvo.geometry`):

* A trajectory of ``n`` frames is an array ``P[n, 4, 4]`` of absolute poses ``T_0_k`` (frame ``k``
  into the frame of the first scan), float64; ``P[0]`` is usually the identity.
* Relative odometry poses are ``T_{k<-k+1}`` stacked as ``rel[n-1, 4, 4]``; accumulation is
  ``P_{k+1} = P_k @ T_{k<-k+1}``.
* KITTI files: one pose per line, the top 3x4 block row-major (12 numbers), no timestamps.
* TUM files: ``timestamp tx ty tz qx qy qz qw`` per line (seconds; quaternion in the TUM order),
  ``#`` lines are comments.

Writers print every float with ``%.17g`` (round-trips float64 exactly) and timestamps with
``%.9f``; they write to a temporary file in the target directory and ``os.replace`` it, so a crash
never leaves a truncated trajectory behind.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Optional, Tuple, Union

import numpy as np

from fourdrvo.geometry import invert_pose, matrix_to_quaternion, orthonormalize, quaternion_to_matrix

PathLike = Union[str, os.PathLike]

DEFAULT_DT = 0.1  # s; VoD consecutive frames are treated as 10 Hz (notes section 8)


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


# ----------------------------------------------------------------------------------------------
# atomic text output
# ----------------------------------------------------------------------------------------------
def atomic_write_text(path: PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (temp file in the same directory + ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _fmt(x: float) -> str:
    # %.17g round-trips any float64; "-0" is normalised so files diff cleanly.
    s = "%.17g" % x
    return "0" if s == "-0" else s


# ----------------------------------------------------------------------------------------------
# KITTI
# ----------------------------------------------------------------------------------------------
def format_kitti(P) -> str:
    """``P[n, 4, 4]`` -> KITTI text (12 numbers per line, row-major 3x4)."""
    P = as_poses(P, "poses")
    lines = [" ".join(_fmt(v) for v in T[:3, :4].reshape(-1)) for T in P]
    return "\n".join(lines) + "\n"


def write_kitti(path: PathLike, P) -> Path:
    """Write ``P[n, 4, 4]`` as a KITTI pose file (atomically)."""
    return atomic_write_text(path, format_kitti(P))


def read_kitti(path: PathLike) -> np.ndarray:
    """Read a KITTI pose file -> ``float64[n, 4, 4]``; blank lines are ignored.

    Raises ``ValueError`` naming the file and line for a line without exactly 12 numbers, and for
    NaN/Inf values or an empty file.
    """
    path = Path(path)
    rows = []
    with open(path, "r", encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) != 12:
                raise ValueError(f"{path}:{lineno}: expected 12 numbers (KITTI 3x4 pose), got {len(fields)}")
            try:
                rows.append([float(v) for v in fields])
            except ValueError as exc:
                raise ValueError(f"{path}:{lineno}: not a number ({exc})") from None
    if not rows:
        raise ValueError(f"{path}: empty trajectory file")
    P = np.tile(np.eye(4), (len(rows), 1, 1))
    P[:, :3, :4] = np.asarray(rows).reshape(-1, 3, 4)
    return as_poses(P, str(path))


# ----------------------------------------------------------------------------------------------
# TUM
# ----------------------------------------------------------------------------------------------
def default_timestamps(n: int, dt: float = DEFAULT_DT) -> np.ndarray:
    """``k * dt`` for ``k = 0..n-1`` (seconds)."""
    return np.arange(n, dtype=np.float64) * dt


def format_tum(P, timestamps=None, dt: float = DEFAULT_DT) -> str:
    """``P[n, 4, 4]`` (+ ``timestamps[n]`` s, default ``k*dt``) -> TUM text.

    The rotation is orthonormalised before conversion (a quaternion cannot carry scale/shear).
    """
    P = as_poses(P, "poses")
    ts = default_timestamps(len(P), dt) if timestamps is None else np.asarray(timestamps, np.float64)
    if ts.shape != (len(P),):
        raise ValueError(f"timestamps: expected shape ({len(P)},), got {ts.shape}")
    if not np.isfinite(ts).all():
        raise ValueError("timestamps: contain NaN/Inf")
    q = matrix_to_quaternion(orthonormalize(P[:, :3, :3]))
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, T, qi in zip(ts, P, q):
        vals = [*T[:3, 3], *qi]
        lines.append("%.9f " % t + " ".join(_fmt(v) for v in vals))
    return "\n".join(lines) + "\n"


def write_tum(path: PathLike, P, timestamps=None, dt: float = DEFAULT_DT) -> Path:
    """Write ``P[n, 4, 4]`` as a TUM trajectory file (atomically)."""
    return atomic_write_text(path, format_tum(P, timestamps, dt))


def read_tum(path: PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """Read a TUM file -> ``(timestamps float64[n] s, P float64[n, 4, 4])``.

    Lines starting with ``#`` and blank lines are skipped; other lines need exactly 8 fields.
    """
    path = Path(path)
    rows = []
    with open(path, "r", encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            fields = s.replace(",", " ").split()
            if len(fields) != 8:
                raise ValueError(f"{path}:{lineno}: expected 8 fields (TUM: t tx ty tz qx qy qz qw), "
                                 f"got {len(fields)}")
            try:
                rows.append([float(v) for v in fields])
            except ValueError as exc:
                raise ValueError(f"{path}:{lineno}: not a number ({exc})") from None
    if not rows:
        raise ValueError(f"{path}: empty trajectory file")
    arr = np.asarray(rows)
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"{path}: NaN/Inf in pose {bad}")
    P = np.tile(np.eye(4), (len(rows), 1, 1))
    P[:, :3, :3] = quaternion_to_matrix(arr[:, 4:8])
    P[:, :3, 3] = arr[:, 1:4]
    return arr[:, 0].copy(), P


def read_trajectory(path: PathLike, fmt: str = "auto") -> np.ndarray:
    """Read a KITTI or TUM file -> ``P[n, 4, 4]``; ``fmt='auto'`` decides by the field count."""
    if fmt not in ("auto", "kitti", "tum"):
        raise ValueError(f"fmt: expected 'auto', 'kitti' or 'tum', got {fmt!r}")
    if fmt == "auto":
        fmt = sniff_format(path)
    return read_kitti(path) if fmt == "kitti" else read_tum(path)[1]


def sniff_format(path: PathLike) -> str:
    """'kitti' (12 fields) or 'tum' (8 fields), from the first non-comment line of ``path``."""
    with open(path, "r", encoding="utf-8") as f:
        for line in f:
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            n = len(s.replace(",", " ").split())
            if n == 12:
                return "kitti"
            if n == 8:
                return "tum"
            raise ValueError(f"{path}: cannot tell the format: first pose line has {n} fields (12=KITTI, 8=TUM)")
    raise ValueError(f"{path}: empty trajectory file")
