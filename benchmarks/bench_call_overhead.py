"""Host time per op call at a tiny size (kernel time negligible): what a call costs the host.

    python benchmarks/bench_call_overhead.py [--device cpu|cuda] [--repeats 9] [--calls 2000] [--out DIR]
                                             [--ops-from CHECKOUT]

Per op, in one process and alternated, the median over ``--repeats`` rounds of the mean time of
``--calls`` calls, without gradients:

* ``public``: the public function (``fourdrvo_ops.gather`` ...), which runs the op below autograd
  when no gradient can flow (``fourdrvo_ops._call``);
* ``through autograd``: the same op called as ``torch.ops.fourdrvo.<op>`` directly, which enters
  the Python autograd kernel that ``torch.library.register_autograd`` installed on every call.

Their difference is what the no-grad path saves per call. The cost-volume ops (the layers the
attentive cost volume runs at radar size, bound by host time) and deform_sample (the image
branch's sampling) get four more columns, with gradients: the public function with every floating
input a leaf that requires grad,

* ``grad fwd``: the forward, which records the op's autograd node (its eager autograd.Function);
* ``fwd+bwd``: that forward and ``torch.autograd.grad`` into every leaf (a fixed output gradient);

and the same two through ``torch.ops.fourdrvo.<op>`` (``registered``: the dispatcher's autograd
kernel that ``torch.library.register_autograd`` installed; in a tree before the stable-ABI port, the
C++ autograd node). One more row, ``autograd floor``, is no fourdrvo op: ``torch.autograd.grad``
through an aten ``x * 2`` of 4 elements, what the autograd engine alone costs per backward on this
machine (on CUDA the engine runs the backward on its device thread), so a ``fwd+bwd`` column can
be read as that floor plus the op's own cost.

On CUDA the calls are not synchronised (one synchronisation per round): host time, as when a
radar-size network runs eagerly. ``--ops-from`` times the ``fourdrvo_ops`` of another checkout with
its compiled library (e.g. a worktree of an older commit), so two trees are compared by one script.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from benchmarks.common import environment, markdown_table, save_results, sync  # noqa: E402

OPS = torch.ops.fourdrvo


def cases(fourdrvo_ops, device: str):
    """``(op name, public call, direct op call)`` at B = 1, 8 points, 4 neighbours, 4 channels."""
    g = torch.Generator().manual_seed(0)
    B, N, K, C = 1, 8, 4, 4

    def t(*shape):
        return torch.randn(*shape, generator=g).to(device)

    f1, f2, x1, x2 = t(B, N, C), t(B, N, C), t(B, N, 3), t(B, N, 3)
    idx = torch.randint(0, N, (B, N, K), generator=g).to(device)
    w, gw, b = t(B, N, K), t(C, 10), t(C)
    w1, w2 = t(C, C), t(C, C)
    s, v = t(B, N, K, C), t(B, N, K, C)
    value, loc, aw = t(B, 16, 1, C), t(B, N, 1, 1, 2, 2).sigmoid(), t(B, N, 1, 1, 2).softmax(-1)
    shapes = torch.tensor([[4, 4]], device=device)
    starts = torch.tensor([0], device=device)
    return [
        ("gather", lambda: fourdrvo_ops.gather(f1, idx), lambda: OPS.gather(f1, idx)),
        ("weighted_gather_sum", lambda: fourdrvo_ops.weighted_gather_sum(f1, idx, w),
         lambda: OPS.weighted_gather_sum(f1, idx, w)),
        ("knn", lambda: fourdrvo_ops.knn(x1, x2, K), lambda: OPS.knn(x1, x2, K, None, None)),
        ("cost_volume_preact", lambda: fourdrvo_ops.cost_volume_preact(f1, f2, x1, x2, idx, gw, b),
         lambda: OPS.cost_volume_preact(f1, f2, x1, x2, idx, gw, b)),
        ("cost_volume_first_layer",
         lambda: fourdrvo_ops.cost_volume_first_layer(f1, f2, x1, x2, idx, w1, w2, gw, b),
         lambda: OPS.cost_volume_first_layer(f1, f2, x1, x2, idx, w1, w2, gw, b)),
        ("softmax_aggregate", lambda: fourdrvo_ops.softmax_aggregate(s, v), lambda: OPS.softmax_aggregate(s, v, None)),
        ("deform_sample", lambda: fourdrvo_ops.deform_sample(value, shapes, starts, loc, aw),
         lambda: OPS.deform_sample(value, shapes, starts, loc, aw)),
    ]


def grad_cases(fourdrvo_ops, device: str):
    """``{op name: {column: fn}}`` of the cost-volume ops at the sizes of ``cases`` with every
    floating input a fresh leaf that requires grad: the forward and forward + backward through the
    public function (``grad fwd``, ``fwd+bwd``; its eager autograd.Function, fourdrvo_ops._call) and
    through ``torch.ops.fourdrvo.<op>`` (``... registered``: the dispatcher's autograd kernel, the
    formula registered with torch.library.register_autograd; in a tree before the stable-ABI port,
    the C++ autograd node)."""
    g = torch.Generator().manual_seed(1)
    B, N, K, C = 1, 8, 4, 4

    def leaf(*shape):
        return torch.randn(*shape, generator=g).to(device).requires_grad_()

    f1, f2, x1, x2 = leaf(B, N, C), leaf(B, N, C), leaf(B, N, 3), leaf(B, N, 3)
    idx = torch.randint(0, N, (B, N, K), generator=g).to(device)
    w1, w2, gw, b = leaf(C, C), leaf(C, C), leaf(C, 10), leaf(C)
    s, v = leaf(B, N, K, C), leaf(B, N, K, C)
    value, loc = leaf(B, 16, 1, C), torch.rand(B, N, 1, 1, 2, 2, generator=g).to(device).requires_grad_()
    aw = torch.rand(B, N, 1, 1, 2, generator=g).softmax(-1).to(device).requires_grad_()
    shapes, starts = torch.tensor([[4, 4]], device=device), torch.tensor([0], device=device)
    fwds = {
        "cost_volume_preact": ((f1, f2, x1, x2, idx, gw, b), [f1, f2, x1, x2, gw, b]),
        "cost_volume_first_layer": ((f1, f2, x1, x2, idx, w1, w2, gw, b), [f1, f2, x1, x2, w1, w2, gw, b]),
        "softmax_aggregate": ((s, v, idx), [s, v]),
        "deform_sample": ((value, shapes, starts, loc, aw), [value, loc, aw]),
    }

    def fwd_bwd(fwd, leaves):
        grad_out = torch.randn(fwd().shape, generator=g).to(device)
        return lambda: torch.autograd.grad(fwd(), leaves, grad_out)

    out = {}
    for name, (args, leaves) in fwds.items():
        public = (lambda f=getattr(fourdrvo_ops, name), a=args: f(*a))
        registered = (lambda f=getattr(OPS, name), a=args: f(*a))
        out[name] = {"grad fwd": public, "fwd+bwd": fwd_bwd(public, leaves),
                     "grad fwd registered": registered, "fwd+bwd registered": fwd_bwd(registered, leaves)}
    return out


def autograd_floor(device: str):
    """``torch.autograd.grad`` through an aten ``x * 2`` of 4 elements: the engine's own cost."""
    x = torch.randn(4, device=device, requires_grad=True)
    grad_out = torch.ones(4, device=device)
    return lambda: torch.autograd.grad(x * 2, (x,), grad_out)


