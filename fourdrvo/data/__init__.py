"""Data layer: the View-of-Delft reader (:mod:`.vod`), a synthetic VoD-format generator
(:mod:`.synthetic`) and the frame-pair dataset for training and evaluation (:mod:`.pairs`).

The reader is imported eagerly (numpy only); ``pairs`` (torch) and ``synthetic`` (opencv) are
imported on first use of their names.
"""
from fourdrvo.data.vod import (CMFLOW_CLIPS, CMFLOW_SPLIT, PAPER_SEQUENCE_NAMES, Calibration, VodFormatError,
                               VodFrame, VodReader, clip_name, display_name, fov_mask, paper_name)

__all__ = ["CMFLOW_CLIPS", "CMFLOW_SPLIT", "PAPER_SEQUENCE_NAMES", "Calibration", "VodFormatError", "VodFrame",
           "VodReader", "clip_name", "display_name", "fov_mask", "paper_name", "RadarPairDataset",
           "collate_pairs", "generate_dataset"]


def __getattr__(name):
    if name in ("RadarPairDataset", "collate_pairs"):
        from fourdrvo.data import pairs
        return getattr(pairs, name)
    if name == "generate_dataset":
        from fourdrvo.data.synthetic import generate_dataset
        return generate_dataset
    raise AttributeError(name)
