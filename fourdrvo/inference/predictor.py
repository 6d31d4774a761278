"""Inference API: load a checkpoint, feed consecutive (radar, image) frames, get ``T_{k<-k+1}``.

    pred = load_predictor("runs/best.safetensors", "cuda")
    T, conf = pred.predict_pair(frame_k, frame_k1)        # T: 4x4 float64 numpy, maps k+1 into k
    traj = pred.run_sequence(frames)                      # [F, 4, 4]: P_0 = I, P_{k+1} = P_k T_{k<-k+1}

A *frame* is a mapping with
    ``points``: ``[M, >=5]`` array (x, y, z, v_r, RCS, ...) in the radar frame (any M >= 1);
    ``image``: ``[H, W, 3]`` uint8 / float in [0, 1], or ``[3, H, W]`` float in [0, 1] (not needed
        by a radar-only checkpoint);
    ``K``: ``[3, 3]`` (or ``[3, 4]`` P) intrinsics of *that* image; ``T_cam_radar``: ``[4, 4]``.
Points are brought to the network's N and the image to ``cfg.image_size`` (K scaled with it) by
the functions the training dataset uses (``fourdrvo.data.preprocess``: ``sample_points``,
``image_tensor`` with ``cv2.INTER_AREA``, ``scale_intrinsics``), so the network sees the kind of
input it was trained on; the point choice is drawn from a Generator seeded with ``seed`` for every
frame, so a prediction is deterministic. Everything runs under ``torch.inference_mode``
in eval mode, on CPU or CUDA. Rotations are orthonormalised before they are returned or composed.
On CUDA the forward is captured once in a CUDA graph and replayed for every pair
(``GraphedForward``; ``cuda_graph=False`` turns it off): the inputs always have the same shapes, and
the eager B=1 forward is bound by host-side kernel launches, not by the GPU.

``Predictor`` also implements the evaluator's predictor protocol (``fourdrvo.records.PairPredictor``): ``name``,
``reset()`` and ``predict(seq, k, init) -> PairPrediction`` for frames k, k+1 of a
``SequenceData`` (``init``, the evaluator's initial guess, is not used: the network needs none);
each frame is preprocessed once per sequence (frame k+1 of one call is frame k of the next).

``bidirectional=True`` (``load_bidirectional_predictor``, name ``4drvo-net-bi``) also runs each
pair backwards (frame k+1 first, v_r of both frames negated: time reversed) and returns the
midpoint of the forward pose and the inverse of the backward one (geodesic on the rotation, mean of
the translations): a bias that the scene gives both directions alike cancels. It needs a network
trained with reversed pairs (``aug_reverse``, ``fourdrvo.data.pairs``); the confidences are the
forward pass's. It costs a second forward per pair.
"""
from __future__ import annotations

import warnings
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from fourdrvo.data.preprocess import NUM_FEATURES, image_tensor, sample_points, scale_intrinsics, time_reversed
from fourdrvo.geometry import invert_pose, orthonormalize, so3_exp, so3_log
from fourdrvo.inference.graphed import GraphedForward
from fourdrvo.model.backend import OpBackend, get_backend
from fourdrvo.model.checkpoint import load_checkpoint
from fourdrvo.model.fold import fold_batchnorm, is_folded
from fourdrvo.model.net import FourDRVONet
from fourdrvo.records import PairPrediction, SequenceData

Seed = Union[int, Sequence[int]]


