"""Where trajectory files go and how folders of them are read back (``fourdrvo eval --gt/--pred``).

Written (every run of eval / baselines / demo): ``<run>/trajectories/<seq>/<method>.kitti`` and
``<method>.tum`` (``gt`` is a method too). The file stem is the method because evo and most
trajectory tools name a trajectory after its file stem: ``evo_traj kitti <run>/trajectories/03/*.kitti``
shows "4drvo-net", "gicp", "gt" in its legend.

Read (:func:`load_trajectory_dir`), per folder given:

* a run folder or its ``trajectories/`` folder: the trajectories of one method, one per sequence
  subfolder;
* a flat folder, one file per sequence: ``<seq>.txt``, ``<seq>.kitti``, ``<seq>.tum``,
  ``<seq>.kitti.txt``, ``<seq>.tum.txt`` (the ``trajectories/<method>/`` folders of older fourdrvo
  runs), or kiss-icp's results folder (``kiss_icp_pipeline``: ``<seq>_poses_kitti.txt`` /
  ``<seq>_poses_tum.txt``, with its ground truth ``<seq>_gt_kitti.txt`` / ``<seq>_gt_tum.txt``,
  read only for ``--gt``).

The format of each file is detected from its fields (``fmt`` forces it); where a sequence has both
a KITTI and a TUM file, the one of ``fmt`` is read (``auto``: KITTI, which carries no timestamps to
disagree about).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import numpy as np

from fourdrvo.io import DEFAULT_DT, read_trajectory, write_kitti, write_tum

PathLike = Union[str, os.PathLike]

TRAJECTORIES = "trajectories"
KITTI_SUFFIX = ".kitti"
TUM_SUFFIX = ".tum"

# flat-folder suffix -> (format, role); the longest suffix that matches decides, so
# "03_poses_kitti.txt" is kiss-icp's sequence "03", not a sequence "03_poses_kitti".
_FLAT_SUFFIXES: Dict[str, Tuple[str, str]] = {
    "_poses_kitti.txt": ("kitti", "pred"),
    "_poses_tum.txt": ("tum", "pred"),
    "_gt_kitti.txt": ("kitti", "gt"),
    "_gt_tum.txt": ("tum", "gt"),
    ".kitti.txt": ("kitti", "any"),
    ".tum.txt": ("tum", "any"),
    ".kitti": ("kitti", "any"),
    ".tum": ("tum", "any"),
    ".txt": ("auto", "any"),
}


def trajectory_paths(run_dir: PathLike, method: str, seq: str) -> Tuple[Path, Path]:
    """``(<run>/trajectories/<seq>/<method>.kitti, ....tum)``."""
    d = Path(run_dir) / TRAJECTORIES / seq
    return d / f"{method}{KITTI_SUFFIX}", d / f"{method}{TUM_SUFFIX}"


def write_trajectories(run_dir: PathLike, method: str, seq: str, P: np.ndarray,
                       timestamps: Optional[np.ndarray] = None, dt: float = DEFAULT_DT) -> Tuple[Path, Path]:
    """Write the absolute poses ``P[n, 4, 4]`` of ``method`` on ``seq`` as KITTI and TUM files
    (:func:`trajectory_paths`), atomically."""
    kitti, tum = trajectory_paths(run_dir, method, seq)
    write_kitti(kitti, P)
    write_tum(tum, P, timestamps=timestamps, dt=dt)
    return kitti, tum


def run_trajectories_dir(path: PathLike) -> Optional[Path]:
    """The ``trajectories/`` folder of a run when ``path`` is a run or that folder, else None."""
    root = Path(path)
    for cand in (root / TRAJECTORIES, root):
        if cand.is_dir() and any(sub.is_dir() and any(sub.glob(f"*{KITTI_SUFFIX}")) for sub in cand.iterdir()):
            return cand
    return None


def run_methods(traj_dir: Path) -> List[str]:
    """The methods (file stems) of a run's ``trajectories/`` folder, ``gt`` excluded, sorted."""
    return sorted({f.stem for sub in traj_dir.iterdir() if sub.is_dir()
                   for f in sub.iterdir() if f.suffix in (KITTI_SUFFIX, TUM_SUFFIX)} - {"gt"})