def import_ops(checkout):
    """``fourdrvo_ops`` of this tree, or of ``checkout`` (put first on ``sys.path``; it must not
    have been imported from elsewhere in this process)."""
    if checkout is not None:
        checkout = os.path.abspath(checkout)
        sys.path.insert(0, checkout)
    import fourdrvo_ops

    if checkout is not None and not os.path.abspath(fourdrvo_ops.__file__).startswith(checkout + os.sep):
        raise RuntimeError(f"--ops-from {checkout}: fourdrvo_ops was already imported from {fourdrvo_ops.__file__}")
    return fourdrvo_ops


def per_call_us(fn, calls: int, device: str) -> float:
    sync(device)
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    sync(device)
    return (time.perf_counter() - t0) / calls * 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--out", default=None, help="results folder (default runs/benchmarks)")
    ap.add_argument("--ops-from", default=None, metavar="CHECKOUT",
                    help="time the fourdrvo_ops of this checkout (default: this tree's)")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.calls < 1:
        ap.error("--repeats and --calls must be >= 1")
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: no CUDA device is visible")
    torch.set_num_threads(args.threads)
    ops = import_ops(args.ops_from)
    env = environment(args.device)
    if args.ops_from is not None:
        env["ops_from"] = os.path.abspath(args.ops_from)
    grads = grad_cases(ops, args.device)
    rows = []
    for name, public, direct in cases(ops, args.device):
        fns = {"public": public, "through autograd": direct}
        fns.update(grads.get(name, {}))
        for fn in fns.values():  # warm-up: lazy initialisation, allocator
            for _ in range(200):
                fn()
        times = {k: [] for k in fns}
        for _ in range(args.repeats):  # alternated, so drifts of the machine hit all alike
            for k, fn in fns.items():
                times[k].append(per_call_us(fn, args.calls, args.device))
        med = {k: statistics.median(v) for k, v in times.items()}
        pub, aut = med["public"], med["through autograd"]
        row = {"op": name, "public_us": round(pub, 2), "through_autograd_us": round(aut, 2),
               "saved_us": round(aut - pub, 2)}
        line = f"{name:26s} public {pub:7.2f} us   through autograd {aut:7.2f} us   saved {aut - pub:6.2f} us"
        if name in grads:
            for k in grads[name]:
                row[k.replace(" ", "_").replace("+", "_") + "_us"] = round(med[k], 2)
                line += f"   {k} {med[k]:7.2f} us"
        rows.append(row)
        print(line, flush=True)
    floor = autograd_floor(args.device)
    for _ in range(200):
        floor()
    us = statistics.median(per_call_us(floor, args.calls, args.device) for _ in range(args.repeats))
    rows.append({"op": "autograd floor (aten x * 2)", "fwd_bwd_us": round(us, 2)})
    print(f"{'autograd floor (aten x * 2)':26s} fwd+bwd {us:7.2f} us", flush=True)
    columns = ["op", "public_us", "through_autograd_us", "saved_us", "grad_fwd_us", "fwd_bwd_us",
               "grad_fwd_registered_us", "fwd_bwd_registered_us"]
    path = save_results("call-overhead", env, rows, columns, out_dir=args.out,
                        notes=f"median of {args.repeats} rounds of {args.calls} calls, {args.threads} thread(s); "
                              "public / through autograd without gradients, grad fwd / fwd+bwd (cost-volume "
                              "ops, deform_sample) with every floating input requiring grad, through the public function and "
                              "(registered) through torch.ops.fourdrvo; autograd floor: torch.autograd.grad of an aten x * 2"
                              + (f"; fourdrvo_ops of {env['ops_from']}" if args.ops_from else ""))
    print(markdown_table(rows, columns))
    print(f"results: {path}.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
