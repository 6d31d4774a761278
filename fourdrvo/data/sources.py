"""Frame sources: where the evaluator's :class:`fourdrvo.records.SequenceData` come from.

Readers are registered by kind in :data:`FRAME_SOURCES` as ``"module:callable"``; the callable is
called as ``factory(path: str, sequences: Optional[List[str]]) -> Iterable[SequenceData]`` and
``open_frame_source("kind:path")`` resolves it (a bare folder: its kind is detected,
:func:`detect_format`). Built in:

* ``npz``: :class:`NpzClipSource`, one ``<sequence>.npz`` per sequence (:func:`write_npz_clip`);
* ``vod``: :func:`open_vod_source`, the View-of-Delft layout (real or synthetic), one sequence per
  clip. Points are filtered exactly like the frame-pair dataset (``fourdrvo.data.preprocess``:
  camera field of view and ``|z| <= 3 m``) but not resampled: the evaluator sees every return.
  Images are loaded lazily, one at a time, so a long clip does not hold hundreds of
  full-resolution frames in memory.
"""
from __future__ import annotations

import importlib
import os
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from fourdrvo.data.preprocess import radar_features
from fourdrvo.data.vod import VOD_IMAGE_SIZE, VodReader, clip_name, paper_name
from fourdrvo.io import atomic_write
from fourdrvo.records import FrameSource, SequenceData

PathLike = Union[str, os.PathLike]


# ----------------------------------------------------------------------------------------------
# one .npz per sequence
# ----------------------------------------------------------------------------------------------
def write_npz_clip(path: PathLike, seq: SequenceData) -> Path:
    """Store ``seq`` (without images) as ``<path>``: arrays ``points`` [sum N_k, C] (frames stacked),
    ``counts`` [n], ``gt_rel`` [n-1, 4, 4], ``dt`` [], optional ``timestamps`` [n]. Atomic."""
    seq.validate()
    C = min(np.asarray(f).shape[1] for f in seq.frames)
    arrays = {"points": np.concatenate([np.asarray(f, np.float64)[:, :C] for f in seq.frames]),
              "counts": np.array([len(f) for f in seq.frames], np.int64),
              "gt_rel": seq.gt_rel, "dt": np.float64(seq.dt)}
    if seq.timestamps is not None:
        arrays["timestamps"] = np.asarray(seq.timestamps, np.float64)
    return atomic_write(path, lambda tmp: np.savez(tmp, **arrays))


class NpzClipSource:
    """Frame source over ``<dir>/<sequence>.npz`` files written by :func:`write_npz_clip`."""

    def __init__(self, path: PathLike, sequences: Optional[Sequence[str]] = None):
        self.root = Path(path)
        if not self.root.is_dir():
            raise ValueError(f"path: {self.root} is not a directory of <sequence>.npz clips")
        files = sorted(self.root.glob("*.npz"))
        if sequences:
            want = list(sequences)
            have = {f.stem: f for f in files}
            missing = [s for s in want if s not in have]
            if missing:
                raise ValueError(f"sequences: {missing} not found in {self.root} (have {sorted(have)})")
            files = [have[s] for s in want]
        if not files:
            raise ValueError(f"path: no .npz clips in {self.root}")
        self.files = files

    def __len__(self) -> int:
        return len(self.files)

    def __iter__(self) -> Iterator[SequenceData]:
        for f in self.files:
            with np.load(f, allow_pickle=False) as z:
                counts = z["counts"]
                splits = np.cumsum(counts)[:-1]
                frames = np.split(z["points"], splits)
                yield SequenceData(f.stem, frames, z["gt_rel"], dt=float(z["dt"]),
                                   timestamps=z["timestamps"] if "timestamps" in z else None).validate()

# ----------------------------------------------------------------------------------------------
# the View-of-Delft layout
# ----------------------------------------------------------------------------------------------
class _LazyImages(Sequence):
    """``images[k]`` reads frame k's JPEG on access (uint8 ``[H, W, 3]`` RGB)."""

    def __init__(self, reader: VodReader, frame_ids: List[int], size: Tuple[int, int]):
        self._reader = reader
        self._ids = frame_ids
        self._size = tuple(size)  # (width, height) of the clip's first image: every frame must have it

    def __len__(self) -> int:
        return len(self._ids)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        img = self._reader.image(self._ids[k])
        if (img.shape[1], img.shape[0]) != self._size:
            # the intrinsics of the clip belong to one image size (training refuses this too)
            raise ValueError(f"{self._reader.image_path(self._ids[k])}: image is {img.shape[1]}x{img.shape[0]}, "
                             f"but other frames of its clip are {self._size[0]}x{self._size[1]}")
        return img


