"""Benchmark cases of the ops, one module per op family; ``bench_ops.py`` runs them all.

Each module defines ``cases(device, scales=SCALES) -> list[Case]``, building inputs only for the
scales asked for (large inputs take seconds to build on a CPU). A case has a name, a scale ("radar"/"large"),
an ``impls`` dict of zero-argument callables (ours first, then the baselines, e.g. "reference",
"cdist+topk") and the name of the implementation the speed-up is measured against.
"""
from dataclasses import dataclass, field
from typing import Callable, Dict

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