def _pick(files: Dict[str, Path], fmt: str, what: str) -> Tuple[Path, str]:
    """One file of a sequence from its candidates ``{format: path}``."""
    if len(files) == 1:
        (f_fmt, f), = files.items()
        return f, (fmt if fmt != "auto" else f_fmt)
    if set(files) == {"kitti", "tum"}:
        key = "tum" if fmt == "tum" else "kitti"
        return files[key], key
    raise ValueError(f"{what}: two trajectory files for one sequence: {sorted(p.name for p in files.values())}")


def _read_run(traj_dir: Path, method: str, fmt: str, name: str) -> Dict[str, np.ndarray]:
    out: Dict[str, np.ndarray] = {}
    for sub in sorted(p for p in traj_dir.iterdir() if p.is_dir()):
        files = {k: sub / f"{method}{s}" for k, s in (("kitti", KITTI_SUFFIX), ("tum", TUM_SUFFIX))
                 if (sub / f"{method}{s}").is_file()}
        if files:
            f, f_fmt = _pick(files, fmt, name)
            out[sub.name] = read_trajectory(f, f_fmt)
    return out


def _read_flat(root: Path, fmt: str, name: str, role: str) -> Dict[str, np.ndarray]:
    found: Dict[str, Dict[str, Path]] = {}
    order = sorted(_FLAT_SUFFIXES, key=len, reverse=True)
    for f in sorted(root.iterdir()):
        if not f.is_file() or f.name.startswith("."):
            continue
        suf = next((s for s in order if f.name.endswith(s) and len(f.name) > len(s)), None)
        if suf is None:
            continue
        f_fmt, f_role = _FLAT_SUFFIXES[suf]
        if f_role not in ("any", role):
            continue  # kiss-icp's ground truth in a prediction folder, or its estimate in --gt
        per = found.setdefault(f.name[: -len(suf)], {})
        key = f_fmt
        if key in per:
            raise ValueError(f"{name}: two trajectory files for sequence {f.name[: -len(suf)]!r} in {root}: "
                             f"{sorted([per[key].name, f.name])}")
        per[key] = f
    out: Dict[str, np.ndarray] = {}
    for seq, files in found.items():
        if "auto" in files and len(files) > 1:
            raise ValueError(f"{name}: two trajectory files for sequence {seq!r} in {root}: "
                             f"{sorted(p.name for p in files.values())}")
        f, f_fmt = _pick(files, fmt, f"{name} ({root})")
        out[seq] = read_trajectory(f, f_fmt)
    return out


def load_trajectory_dir(path: PathLike, fmt: str = "auto", name: str = "dir",
                        method: Optional[str] = None) -> Dict[str, np.ndarray]:
    """The trajectories of one method in ``path`` -> sequence -> ``[n, 4, 4]`` (sorted by sequence).

    Args:
        path: a run folder (or its ``trajectories/``), or a flat folder of files (module docstring).
        fmt: ``auto`` | ``kitti`` | ``tum``.
        name: what the folder is, for error messages (``gt``, ``pred[NAME]``).
        method: in a run folder, the method to read (``gt`` for the ground truth); when the run
            has no such method but exactly one, that one is read. Ignored for flat folders.
    Raises ValueError naming ``name`` and the folder for a missing folder, no trajectories, two
    files of one sequence that do not say which format they are, or a method the run lacks.
    """
    root = Path(path)
    if not root.is_dir():
        raise ValueError(f"{name}: {root} is not a directory")
    if fmt not in ("auto", "kitti", "tum"):
        raise ValueError(f"--format: expected auto, kitti or tum, got {fmt!r}")
    traj_dir = run_trajectories_dir(root)
    if traj_dir is not None:
        methods = run_methods(traj_dir)
        if method != "gt" and method not in methods:
            if len(methods) != 1:
                raise ValueError(f"{name}: {root} has no method {method!r}; its methods: {', '.join(methods)} "
                                 f"(give --pred METHOD={root})")
            method = methods[0]
        out = _read_run(traj_dir, method, fmt, name)
    else:
        out = _read_flat(root, fmt, name, "gt" if method == "gt" else "pred")
    if not out:
        raise ValueError(f"{name}: no trajectory files (<seq>.txt / .kitti / .tum, kiss-icp's "
                         f"<seq>_poses_kitti.txt, or a run's trajectories/<seq>/<method>.kitti) in {root}")
    return dict(sorted(out.items()))
