"""CUDA-graph replay of a whole ``FourDRVONet`` forward, for inference with fixed input shapes.

The eager forward at B=1 is bound by launching ~850 small kernels from Python (12 ms on an H100,
9.4 ms BatchNorm-folded), while its kernels run for ~2.5 ms: capturing the forward once in a CUDA
graph and replaying it (2.5 ms folded) removes the per-kernel host cost. This is possible because no op of the forward reads
a value back to the host (no ``.item()``, no data-dependent shapes), and the predictor's inputs
always have the same shapes (N points, ``cfg.image_size``).

``GraphedForward(model, example_batch)`` warms the model up on a side stream, captures one forward
into a graph whose inputs are static copies of ``example_batch``, and checks that replay equals an
eager forward. Calling it with a batch of the same keys, shapes, dtypes and device copies the batch
into the static inputs, replays the graph and returns *clones* of the outputs (the next replay
overwrites the graph's own output tensors). Any other batch raises ``ValueError`` naming the field.
The model must stay in eval mode and its weights must not be replaced in the meantime (the graph
holds their addresses); ``Predictor`` owns its model copy, so this holds there.
"""
from __future__ import annotations

from typing import Dict, Mapping

import torch
from torch import nn


class GraphedForward:
    """A captured forward of ``model`` on inputs shaped like ``example_batch`` (CUDA only)."""

    def __init__(self, model: nn.Module, example_batch: Mapping[str, torch.Tensor], warmup: int = 3,
                 check_tol: float = 1e-3) -> None:
        if model.training:
            raise ValueError("GraphedForward: the model must be in eval mode (BatchNorm statistics would "
                             "otherwise be updated inside the graph)")
        devices = {t.device for t in example_batch.values()}
        if len(devices) != 1 or next(iter(devices)).type != "cuda":
            raise ValueError(f"GraphedForward: the batch must be on one CUDA device, got {sorted(map(str, devices))}")
        self.model = model
        self.device = next(iter(devices))
        self.static_in: Dict[str, torch.Tensor] = {k: v.detach().clone() for k, v in example_batch.items()}
        with torch.cuda.device(self.device):
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            # Warm-up on a side stream (as torch.cuda.graphs documents): lazy initialisation (cuBLAS
            # handles, workspace allocations) must not happen during capture.
            with torch.cuda.stream(side), torch.inference_mode():
                for _ in range(max(1, warmup)):
                    model(self.static_in)
            torch.cuda.current_stream().wait_stream(side)
            self.graph = torch.cuda.CUDAGraph()
            with torch.inference_mode(), torch.cuda.graph(self.graph):
                self.static_out = model(self.static_in)
            self.graph.replay()
            with torch.inference_mode():
                eager = model(self.static_in)
            err = (eager["T"].float() - self.static_out["T"].float()).abs().max().item()
        if not err <= check_tol:
            raise RuntimeError(f"GraphedForward: graph replay differs from the eager forward by {err:.3g} "
                               f"(> {check_tol}); the forward is not capturable as is")

    def matches(self, batch: Mapping[str, torch.Tensor]) -> None:
        """Raise ``ValueError`` naming the first field of ``batch`` the graph cannot take."""
        if set(batch) != set(self.static_in):
            raise ValueError(f"GraphedForward: batch keys {sorted(batch)} differ from the captured "
                             f"{sorted(self.static_in)}")
        for k, v in batch.items():
            s = self.static_in[k]
            if v.shape != s.shape or v.dtype != s.dtype or v.device != s.device:
                raise ValueError(f"GraphedForward: batch[{k!r}] is {tuple(v.shape)} {v.dtype} on {v.device}; "
                                 f"the graph was captured for {tuple(s.shape)} {s.dtype} on {s.device}")

    def __call__(self, batch: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        self.matches(batch)
        # the graph's device, whatever the caller's current device is (cuda:1 predictor, say)
        with torch.cuda.device(self.device), torch.inference_mode():
            for k, v in batch.items():
                self.static_in[k].copy_(v, non_blocking=True)
            self.graph.replay()
            return {k: v.clone() for k, v in self.static_out.items()}


__all__ = ["GraphedForward"]
