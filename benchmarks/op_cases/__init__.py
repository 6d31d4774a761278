"""Benchmark cases of the ops, one module per op family; ``bench_ops.py`` runs them all.

Each module defines ``cases(device, scales=SCALES) -> list[Case]``, building inputs only for the
scales asked for (large inputs take seconds to build on a CPU). A case has a name, a scale ("radar"/"large"),
an ``impls`` dict of zero-argument callables (ours first, then the baselines, e.g. "reference",
"cdist+topk") and the name of the implementation the speed-up is measured against. The helpers
below (random clouds, the optional CPU peers' flat layout) are shared by the FPS and KNN modules.
"""
import importlib
from dataclasses import dataclass, field
from typing import Callable, Dict

import torch

SCALES = ("radar", "large")


@dataclass
class Case:
    op: str
    size: str
    scale: str  # "radar" or "large"
    impls: Dict[str, Callable[[], object]]
    baseline: str = "reference"
    count_launches: bool = True  # report the kernel launches of "ours" (CUDA)
    cpu: bool = True  # also run on the CPU
    notes: str = ""
    meta: Dict[str, object] = field(default_factory=dict)


def random_clouds(B, N, device, seed):
    """``[B, N, 3]`` float32 points, normal with a 20 m spread, drawn on the CPU from ``seed``."""
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, N, 3, generator=g) * 20).to(device)


def installed_peer(name):
    """The peer module ``name`` (torch_cluster, fpsample) or None where it is not installed."""
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def flat_batch(p):
    """[B, N, D] -> flat [B*N, D] and torch_cluster's batch vector."""
    B, N, D = p.shape
    return p.reshape(B * N, D).contiguous(), torch.arange(B, device=p.device).repeat_interleave(N)
