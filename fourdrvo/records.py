"""The records that pass between the layers: sequences, predictions, the predictor protocol and the
training batch. Plain data (numpy and typing only, torch only for annotations), imported by every
layer above ``geometry`` / ``io``; nothing here reads files or runs a network.

* :class:`SequenceData` is what a frame source yields (``fourdrvo.data.sources``) and what the
  evaluator (``fourdrvo.eval.pipeline``) and every predictor read.
* :class:`PairPrediction` / :class:`PairPredictor`: what a predictor (the model in
  ``fourdrvo.inference``, a baseline) returns and must implement.
* :class:`PairBatch`: the training / validation batch of ``fourdrvo.data.pairs`` and the
  network's input mapping (``FourDRVONet.forward`` reads ``pc1``, ``pc2`` and, with images,
  ``img1``, ``img2``, ``K``, ``T_cam_radar``; ``OdometryLoss`` reads ``T_gt``).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterable, Optional, Protocol, Sequence, TypedDict

import numpy as np

from fourdrvo.geometry import as_poses
from fourdrvo.io import DEFAULT_DT

if TYPE_CHECKING:
    import torch


def check_points(points, name: str, min_points: int = 1) -> np.ndarray:
    """``points[N, >=3]`` -> float64 ``[N, 3]`` xyz; ValueError naming ``name`` if malformed/NaN."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"{name}: expected an array of shape [N, >=3] (x, y, z, ...), got {arr.shape}")
    if arr.shape[0] < min_points:
        raise ValueError(f"{name}: need at least {min_points} points, got {arr.shape[0]}")
    xyz = np.ascontiguousarray(arr[:, :3])
    if not np.isfinite(xyz).all():
        raise ValueError(f"{name}: contains NaN/Inf coordinates")
    return xyz


# ----------------------------------------------------------------------------------------------
# sequences and predictions (the evaluator's plug-in points)
# ----------------------------------------------------------------------------------------------
@dataclass
class SequenceData:
    """One sequence as the evaluator sees it.

    Attributes:
        name: sequence name used in tables and file names (e.g. ``"03"`` or ``"delft_4"``).
        frames: ``n`` radar scans, each ``float[N_k, >=5] = (x, y, z, v_r, RCS)`` in the radar frame
            (m, m/s; x forward, y left, z up). Only xyz (and v_r for Doppler) are used here.
        gt_rel: ``float64[n-1, 4, 4]`` ground-truth ``T_{k<-k+1}``.
        images: optional ``n`` images ``[H, W, 3]`` uint8 (for the model and the Fig.-11 overlay).
        dt: frame interval (s) when ``timestamps`` is absent; VoD is treated as 10 Hz.
        timestamps: optional ``float64[n]`` seconds (written to the TUM files).
        K: optional ``[3, 3]`` or ``[3, 4]`` camera matrix; T_cam_radar: optional ``[4, 4]``.
        meta: free-form (e.g. ``{"clip": "delft_4"}``), copied into the results JSON.
    """
    name: str
    frames: Sequence[np.ndarray]
    gt_rel: np.ndarray
    images: Optional[Sequence[np.ndarray]] = None
    dt: float = DEFAULT_DT
    timestamps: Optional[np.ndarray] = None
    K: Optional[np.ndarray] = None
    T_cam_radar: Optional[np.ndarray] = None
    meta: dict = field(default_factory=dict)

    def validate(self) -> "SequenceData":
        """Check shapes and values; ValueError naming the field (and the sequence) otherwise."""
        tag = f"sequence {self.name!r}"
        if not re.fullmatch(r"[A-Za-z0-9_.\-]+", str(self.name)):
            raise ValueError(f"name: {self.name!r} must be a plain file-name-safe string")
        n = len(self.frames)
        if n < 2:
            raise ValueError(f"frames: {tag} has {n} frame(s); need at least 2")
        for i, f in enumerate(self.frames):
            check_points(f, f"frames[{i}] of {tag}")
        self.gt_rel = as_poses(self.gt_rel, f"gt_rel of {tag}")
        if len(self.gt_rel) != n - 1:
            raise ValueError(f"gt_rel: {tag} has {len(self.gt_rel)} relative poses for {n} frames (need {n - 1})")
        if self.images is not None and len(self.images) != n:
            raise ValueError(f"images: {tag} has {len(self.images)} images for {n} frames")
        if self.timestamps is not None:
            ts = np.asarray(self.timestamps, np.float64)
            if ts.shape != (n,) or not np.isfinite(ts).all():
                raise ValueError(f"timestamps: {tag} needs {n} finite timestamps, got shape {ts.shape}")
            self.timestamps = ts
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt: {tag} needs a positive frame interval, got {self.dt!r}")
        return self

    def intervals(self) -> np.ndarray:
        """``float64[n-1]`` frame intervals (s)."""
        if self.timestamps is not None:
            return np.diff(np.asarray(self.timestamps, np.float64))
        return np.full(len(self.frames) - 1, float(self.dt))


