"""The one preprocessing of a frame for the network, shared by training and inference.

Training (:class:`fourdrvo.data.pairs.RadarPairDataset`), the evaluation frame source
(:func:`fourdrvo.data.sources.open_vod_source`) and the predictor
(:class:`fourdrvo.inference.Predictor`) all call these functions, so the network sees at inference
exactly the kind of input it was trained on:

* :func:`fov_mask` / :func:`radar_features`: CMFlow's field-of-view filter (points projecting
  inside the original image, depth > 0, ``|z| <= z_max``) and the VoD columns in the network's
  order ``(x, y, z, v_r, RCS)``;
* :func:`sample_points`: N points from M, in the order of the scan (a random choice without
  replacement when ``M >= N``, all points followed by random duplicates when fewer), drawn from a
  given numpy Generator;
* :func:`time_reversed`: the points of a frame with v_r negated (a pair played backwards: the
  ``aug_reverse`` augmentation and the bidirectional predictor);
* :func:`image_tensor`: the image resized to the network's size with ``cv2.INTER_AREA`` (the
  bundled weights were trained on it) as a ``[3, H, W]`` tensor, and :func:`scale_intrinsics`, K
  scaled with it (continuous pixel coordinates scale exactly with the image).
"""
from __future__ import annotations

from typing import Optional, Tuple

import cv2
import numpy as np
import torch

from fourdrvo.data.vod import Calibration

FEATURE_COLUMNS = (0, 1, 2, 4, 3)      # VoD columns -> (x, y, z, v_r, RCS)
FEATURE_NAMES = ("x", "y", "z", "v_r", "rcs")
NUM_FEATURES = len(FEATURE_COLUMNS)
V_R = FEATURE_NAMES.index("v_r")


def fov_mask(points: np.ndarray, calib: Calibration, image_size: Tuple[int, int],
             z_max: Optional[float] = 3.0) -> np.ndarray:
    """bool ``[N]``: radar points that project inside the image (``0 < u < W``, ``0 < v < H``,
    depth > 0, with ``uv = P2 T_cam_radar p``) and, unless ``z_max`` is None, ``|z| <= z_max``
    (radar frame). This is CMFlow's filter (plus the depth check of the VoD devkit).

    Args:
        points: ``[N, >=3]`` radar-frame points.
        image_size: ``(width, height)`` of the image P2 refers to.
    """
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    h = np.concatenate([xyz, np.ones((len(xyz), 1))], axis=1)
    uvw = (calib.P2 @ (calib.T_cam_radar @ h.T)).T
    depth = uvw[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = uvw[:, 0] / depth
        v = uvw[:, 1] / depth
    W, H = image_size
    keep = (depth > 0) & (u > 0) & (u < W) & (v > 0) & (v < H)
    if z_max is not None:
        keep &= np.abs(xyz[:, 2]) <= z_max
    return keep


def radar_features(raw: np.ndarray, calib: Calibration, image_size: Tuple[int, int],
                   z_max: Optional[float] = 3.0) -> np.ndarray:
    """float32 ``[M, 5]`` = (x, y, z, v_r, RCS) of the points of a raw VoD scan ``raw[N, 7]`` that
    pass :func:`fov_mask` (``image_size`` = (width, height) of the original image). ``M`` may be 0."""
    keep = fov_mask(raw, calib, image_size, z_max)
    return np.asarray(raw)[keep][:, FEATURE_COLUMNS].astype(np.float32)


def sample_points(pts: np.ndarray, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """``num_points`` rows of ``pts[M >= 1, C]`` in the order of the scan: a random choice without
    replacement when ``M >= num_points``, else all rows followed by random duplicates.

    This is the choice the predictor always made; the dataset used to shuffle the points. Keeping
    the scan order kept the bundled model's accuracy on the demo clip, which the shuffled order
    lowered (the network's farthest-point sampling depends on the point order).
    """
    n = len(pts)
    if n < 1:
        raise ValueError("points: no point to sample from (M = 0)")
    if n >= num_points:
        idx = np.sort(rng.choice(n, num_points, replace=False))
    else:
        idx = np.concatenate([np.arange(n), rng.choice(n, num_points - n, replace=True)])
    return pts[idx]


def time_reversed(points):
    """A copy of network points ``[..., M, 5]`` (numpy or torch) with v_r negated: with time
    reversed every velocity is, the sensor's and the traffic's, so frame k+1's points under it are
    what a car driving backwards from k+1 to k would measure."""
    out = points.clone() if isinstance(points, torch.Tensor) else np.array(points, copy=True)
    out[..., V_R] = -out[..., V_R]
    return out


def resize_image(img: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    """``img[H0, W0, 3]`` (uint8 or float32) resized to ``size = (width, height)`` with
    ``cv2.INTER_AREA`` (unchanged when it already has that size)."""
    if (img.shape[1], img.shape[0]) == tuple(size):
        return img
    return cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)


def image_tensor(img, size: Tuple[int, int], uint8: bool = False) -> torch.Tensor:
    """The network image ``[3, H, W]`` for ``size = (width, height)``.

    ``img``: ``[H0, W0, 3]`` uint8 (0..255) or float in [0, 1], or ``[3, H0, W0]`` float in [0, 1]
    (a ``np.ndarray`` or a tensor). A uint8 image is resized as uint8 and divided by 255 after
    (or returned as uint8 with ``uint8=True``, for a conversion on the GPU by
    ``fourdrvo.data.pairs.images_to_float``); a float image is resized as float32 and clamped
    to [0, 1].
    """
    a = img.detach().cpu().numpy() if isinstance(img, torch.Tensor) else np.asarray(img)
    if a.ndim != 3 or 3 not in (a.shape[0], a.shape[-1]):
        raise ValueError(f"image: expected [H, W, 3] or [3, H, W], got {tuple(a.shape)}")
    if not (a.shape[-1] == 3 and a.shape[0] != 3):   # [3, H, W] (a [3, W, 3] image reads as CHW)
        a = a.transpose(1, 2, 0)
    if a.dtype != np.uint8:
        a = a.astype(np.float32, copy=False)
    chw = torch.from_numpy(np.ascontiguousarray(resize_image(np.ascontiguousarray(a), size).transpose(2, 0, 1)))
    if chw.dtype == torch.uint8:
        return chw if uint8 else chw.float().div_(255.0)
    if uint8:
        raise ValueError("image: uint8=True needs a uint8 image")
    return chw.clamp_(0, 1)


def scale_intrinsics(K, from_size: Tuple[int, int], to_size: Tuple[int, int]) -> torch.Tensor:
    """float32 ``[3, 3]``: the intrinsics ``K`` (``[3, 3]`` or the ``[3, 4]`` P) of an image of
    ``from_size = (width, height)``, for the image resized to ``to_size``."""
    Km = np.array(np.asarray(K, dtype=np.float64)[:3, :3], dtype=np.float64, copy=True)
    Km[0] *= to_size[0] / from_size[0]
    Km[1] *= to_size[1] / from_size[1]
    return torch.from_numpy(Km.astype(np.float32))
