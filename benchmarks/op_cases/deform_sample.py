"""deform_sample benchmark cases: radar scale (B=8, Q=256, 4 heads, 1 level 100x160, 4 points, D=16)
and Deformable-DETR scale (B=8, Q=10000, 8 heads, 4 levels 100x150..13x19, 4 points, D=32); forward,
backward alone (to compare with Deformable-DETR's 34/60 us and 1.49/3.92 ms on an H100) and
forward+backward; ours (atomic and deterministic backward) against the grid_sample reference.

Locations are uniform in [0, 1] (as in Deformable-DETR's own test), weights uniform; float32.
The large size is not run on the CPU: the reference's forward+backward takes seconds per call there.
"""
import torch

import fourdrvo_ops
from fourdrvo_ops import reference as R

from . import SCALES, Case

SIZES = {
    "radar": dict(B=8, Q=256, H=4, shapes=[(100, 160)], P=4, D=16),
    "large": dict(B=8, Q=10000, H=8, shapes=[(100, 150), (50, 75), (25, 38), (13, 19)], P=4, D=32),
}


def _inputs(B, Q, H, shapes, P, D, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    ss = torch.tensor(shapes, dtype=torch.int64)
    sizes = ss[:, 0] * ss[:, 1]
    starts = torch.cumsum(sizes, 0) - sizes
    S, L = int(sizes.sum()), len(shapes)
    value = torch.randn(B, S, H, D, generator=g)
    loc = torch.rand(B, Q, H, L, P, 2, generator=g)
    weight = torch.rand(B, Q, H, L, P, generator=g)
    weight = weight / weight.sum((-1, -2), keepdim=True)
    return [t.to(device) for t in (value, ss, starts, loc, weight)]


def _label(s):
    lv = "+".join(f"{h}x{w}" for h, w in s["shapes"])
    return f"B={s['B']} Q={s['Q']} H={s['H']} L={len(s['shapes'])} ({lv}) P={s['P']} D={s['D']}"


def cases(device, scales=SCALES):
    out = []
    for scale, s in SIZES.items():
        if scale not in scales:
            continue
        on_cpu = scale == "radar"
        if device == "cpu" and not on_cpu:
            continue
        value, ss, st, loc, weight = _inputs(s["B"], s["Q"], s["H"], s["shapes"], s["P"], s["D"], device)
        label = _label(s)
        out.append(Case("deform_sample", label, scale,
                        {"ours": lambda v=value, a=ss, b=st, l=loc, w=weight: fourdrvo_ops.deform_sample(v, a, b, l, w),
                         "reference": lambda v=value, a=ss, b=st, l=loc, w=weight: R.deform_sample(v, a, b, l, w)},
                        cpu=on_cpu))

        go = torch.randn(s["B"], s["Q"], s["H"] * s["D"], device=device)
        bwd = torch.ops.fourdrvo._deform_sample_backward.default
        # reference backward alone: replay autograd through a graph built once
        rv, rl, rw = (t.clone().requires_grad_() for t in (value, loc, weight))
        rout = R.deform_sample(rv, ss, st, rl, rw)

        def ref_bwd(rout=rout, rv=rv, rl=rl, rw=rw, go=go):
            return torch.autograd.grad(rout, (rv, rl, rw), go, retain_graph=True)

        out.append(Case("deform_sample bwd", label, scale,
                        {"ours": lambda v=value, a=ss, b=st, l=loc, w=weight, go=go: bwd(go, v, a, b, l, w, False),
                         "ours-deterministic":
                             lambda v=value, a=ss, b=st, l=loc, w=weight, go=go: bwd(go, v, a, b, l, w, True),
                         "reference": ref_bwd},
                        cpu=on_cpu, notes="backward op alone; reference = autograd through grid_sample"))

        vg, lg, wg = (t.clone().requires_grad_() for t in (value, loc, weight))

        def fb(fn, deterministic=False, vg=vg, lg=lg, wg=wg, ss=ss, st=st, go=go):
            torch.use_deterministic_algorithms(deterministic)
            try:
                o = fn(vg, ss, st, lg, wg)
                return torch.autograd.grad(o, (vg, lg, wg), go)
            finally:
                torch.use_deterministic_algorithms(False)

        # fb bound as a default: a plain closure would see the next loop iteration's fb (the large
        # case), which is what the first H100 run of this file measured for the radar row.
        impls = {"ours": lambda fb=fb: fb(fourdrvo_ops.deform_sample),
                 "ours-deterministic": lambda fb=fb: fb(fourdrvo_ops.deform_sample, True),
                 "reference": lambda fb=fb: fb(R.deform_sample)}
        out.append(Case("deform_sample fwd+bwd", label, scale, impls, cpu=on_cpu, count_launches=False))
    return out