FrameSource = Iterable[SequenceData]


@dataclass
class PairPrediction:
    """A predictor's output for frames (k, k+1): ``T[4, 4]`` = ``T_{k<-k+1}``; optionally
    ``confidence[M]`` in [0, 1] for ``points[M, 3]`` (radar frame k xyz) for the Fig.-11 overlay."""
    T: np.ndarray
    confidence: Optional[np.ndarray] = None
    points: Optional[np.ndarray] = None


class PairPredictor(Protocol):
    """What ``fourdrvo eval`` runs over a sequence (the model or a baseline)."""
    name: str

    def reset(self) -> None: ...

    def predict(self, seq: SequenceData, k: int, init: np.ndarray) -> PairPrediction: ...


# ----------------------------------------------------------------------------------------------
# the training batch
# ----------------------------------------------------------------------------------------------
class PairBatch(TypedDict, total=False):
    """One frame pair of :class:`fourdrvo.data.pairs.RadarPairDataset`, or a batch of them.

    A sample holds the shapes below; :func:`fourdrvo.data.pairs.collate_pairs` stacks the tensors
    into ``[B, ...]`` and turns the other fields into lists of length B.

    =================  =====================  ========================================================
    key                dtype / shape          meaning
    =================  =====================  ========================================================
    ``pc1``, ``pc2``   float32 [N, 5]         (x, y, z, v_r, RCS) of frame k / k+1, radar frame
                                              (x fwd, y left, z up); v_r = VoD column 4 (never the
                                              ego-compensated column 5)
    ``img1``, ``img2`` float32 [3, H, W]      RGB in [0, 1], resized to the model's ``image_size``
                                              (only with ``image=True``); uint8 [3, H, W] in 0..255
                                              with ``image_uint8=True`` (4x less to copy to the GPU,
                                              where ``images_to_float`` converts them)
    ``K``              float32 [3, 3]         intrinsics of the resized image
    ``T_cam_radar``    float32 [4, 4]         radar -> camera for ``pc1`` (project with ``K``)
    ``T_cam_radar2``   float32 [4, 4]         radar -> camera for ``pc2``: equals ``T_cam_radar``
                                              unless training augmentation moved ``pc2``, in which
                                              case it is ``T_cam_radar @ inv(T_aug)``, so ``pc2``
                                              still projects onto ``img2`` where it should
    ``T_gt``           float32 [4, 4]         ``T_{k<-k+1}``: maps ``pc2`` points into frame k
    ``euler_gt``       float32 [3]            (rx, ry, rz) of ``T_gt``, R = Rz Ry Rx (fourdrvo.geometry)
    ``t_gt``           float32 [3]            translation of ``T_gt``
    ``n1``, ``n2``     int64 []               points after the FOV / |z| filter, before sampling
    ``sequence``       str                    clip name; ``frame1``, ``frame2``: int frame ids;
                                              ``index``: int sample index
    =================  =====================  ========================================================

    The inference path (``fourdrvo.inference.Predictor``) builds the network-input subset of the
    same keys (``pc1``, ``pc2``, ``img1``, ``img2``, ``K``, ``T_cam_radar``) with the same
    preprocessing (``fourdrvo.data.preprocess``).
    """
    pc1: "torch.Tensor"
    pc2: "torch.Tensor"
    img1: "torch.Tensor"
    img2: "torch.Tensor"
    K: "torch.Tensor"
    T_cam_radar: "torch.Tensor"
    T_cam_radar2: "torch.Tensor"
    T_gt: "torch.Tensor"
    euler_gt: "torch.Tensor"
    t_gt: "torch.Tensor"
    n1: "torch.Tensor"
    n2: "torch.Tensor"
    sequence: str
    frame1: int
    frame2: int
    index: int


#: The keys of a :class:`PairBatch` that the network reads (the rest is ground truth and labels).
NETWORK_INPUT_KEYS = ("pc1", "pc2", "img1", "img2", "K", "T_cam_radar")
