"""Count the ops one eager forward of 4DRVO-Net dispatches, per module and in total.

The eager forward on the GPU is bound by CPU-side dispatch (issue #5: ~780 launches, 22.9 ms eager
vs 3.1 ms as a CUDA graph), so the number of dispatched ops is the figure of merit for eager
latency. It is counted on the CPU with a ``TorchDispatchMode``, which sees every aten and custom
(``fourdrvo::``) op at the Python dispatch key, i.e. independently of the device. Three kinds:
"compute" ops (not views: about one kernel launch each on the GPU), "views" (``view``, ``slice``,
``transpose``, ...: no kernel, ~1 us of dispatch each) and "no-ops" (``.float()`` of a float32
tensor, ``.contiguous()`` of a contiguous one: they return their input, and outside this counter
they short-circuit in C++ for ~0.2 us, so they are listed but cost next to nothing). An op whose
kernel calls other ops in C++ (``fourdrvo::cost_volume_first_layer``: two matmuls and
``cost_volume_preact``) counts once: its inner calls skip Python, which is what the count is for.

Attribution: an op is charged to the innermost module (qualified name cut to ``--depth`` parts)
whose forward is running; ops of ``FourDRVONet.forward`` itself are "(net)".

    python benchmarks/count_ops.py                      # default config, B=1, eval + inference_mode
    python benchmarks/count_ops.py --depth 2 --top 25   # finer modules, most frequent ops
"""
from __future__ import annotations

import argparse
import collections
import os
import sys
from typing import Dict, List

import torch
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench_model import make_backend, make_batch  # noqa: E402

from fourdrvo.model import FourDRVONet, ModelConfig, fold_batchnorm  # noqa: E402


KINDS = ("compute", "views", "no-ops")


def _kind(func, args, out) -> str:
    """"no-ops" return their input itself; "views" alias it (by schema and by storage: ``reshape``
    or ``contiguous`` that had to copy count as compute); everything else is "compute"."""
    if not args or not isinstance(args[0], torch.Tensor):
        return "compute"
    if out is args[0]:
        return "no-ops"
    aliasing = any(a.alias_info is not None and not a.alias_info.is_write for a in func._schema.returns)
    first = out[0] if isinstance(out, (list, tuple)) and out else out
    if aliasing and isinstance(first, torch.Tensor) and \
            first.untyped_storage().data_ptr() == args[0].untyped_storage().data_ptr():
        return "views"
    return "compute"


class OpCounter(TorchDispatchMode):
    """Counts dispatched ops by module label, kind (``KINDS``) and op name; ``stack`` holds the
    labels of the running modules."""

    def __init__(self) -> None:
        super().__init__()
        self.stack: List[str] = []
        self.counts: Dict[str, Dict[str, collections.Counter]] = collections.defaultdict(
            lambda: {k: collections.Counter() for k in KINDS})

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        kind = _kind(func, args, out)
        self.counts[self.stack[-1] if self.stack else "(outside)"][kind][str(func.overloadpacket)] += 1
        return out


def count_forward(model: FourDRVONet, batch, depth: int = 1) -> OpCounter:
    counter = OpCounter()
    names = {m: n for n, m in model.named_modules()}

    def pre(mod, _args):
        if mod in names:
            n = names[mod]
            counter.stack.append(".".join(n.split(".")[:depth]) if n else "(net)")

    def post(mod, _args, _out):
        if mod in names:
            counter.stack.pop()

    h1 = torch.nn.modules.module.register_module_forward_pre_hook(pre)
    h2 = torch.nn.modules.module.register_module_forward_hook(post)
    try:
        with torch.inference_mode(), counter:
            model(batch)
    finally:
        h1.remove()
        h2.remove()
    return counter


def report(counter: OpCounter, top: int = 0) -> Dict[str, int]:
    """Prints the table (and the ``top`` most frequent ops); returns the totals per kind and "ops"."""
    totals = {k: collections.Counter() for k in KINDS}
    print(f"{'module':34s} {'ops':>6s} " + " ".join(f"{k:>8s}" for k in KINDS))
    for label, kinds in counter.counts.items():
        n = [sum(kinds[k].values()) for k in KINDS]
        for k in KINDS:
            totals[k].update(kinds[k])
        print(f"{label:34s} {sum(n):6d} " + " ".join(f"{x:8d}" for x in n))
    n = {k: sum(totals[k].values()) for k in KINDS}
    n["ops"] = sum(n.values())
    print(f"{'TOTAL':34s} {n['ops']:6d} " + " ".join(f"{n[k]:8d}" for k in KINDS))
    if top:
        for k in KINDS:
            print(f"\nmost frequent {k} (top {top}): " +
                  ", ".join(f"{name} {c}" for name, c in totals[k].most_common(top)))
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--backend", default="custom", help="custom | reference")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--depth", type=int, default=1, help="module name parts to attribute ops to")
    ap.add_argument("--top", type=int, default=0, help="also list the N most frequent ops")
    ap.add_argument("--fold-bn", action="store_true", help="count the BatchNorm-folded inference copy "
                    "(fourdrvo.model.fold_batchnorm, what the Predictor runs)")
    args = ap.parse_args()
    cfg = ModelConfig()
    torch.manual_seed(0)
    model = FourDRVONet(cfg, make_backend(args.backend)).eval()
    if args.fold_bn:
        model = fold_batchnorm(model)
    counter = count_forward(model, make_batch(args.batch, cfg, "cpu"), args.depth)
    print(f"4DRVO-Net forward{' (BatchNorm folded)' if args.fold_bn else ''}, {args.backend} backend, B={args.batch}, N={cfg.num_points}, "
          f"{cfg.image_size[1]}x{cfg.image_size[0]}, eval + inference_mode")
    report(counter, args.top)


if __name__ == "__main__":
    main()
