"""Frame-pair dataset (consecutive frames k, k+1 of a clip) for training and evaluation.

Each sample is a :class:`fourdrvo.records.PairBatch` (the keys, shapes and meanings are documented
there, in one place); :func:`collate_pairs` stacks the tensors and passes the rest as lists.

Filtering, sampling and the image resize are :mod:`fourdrvo.data.preprocess` (the same functions
the predictor uses): keep points projecting inside the image (P2, T_cam_radar, original image
size) and ``|z| <= z_max`` (3 m); sample N in scan order (random without replacement when more
points are left, all points plus random duplicates when fewer); resize with ``cv2.INTER_AREA``. In
evaluation mode the choice is seeded by ``(seed, index)`` (same sample every epoch, in every
worker); in training mode it is drawn from torch's RNG, which DataLoader seeds differently per worker and epoch.

Training augmentation (``augment``): a small random rigid transform ``T_aug`` (yaw within
+-``aug_rot_deg[2]``, roll/pitch within +-``aug_rot_deg[0/1]``, translation within
+-``aug_trans``) moves frame k+1's points, ``pc2 <- T_aug pc2``, and the ground truth follows:
``T_gt <- T_gt @ inv(T_aug)``; so does frame k+1's camera extrinsic. v_r and RCS are kept.

By default frame k+1 is rotated (within +-0.5 / 0.5 / 3 deg of roll / pitch / yaw) and not shifted
(``aug_trans`` 0). A translation contradicts the Doppler: it changes the motion by up to
``aug_trans`` per frame while v_r still says what the sensor really did, so a network trained so
learns that Doppler does not tell the translation (measured: `docs/training/augmentation-doppler-cpu/`).
A rotation about the radar keeps every radial speed and the translation; it does break the car's
kinematics (a standing car does not turn), and a network trained with it turns a little while
standing. Without it, though, the network does not learn to turn: it turns a fraction of each true
rotation on held-out clips (the tables' turn gain), while its mean RAE and the validation numbers
look as good (`docs/training/no-rotation-augmentation-gpu/`). Most training frames are straight,
and the random yaw is what makes rotation worth learning.

``aug_still_m`` > 0 leaves the pairs whose true motion is below it (m per frame) as they are: a
car that stands does not turn, and a standing pair with a random rotation teaches the network to
find a rotation in two draws of a standing radar's detections (the 0.4 deg per frame it turns while
standing). The random draw is still made, so every other pair gets the transform it gets without
the option. Off by default (0): a short CPU A/B favours it, with a lower turn gain
(`docs/training/still-augmentation-cpu/`), and no GPU run has compared it yet.

``aug_reverse`` (a probability, default 0: off) plays a pair backwards: frame k+1 comes first,
the target is ``inv(T_gt)`` and v_r of both frames is negated (reversing time reverses every
velocity, the sensor's and the traffic's, so a reversed pair is a physically consistent pair of a
car driving backwards). The rotation augmentation then applies to the new second frame. It is
what lets the predictor average each pair's forward estimate with the inverted estimate of the
reversed pair (``Predictor(bidirectional=True)``): a bias that the scene gives both directions
alike cancels there. A network never trained on reversed pairs estimates them badly (the bundled
model: t_rel 0.44 backwards against 0.12 forwards on the test set), so the average needs it.
"""
from __future__ import annotations

import os
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch.utils.data import Dataset

from fourdrvo.data.preprocess import image_tensor, radar_features, sample_points, scale_intrinsics, time_reversed
from fourdrvo.data.vod import VOD_IMAGE_SIZE, VodReader, frame_stem
from fourdrvo.geometry import euler_t_from_pose, euler_to_matrix, invert_pose, make_pose, transform_points
from fourdrvo.records import PairBatch


class NoPointsError(ValueError):
    """A frame has no radar point left after the field-of-view / height filter."""