def sequence_data(reader: VodReader, clip: str, images: bool = True, z_max: Optional[float] = 3.0,
                  max_frames: Optional[int] = None) -> SequenceData:
    """One clip as ``SequenceData`` (named by its paper name, e.g. "03", when it has one)."""
    ids = reader.frame_ids(clip)
    if max_frames is not None:
        ids = ids[:max_frames]
    have_images = images and reader.image_dir is not None
    size = reader.image_size(ids[0]) if reader.image_dir is not None else VOD_IMAGE_SIZE
    frames = []
    for fid in ids:
        frames.append(radar_features(reader.radar(fid), reader.calib(fid), size, z_max).astype(np.float64))
    rel = reader.relative_poses(clip)[: len(ids) - 1]
    calib = reader.calib(ids[0])
    return SequenceData(
        name=paper_name(clip) or clip, frames=frames, gt_rel=rel,
        images=_LazyImages(reader, ids, size) if have_images else None,
        K=calib.K, T_cam_radar=calib.T_img_radar,
        meta={"clip": clip, "frame_ids": [int(ids[0]), int(ids[-1])], "root": reader.root,
              **({"rig": rig} if (rig := reader.rig(clip)) is not None else {})})


def open_vod_source(path: str, sequences: Optional[List[str]] = None, split: str = "test",
                    images: bool = True) -> Iterator[SequenceData]:
    """Frame-source factory registered as ``vod`` in :data:`FRAME_SOURCES`.

    ``sequences`` are clip names (``delft_4``) or paper names (``03``); without them, the clips of
    ``split`` that are on disk (all clips when the dataset defines no split for them).
    """
    reader = VodReader(path)
    if sequences:
        on_disk = set(reader.sequences())
        # A clip on disk by its own name (synthetic sets: synth_000) first, then the paper's names.
        clips = [s if s in on_disk else clip_name(s) for s in sequences]
    else:
        clips = reader.sequences(split) or reader.sequences()
    for clip in clips:
        yield sequence_data(reader, clip, images=images)

# ----------------------------------------------------------------------------------------------
# the registry
# ----------------------------------------------------------------------------------------------
FRAME_SOURCES: Dict[str, str] = {
    "npz": "fourdrvo.data.sources:NpzClipSource",
    "vod": "fourdrvo.data.sources:open_vod_source",  # real View-of-Delft or a synthetic set
}


def resolve_callable(spec: str, what: str) -> Callable:
    """The callable named by ``"module:callable"``; ValueError naming ``what`` when it cannot be loaded."""
    mod, _, attr = spec.partition(":")
    if not attr:
        raise ValueError(f"{what}: expected 'module:callable', got {spec!r}")
    try:
        return getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"{what}: cannot load {spec!r}: {exc}") from exc


def detect_format(path: PathLike) -> str:
    """The frame-source kind of a bare folder: ``vod`` for the View-of-Delft layout (``radar/``
    next to ``clips/`` or ``lidar/``: real VoD and ``fourdrvo synth`` output), ``npz`` for a folder
    of ``<sequence>.npz`` clips. ValueError naming the folder otherwise."""
    root = Path(path)
    if not root.exists():
        raise ValueError(f"data: {root} does not exist")
    if not root.is_dir():
        raise ValueError(f"data: {root} is not a folder")
    if (root / "radar").is_dir() and ((root / "clips").is_dir() or (root / "lidar").is_dir()):
        return "vod"
    if any(root.glob("*.npz")):
        return "npz"
    raise ValueError(f"data: {root} is neither a View-of-Delft folder (radar/ with clips/ or lidar/) "
                     f"nor a folder of <sequence>.npz clips; or give KIND:PATH, KIND one of {sorted(FRAME_SOURCES)}")


def parse_data_spec(spec: str) -> Tuple[str, str]:
    """``--data`` -> ``(kind, path)``: ``KIND:PATH`` with a registered kind, or a bare folder whose
    kind :func:`detect_format` finds. A path that exists is a bare folder even with a colon in it."""
    if not spec:
        raise ValueError("data: empty; give a folder or KIND:PATH")
    kind, sep, path = spec.partition(":")
    if sep and kind in FRAME_SOURCES and not os.path.exists(spec):
        if not path:
            raise ValueError(f"data: {spec!r} names no path after {kind}:")
        return kind, path
    if sep and not os.path.exists(spec):
        raise ValueError(f"data: unknown frame-source kind {kind!r}; registered: {sorted(FRAME_SOURCES)} "
                         f"(or give a bare folder)")
    return detect_format(spec), spec


def open_frame_source(spec: str, sequences: Optional[Sequence[str]] = None) -> FrameSource:
    """The frame source of ``--data`` (:func:`parse_data_spec`: ``KIND:PATH`` or a bare folder)."""
    kind, path = parse_data_spec(spec)
    return resolve_callable(FRAME_SOURCES[kind], "data")(path, list(sequences) if sequences else None)
