"""The View-of-Delft layout (real or synthetic) as a frame source for ``fourdrvo eval`` /
``fourdrvo baselines``: one :class:`fourdrvo.evaluate.SequenceData` per clip.

Points are filtered exactly like the frame-pair dataset (camera field of view and ``|z| <= 3 m``)
but not resampled: the evaluator sees every return. Images are loaded lazily, one at a time, so a
long clip does not hold hundreds of full-resolution frames in memory.
"""
from __future__ import annotations

from typing import Iterator, List, Optional, Sequence

import numpy as np

from fourdrvo.data.pairs import FEATURE_COLUMNS
from fourdrvo.data.vod import VOD_IMAGE_SIZE, VodReader, fov_mask, paper_name


class _LazyImages(Sequence):
    """``images[k]`` reads frame k's JPEG on access (uint8 ``[H, W, 3]`` RGB)."""

    def __init__(self, reader: VodReader, frame_ids: List[int]):
        self._reader = reader
        self._ids = frame_ids

    def __len__(self) -> int:
        return len(self._ids)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        return self._reader.image(self._ids[k])


def sequence_data(reader: VodReader, clip: str, images: bool = True, z_max: Optional[float] = 3.0,
                  max_frames: Optional[int] = None):
    """One clip as ``SequenceData`` (named by its paper name, e.g. "03", when it has one)."""
    from fourdrvo.evaluate import SequenceData

    ids = reader.frame_ids(clip)
    if max_frames is not None:
        ids = ids[:max_frames]
    have_images = images and reader.image_dir is not None
    size = reader.image_size(ids[0]) if reader.image_dir is not None else VOD_IMAGE_SIZE
    frames = []
    for fid in ids:
        raw = reader.radar(fid)
        keep = fov_mask(raw, reader.calib(fid), size, z_max)
        frames.append(raw[keep][:, FEATURE_COLUMNS].astype(np.float64))
    rel = reader.relative_poses(clip)[: len(ids) - 1]
    calib = reader.calib(ids[0])
    return SequenceData(
        name=paper_name(clip) or clip, frames=frames, gt_rel=rel,
        images=_LazyImages(reader, ids) if have_images else None,
        K=calib.K, T_cam_radar=calib.T_cam_radar,
        meta={"clip": clip, "frame_ids": [int(ids[0]), int(ids[-1])], "root": reader.root})


def open_vod_source(path: str, sequences: Optional[List[str]] = None, split: str = "test",
                    images: bool = True) -> Iterator:
    """Frame-source factory registered as ``vod`` in ``fourdrvo.evaluate.FRAME_SOURCES``.

    ``sequences`` are clip names (``delft_4``) or paper names (``03``); without them, the clips of
    ``split`` that are on disk (all clips when the dataset defines no split for them).
    """
    reader = VodReader(path)
    if sequences:
        from fourdrvo.data.vod import clip_name

        on_disk = set(reader.sequences())
        # A clip on disk by its own name (synthetic sets: synth_000) first, then the paper's names.
        clips = [s if s in on_disk else clip_name(s) for s in sequences]
    else:
        clips = reader.sequences(split) or reader.sequences()
    for clip in clips:
        yield sequence_data(reader, clip, images=images)