class RadarPairDataset(Dataset):
    """Consecutive frame pairs of View-of-Delft-format clips.

    Args:
        data: a VoD root folder or a :class:`~fourdrvo.data.vod.VodReader`.
        split: "train" / "val" / "test" (CMFlow split for real VoD, ``clips/split.json`` for
            synthetic sets); or ``sequences``: an explicit list of clip names. Neither: all clips.
        num_points: N, points per frame after sampling (256 for VoD, 512 for the dense profile).
        image: load and resize the two images (False for radar-only models and baselines).
        image_size: model input ``(width, height)``; default 640 x 400.
        image_uint8: return the images as uint8 (convert with :func:`images_to_float` after the
            copy to the device: a quarter of the bytes and no float work in the loader workers).
        augment: apply the training augmentation (see module doc); ``train`` selects random
            (training) or seeded (evaluation) sampling. ``augment`` defaults to ``train``.
        aug_rot_deg, aug_trans: the augmentation's bounds (module doc).
        aug_still_m: pairs whose true translation is below this (m per frame) are not augmented
            (module doc); 0 (default) augments every pair.
        aug_reverse: the probability that a training pair is played backwards (module doc).
        seed: base seed of the evaluation-mode sampling.
        z_max: height filter (radar frame), None to disable.
    """

    def __init__(self, data: Union[str, os.PathLike, VodReader], split: Optional[str] = None,
                 sequences: Optional[Sequence[str]] = None, num_points: int = 256, image: bool = True,
                 image_size: Tuple[int, int] = (640, 400), train: bool = False, augment: Optional[bool] = None,
                 image_uint8: bool = False,
                 seed: int = 0, z_max: Optional[float] = 3.0,
                 aug_rot_deg: Tuple[float, float, float] = (0.5, 0.5, 3.0),
                 aug_trans: Tuple[float, float, float] = (0.0, 0.0, 0.0), aug_still_m: float = 0.0,
                 aug_reverse: float = 0.0):
        self.reader = data if isinstance(data, VodReader) else VodReader(os.fspath(data))
        if sequences is not None and split is not None:
            raise ValueError("give either split or sequences, not both")
        seqs = list(sequences) if sequences is not None else self.reader.sequences(split)
        present = set(self.reader.sequences())
        for s in seqs:
            if s not in present:
                raise KeyError(f"sequence {s!r} is not on disk under {self.reader.root}")
        if num_points < 1:
            raise ValueError("num_points must be >= 1")
        self.sequences = seqs
        self.num_points = int(num_points)
        self.image = bool(image)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.image_uint8 = bool(image_uint8)
        self.train = bool(train)
        self.augment = self.train if augment is None else bool(augment)
        self.seed = int(seed)
        self.z_max = z_max
        self.aug_rot = np.deg2rad(np.asarray(aug_rot_deg, dtype=np.float64))
        self.aug_trans = np.asarray(aug_trans, dtype=np.float64)
        if isinstance(aug_still_m, bool) or not isinstance(aug_still_m, (int, float)) or \
                not np.isfinite(aug_still_m) or aug_still_m < 0:
            raise ValueError(f"aug_still_m: expected a finite number >= 0 (m per frame), got {aug_still_m!r}")
        self.aug_still_m = float(aug_still_m)
        if isinstance(aug_reverse, bool) or not isinstance(aug_reverse, (int, float)) or \
                not 0.0 <= aug_reverse <= 1.0:
            raise ValueError(f"aug_reverse: expected a probability in [0, 1], got {aug_reverse!r}")
        self.aug_reverse = float(aug_reverse)
        # ground truth is computed once here (reads every pose file) and travels to the workers
        self._pairs: List[Tuple[str, int, int, int]] = []
        self._rel: Dict[str, np.ndarray] = {}
        for s in seqs:
            ids = self.reader.frame_ids(s)
            if len(ids) < 2:
                continue
            self._rel[s] = self.reader.relative_poses(s)
            self._pairs += [(s, k, ids[k], ids[k + 1]) for k in range(len(ids) - 1)]
        self._size_cache: Dict[str, Tuple[int, int]] = {}

    def __len__(self) -> int:
        return len(self._pairs)

    def pair(self, index: int) -> Tuple[str, int, int]:
        """``(sequence, frame_id_k, frame_id_k+1)`` of sample ``index``."""
        s, _, a, b = self._pairs[index]
        return s, a, b

    # ------------------------------------------------------------------------------------------
    def _orig_size(self, seq: str, frame_id: int) -> Tuple[int, int]:
        # image size is constant within a clip; reading one JPEG header per clip is enough
        if seq not in self._size_cache:
            self._size_cache[seq] = self.reader.image_size(frame_id) if self.reader.image_dir else VOD_IMAGE_SIZE
        return self._size_cache[seq]

    def _points(self, seq: str, frame_id: int, calib, size) -> np.ndarray:
        raw = self.reader.radar(frame_id)
        pts = radar_features(raw, calib, size, self.z_max)
        if not len(pts):
            raise NoPointsError(f"{self.reader.radar_path(frame_id)}: no radar point of frame {frame_stem(frame_id)} "
                                f"({seq}, {len(raw)} points in the file) is inside the camera field of view"
                                + (f" with |z| <= {self.z_max} m" if self.z_max is not None else ""))
        return pts

    def _image(self, frame_id: int, orig: Tuple[int, int]) -> torch.Tensor:
        img = self.reader.image(frame_id)
        if (img.shape[1], img.shape[0]) != tuple(orig):
            raise ValueError(f"{self.reader.image_path(frame_id)}: image is {img.shape[1]}x{img.shape[0]}, "
                             f"but other frames of its clip are {orig[0]}x{orig[1]}")
        return image_tensor(img, self.image_size, uint8=self.image_uint8)

    def random_augmentation(self, rng: np.random.Generator) -> np.ndarray:
        """float64 ``[4, 4]`` random small rigid transform (the training augmentation)."""
        eul = rng.uniform(-1.0, 1.0, 3) * self.aug_rot
        t = rng.uniform(-1.0, 1.0, 3) * self.aug_trans
        return make_pose(euler_to_matrix(eul), t)

    def __getitem__(self, index: int) -> PairBatch:
        if index < 0:
            index += len(self)
        seq, k, f1, f2 = self._pairs[index]
        if self.train:
            rng = np.random.default_rng([int(torch.randint(0, 2 ** 31 - 1, ()).item()), index])
        else:
            rng = np.random.default_rng([self.seed, index])
        c1, c2 = self.reader.calib(f1), self.reader.calib(f2)
        size = self._orig_size(seq, f1)
        p1 = self._points(seq, f1, c1, size)
        p2 = self._points(seq, f2, c2, size)
        n1, n2 = len(p1), len(p2)
        pc1, pc2 = sample_points(p1, self.num_points, rng), sample_points(p2, self.num_points, rng)
        T_gt = self._rel[seq][k].copy()
        T_aug = self.random_augmentation(rng) if self.augment else None  # drawn for a standing pair too
        # drawn only when the option is on, so that without it every pair is what it was before it
        if self.augment and self.aug_reverse > 0 and rng.random() < self.aug_reverse:
            pc1, pc2 = time_reversed(pc2), time_reversed(pc1)
            n1, n2, f1, f2, c1, c2 = n2, n1, f2, f1, c2, c1
            T_gt = invert_pose(T_gt)
        T_cr1 = c1.T_img_radar
        T_cr2 = c2.T_img_radar
        if T_aug is not None:
            if not np.linalg.norm(T_gt[:3, 3]) < self.aug_still_m:
                pc2 = pc2.copy()
                pc2[:, :3] = transform_points(T_aug, pc2[:, :3].astype(np.float64)).astype(np.float32)
                T_inv = invert_pose(T_aug)
                T_gt = T_gt @ T_inv
                T_cr2 = T_cr2 @ T_inv
        euler, t = euler_t_from_pose(T_gt)
        out: PairBatch = {
            "pc1": torch.from_numpy(np.ascontiguousarray(pc1)),
            "pc2": torch.from_numpy(np.ascontiguousarray(pc2)),
            "K": scale_intrinsics(c1.K, size, self.image_size),
            "T_cam_radar": torch.from_numpy(T_cr1.astype(np.float32)),
            "T_cam_radar2": torch.from_numpy(T_cr2.astype(np.float32)),
            "T_gt": torch.from_numpy(T_gt.astype(np.float32)),
            "euler_gt": torch.from_numpy(np.asarray(euler, dtype=np.float32)),
            "t_gt": torch.from_numpy(np.asarray(t, dtype=np.float32)),
            "n1": torch.tensor(n1, dtype=torch.int64),
            "n2": torch.tensor(n2, dtype=torch.int64),
            "sequence": seq,
            "frame1": int(f1),
            "frame2": int(f2),
            "index": int(index),
        }
        if self.image:
            out["img1"] = self._image(f1, size)
            out["img2"] = self._image(f2, size)
        return out


def images_to_float(batch: PairBatch) -> PairBatch:
    """Turn uint8 ``img1`` / ``img2`` (``image_uint8=True``) into float32 in [0, 1], on their device."""
    for key in ("img1", "img2"):
        img = batch.get(key)
        if isinstance(img, torch.Tensor) and img.dtype == torch.uint8:
            batch[key] = img.float().div_(255.0)
    return batch


def collate_pairs(batch: Sequence[PairBatch]) -> PairBatch:
    """Stack the tensor fields of samples into ``[B, ...]`` tensors; other fields become lists."""
    if not batch:
        raise ValueError("empty batch")
    out: PairBatch = {}
    for key in batch[0]:
        vals = [b[key] for b in batch]
        out[key] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else vals
    return out


def worker_init(worker_id: int) -> None:
    """``DataLoader(worker_init_fn=worker_init)``: one thread per loader worker for torch and OpenCV
    (the JPEG decode and the resize). The workers already run side by side; threads inside each
    of them would only compete with the other workers and the training process for the cores."""
    import cv2

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