def _reversed(frame: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    return {**frame, "pc": time_reversed(frame["pc"])}


def pose_midpoint(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """The pose halfway between ``T_a`` and ``T_b`` (4x4): ``R_a exp(log(R_a^T R_b) / 2)`` and the
    mean translation."""
    out = np.eye(4)
    out[:3, :3] = orthonormalize(T_a[:3, :3] @ so3_exp(0.5 * so3_log(T_a[:3, :3].T @ T_b[:3, :3])))
    out[:3, 3] = 0.5 * (T_a[:3, 3] + T_b[:3, 3])
    return out


class Predictor:
    """Wraps a trained ``FourDRVONet`` for frame-pair and sequence inference."""

    def __init__(self, model: FourDRVONet, device: Union[str, torch.device] = "cpu", seed: Seed = 0,
                 fold_bn: bool = True, cuda_graph: Optional[bool] = None, bidirectional: bool = False) -> None:
        """``fold_bn``: run an inference copy with the BatchNorms folded into the layers before them
        (``fold_batchnorm``: the same outputs up to float32 rounding, ~70 fewer kernels per pair);
        ``model`` is moved to ``device`` and put in eval mode, but its weights are not changed.
        ``cuda_graph``: replay the forward from a CUDA graph captured on the first pair (CUDA only).
        ``None`` (default) uses a graph on CUDA and falls back to eager, with a warning, if capture
        fails; ``True`` makes a capture failure an error (and is refused on CPU). With
        ``fold_bn=False`` the graph runs the caller's ``model`` itself: do not put it back in train
        mode or replace its parameter tensors while the predictor is in use. ``seed``: the seed
        (an int or a sequence of ints, as ``np.random.default_rng`` takes) of every frame's point
        choice. ``bidirectional``: average each pair with its time-reversed estimate (module doc)."""
        self.bidirectional = bool(bidirectional)
        self.name = "4drvo-net-bi" if self.bidirectional else "4drvo-net"
        self.device = torch.device(device)
        if cuda_graph and self.device.type != "cuda":
            raise ValueError(f"Predictor: cuda_graph=True needs a CUDA device, got {self.device}")
        model = model.to(self.device).eval()
        self.model = fold_batchnorm(model) if fold_bn and not is_folded(model) else model
        self.cfg = model.cfg
        self.seed = seed
        self.cuda_graph = self.device.type == "cuda" if cuda_graph is None else bool(cuda_graph)
        self._graph_required = bool(cuda_graph)
        self._graphed: Optional[GraphedForward] = None
        self._cache: Dict[Tuple[str, int], Dict[str, torch.Tensor]] = {}

    # ---- preprocessing -------------------------------------------------------------------------
    def _points(self, pts: Any) -> torch.Tensor:
        pts = np.asarray(pts, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] < NUM_FEATURES or pts.shape[0] < 1:
            raise ValueError(f"frame['points']: expected [M >= 1, >= 5] (x, y, z, v_r, RCS), got {pts.shape}")
        rng = np.random.default_rng(self.seed)
        return torch.from_numpy(np.ascontiguousarray(sample_points(pts[:, :NUM_FEATURES], self.cfg.num_points, rng)))

    def _image(self, img: Any, K: Any) -> Tuple[torch.Tensor, torch.Tensor]:
        a = img if isinstance(img, torch.Tensor) else np.asarray(img)
        if a.ndim != 3:
            raise ValueError(f"frame['image']: expected [H, W, 3] or [3, H, W], got {tuple(a.shape)}")
        hw = a.shape[:2] if a.shape[-1] == 3 and a.shape[0] != 3 else a.shape[1:]
        H, W = self.cfg.image_size
        return image_tensor(a, (W, H)), scale_intrinsics(K, (hw[1], hw[0]), (W, H))

    def prepare_frame(self, frame: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
        out = {"pc": self._points(frame["points"])}
        if self.cfg.uses_images:
            out["img"], out["K"] = self._image(frame["image"], frame["K"])
            out["T_cam_radar"] = torch.as_tensor(np.asarray(frame["T_cam_radar"], dtype=np.float32))
        return out

    def _batch(self, a: Dict[str, torch.Tensor], b: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        dev = self.device
        batch = {"pc1": a["pc"][None].to(dev), "pc2": b["pc"][None].to(dev)}
        if self.cfg.uses_images:
            batch.update(img1=a["img"][None].to(dev), img2=b["img"][None].to(dev), K=a["K"][None].to(dev),
                         T_cam_radar=a["T_cam_radar"][None].to(dev))
        return batch

    # ---- inference --------------------------------------------------------------------------------
    def _forward(self, batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        if self.cuda_graph and self._graphed is None:
            try:
                self._graphed = GraphedForward(self.model, batch)
            except Exception as exc:  # capture is an optimisation: eager gives the same result
                if self._graph_required:
                    raise
                warnings.warn(f"Predictor: CUDA-graph capture failed ({type(exc).__name__}: {exc}); "
                              "running the eager forward", RuntimeWarning, stacklevel=3)
                self.cuda_graph = False
        if self._graphed is not None:
            return self._graphed(batch)
        with torch.inference_mode():
            return self.model(batch)

    def _pose(self, a, b) -> Tuple[np.ndarray, Dict[str, torch.Tensor]]:
        out = self._forward(self._batch(a, b))
        T = out["T"][0].double().cpu().numpy()
        T[:3, :3] = orthonormalize(T[:3, :3])
        return T, out

    def _predict_prepared(self, a, b) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        T, out = self._pose(a, b)
        # copied before a second replay overwrites the graph's output buffers
        conf, xyz = out["confidence"][0].float().cpu().numpy(), out["confidence_xyz"][0].float().cpu().numpy()
        if self.bidirectional:
            T_back, _ = self._pose(_reversed(b), _reversed(a))
            T = pose_midpoint(T, invert_pose(T_back))
        return T, conf, xyz

    def predict_pair(self, frame_k: Mapping[str, Any], frame_k1: Mapping[str, Any]) -> Tuple[np.ndarray, np.ndarray]:
        """``T_{k<-k+1}`` (4x4 float64, maps frame-(k+1) radar points into frame k) and the point
        confidence ``[n]`` of the finest level's frame-k points."""
        T, conf, _ = self._predict_prepared(self.prepare_frame(frame_k), self.prepare_frame(frame_k1))
        return T, conf

    # ---- the evaluator's predictor protocol ---------------------------------------------------
    def reset(self) -> None:
        """Forget the preprocessed frames of the previous sequence."""
        self._cache.clear()

    def _seq_frame(self, seq: SequenceData, k: int) -> Dict[str, torch.Tensor]:
        key = (str(seq.name), k)
        if key not in self._cache:
            frame: Dict[str, Any] = {"points": seq.frames[k]}
            if self.cfg.uses_images:
                if seq.images is None or seq.K is None or seq.T_cam_radar is None:
                    raise ValueError(f"sequence {seq.name!r}: this checkpoint fuses camera images; the sequence "
                                     "needs images, K and T_cam_radar (or use a radar-only checkpoint)")
                frame.update(image=seq.images[k], K=seq.K, T_cam_radar=seq.T_cam_radar)
            # keep only the frames a forward pass can still ask for (k and k+1)
            for old in [c for c in self._cache if c[0] != key[0] or c[1] < k - 1]:
                del self._cache[old]
            self._cache[key] = self.prepare_frame(frame)
        return self._cache[key]

    def predict(self, seq: SequenceData, k: int, init: Optional[np.ndarray] = None) -> PairPrediction:
        """``PairPrediction(T = T_{k<-k+1}, confidence [n], points [n, 3])`` for frames k, k+1 of
        ``seq``; ``points`` are the frame-k radar points of
        the finest level the confidences belong to. ``init`` is ignored."""
        T, conf, pts = self._predict_prepared(self._seq_frame(seq, k), self._seq_frame(seq, k + 1))
        return PairPrediction(T=T, confidence=conf, points=pts)

    def run_sequence(self, frames: Sequence[Mapping[str, Any]]) -> np.ndarray:
        """Absolute trajectory ``[F, 4, 4]`` in the frame of the first radar scan: ``P_0 = I``,
        ``P_{k+1} = P_k T_{k<-k+1}``; each frame is preprocessed once."""
        poses = [np.eye(4)]
        prev = None
        for frame in frames:
            cur = self.prepare_frame(frame)
            if prev is not None:
                T, _, _ = self._predict_prepared(prev, cur)
                P = poses[-1] @ T
                P[:3, :3] = orthonormalize(P[:3, :3])
                poses.append(P)
            prev = cur
        return np.stack(poses[:max(1, len(frames))])


def load_predictor(checkpoint_path: str, device: Union[str, torch.device] = "cpu",
                   backend: Optional[Union[str, OpBackend]] = None, fold_bn: bool = True,
                   cuda_graph: Optional[bool] = None, bidirectional: bool = False) -> Predictor:
    """A ``Predictor`` for a checkpoint written by ``save_checkpoint`` (``fold_bn``, ``cuda_graph``,
    ``bidirectional``: see ``Predictor``).

    ``backend`` defaults to the custom ops, with the reference implementation for any op this build
    of ``fourdrvo_ops`` does not export.
    """
    ops = backend if backend is not None else get_backend("custom", fallback="reference")
    model, _ = load_checkpoint(checkpoint_path, device="cpu", backend=ops)
    return Predictor(model, device, fold_bn=fold_bn, cuda_graph=cuda_graph, bidirectional=bidirectional)


def load_bidirectional_predictor(checkpoint_path: str, device: Union[str, torch.device] = "cpu") -> Predictor:
    """``load_predictor(..., bidirectional=True)``: the loader of ``fourdrvo eval --bidirectional``."""
    return load_predictor(checkpoint_path, device, bidirectional=True)


__all__ = ["Predictor", "load_bidirectional_predictor", "load_predictor", "pose_midpoint"]
