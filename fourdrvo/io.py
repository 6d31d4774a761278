"""File output and trajectory files: the one atomic-write helper, KITTI and TUM readers/writers.

* :func:`atomic_write` is the only place that writes a file in place of another: the content goes
  to a temporary file in the target directory, is fsync'ed, and ``os.replace`` moves it over the
  target, so a crash leaves either the old file or the complete new one, never a truncated file.
  Every writer of the package (trajectories, tables, plots, npz clips, checkpoints, training
  state, JSON pointers) goes through it; it fsyncs the directory after the rename and names the
  path in an OSError. :func:`write_file` writes a file of a folder being built whole (a generated
  dataset); :func:`read_json` reads JSON naming the file in every error.
* :func:`fault_point`: named steps of a write protocol where tests inject a kill or an error
  (``FOURDRVO_FAULT=kill:<step>`` / ``raise:<step>``); :func:`remove_temp_files` deletes what a
  killed writer left.
* KITTI files: one pose per line, the top 3x4 block row-major (12 numbers), no timestamps.
* TUM files: ``timestamp tx ty tz qx qy qz qw`` per line (seconds; quaternion in the TUM order),
  ``#`` lines are comments.

Writers print every float with ``%.17g`` (round-trips float64 exactly) and timestamps with
``%.9f``. Pose conventions are those of :mod:`fourdrvo.geometry`. Pure numpy.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, List, Tuple, Union

import numpy as np

from fourdrvo.geometry import as_poses, matrix_to_quaternion, orthonormalize, quaternion_to_matrix

PathLike = Union[str, os.PathLike]

DEFAULT_DT = 0.1  # s; VoD consecutive frames are treated as 10 Hz (notes section 8)


# ----------------------------------------------------------------------------------------------
# atomic writes
# ----------------------------------------------------------------------------------------------
TEMP_PREFIX = ".tmp-"  # every temporary file of atomic_write starts with it (resume deletes them)

FAULT_ENV = "FOURDRVO_FAULT"
FAULT_EXIT = 86  # exit status of a process killed by an injected fault


class InjectedFault(RuntimeError):
    """Raised by :func:`fault_point` for ``FOURDRVO_FAULT=raise:<step>``."""


def fault_point(step: str) -> None:
    """A named step of a write protocol where a test can inject a crash.

    ``FOURDRVO_FAULT=kill:<step>`` ends the process at once (``os._exit``, no cleanup, no flush:
    what a SIGKILL or a power cut leaves); ``FOURDRVO_FAULT=raise:<step>`` raises
    :class:`InjectedFault`. Unset (always, outside tests) it does nothing."""
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    action, _, name = spec.partition(":")
    if name != step:
        return
    if action == "kill":
        os._exit(FAULT_EXIT)
    if action == "raise":
        raise InjectedFault(f"injected fault at {step}")
    raise ValueError(f"{FAULT_ENV}: expected kill:<step> or raise:<step>, got {spec!r}")


def fsync_dir(path: PathLike) -> None:
    """fsync the directory ``path``, so the names created or replaced in it survive a power cut."""
    fd = os.open(os.fspath(path), os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _named(exc: OSError, path: Path) -> OSError:
    """``exc`` with ``path`` as its file name (ENOSPC raised by a write names no file)."""
    if exc.filename:
        return exc
    return type(exc)(exc.errno, exc.strerror or str(exc), str(path))


def atomic_write(path: PathLike, write: Callable[[str], Any]) -> Path:
    """Create or replace ``path`` atomically: ``write(tmp)`` fills a temporary file
    ``.tmp-<name>.<random><suffix>`` in the same directory (it ends with ``path``'s suffix, for
    writers that append or check one, such as ``np.savez``), which is fsync'ed and moved over
    ``path`` with ``os.replace``; then the directory is fsync'ed, so the new name is durable
    before the caller goes on (a pointer written after this file never points at a lost one).
    The temporary file is removed when ``write`` raises. An OSError (ENOSPC, EROFS, EACCES)
    names ``path``. Fault steps (:func:`fault_point`): ``write:<name>`` (temporary file written,
    not yet moved) and ``replace:<name>`` (moved, directory not yet fsync'ed). Returns ``path``."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f"{TEMP_PREFIX}{path.name}.", suffix=path.suffix or ".tmp",
                                   dir=path.parent)
        os.close(fd)
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        fault_point(f"write:{path.name}")
        os.replace(tmp, path)
        tmp = None
        fault_point(f"replace:{path.name}")
        fsync_dir(path.parent)
    except OSError as e:
        raise _named(e, path) from e
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
    return path


def write_file(path: PathLike, data: Union[bytes, str]) -> Path:
    """Write ``data`` to the new file ``path`` in a folder being built whole (a generated dataset,
    made under a temporary name or from scratch, so no reader sees it half-written); an OSError
    (ENOSPC, EROFS, EACCES) names ``path``."""
    path = Path(path)
    try:
        with open(path, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
    except OSError as e:
        raise _named(e, path) from e
    return path


def remove_temp_files(directory: PathLike) -> List[str]:
    """Delete the temporary files :func:`atomic_write` leaves in ``directory`` when its process is
    killed mid-write (``.tmp-*``, and ``*.tmp`` of older versions); returns their names."""
    removed = []
    directory = Path(directory)
    if not directory.is_dir():
        return removed
    for p in directory.iterdir():
        if p.is_file() and (p.name.startswith(TEMP_PREFIX) or p.name.endswith(".tmp")):
            p.unlink()
            removed.append(p.name)
    return sorted(removed)


def sha256_file(path: PathLike) -> str:
    """Hex SHA-256 of the file at ``path`` (read in 1 MiB chunks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_json(path: PathLike, what: str = "JSON file") -> Any:
    """The JSON value in ``path``; FileNotFoundError / ValueError naming the file (and ``what`` it
    should be) when it is missing, not UTF-8 or not valid JSON."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"{path}: {what} is not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: {what} is not valid JSON ({e})") from None


def atomic_write_text(path: PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
    return atomic_write(path, write)


def atomic_write_json(path: PathLike, obj: Any, **dump_kwargs: Any) -> Path:
    """``json.dumps(obj, **dump_kwargs)`` written to ``path`` atomically (``indent=2`` by default)."""
    dump_kwargs.setdefault("indent", 2)
    return atomic_write_text(path, json.dumps(obj, **dump_kwargs))


def _fmt(x: float) -> str:
    # %.17g round-trips any float64; "-0" is normalised so files diff cleanly.
    s = "%.17g" % x
    return "0" if s == "-0" else s


def _read_rows(path: Path, n_fields: int, what: str, comments: bool) -> np.ndarray:
    """The numeric rows of a pose file, ``float64[rows, n_fields]``; blank lines (and, with
    ``comments``, ``#`` lines) skipped; ValueError naming file and line for a wrong field count,
    a non-number or an empty file. ``comments`` also accepts commas between fields (TUM tools)."""
    rows: List[List[float]] = []
    with open(path, "r", encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            s = line.strip()
            if comments:
                if s.startswith("#"):
                    continue
                s = s.replace(",", " ")
            fields = s.split()
            if not fields:
                continue
            if len(fields) != n_fields:
                raise ValueError(f"{path}:{lineno}: expected {what}, got {len(fields)}")
            try:
                rows.append([float(v) for v in fields])
            except ValueError as exc:
                raise ValueError(f"{path}:{lineno}: not a number ({exc})") from None
    if not rows:
        raise ValueError(f"{path}: empty trajectory file")
    return np.asarray(rows)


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
    rows = _read_rows(path, 12, "12 numbers (KITTI 3x4 pose)", comments=False)
    P = np.tile(np.eye(4), (len(rows), 1, 1))
    P[:, :3, :4] = rows.reshape(-1, 3, 4)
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
    arr = _read_rows(path, 8, "8 fields (TUM: t tx ty tz qx qy qz qw)", comments=True)
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"{path}: NaN/Inf in pose {bad}")
    P = np.tile(np.eye(4), (len(arr), 1, 1))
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
