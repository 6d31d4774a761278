"""Time deform_sample kernel variants at Deformable-DETR size beside the op and the peer, one process."""
import os
import statistics
import sys
import time

import torch
from torch.utils.cpp_extension import load

here = os.path.dirname(os.path.abspath(__file__))
t0 = time.time()
X = load("dsx_variants", [os.path.join(here, "variants.cu")], extra_cuda_cflags=["-O3", "--use_fast_math", "-lineinfo"],
         build_directory=os.environ.get("DSX_BUILD", "/tmp/dsx-build"), verbose=False)
print(f"variants built in {time.time() - t0:.0f} s", flush=True)
import fourdrvo_ops  # noqa: E402

dev = torch.device("cuda")
print("DEVICE", torch.cuda.get_device_name(), torch.__version__, flush=True)


def timeit(fn, runs=20, warmup=3):
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    ts = []
    for _ in range(runs):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        fn()
        b.record()
        b.synchronize()
        ts.append(a.elapsed_time(b) * 1e3)
    return statistics.median(ts)


g = torch.Generator(device=dev).manual_seed(0)
shapes = [(100, 134), (50, 67), (25, 34), (13, 17)]
B, Q, H, P, Dd = 8, 10000, 8, 4, 32
L = len(shapes)
ss = torch.tensor(shapes, device=dev, dtype=torch.long)
lsi = torch.cat([ss.new_zeros(1), (ss[:, 0] * ss[:, 1]).cumsum(0)[:-1]])
S = int((ss[:, 0] * ss[:, 1]).sum())
value = torch.randn(B, S, H, Dd, device=dev, generator=g)
loc = torch.rand(B, Q, H, L, P, 2, device=dev, generator=g)
w = torch.rand(B, Q, H, L, P, device=dev, generator=g).softmax(-1)
go = torch.randn(B, Q, H * Dd, device=dev, generator=g)
flat = [v for s in shapes for v in s]
op_f = torch.ops.fourdrvo.deform_sample.default
op_b = torch.ops.fourdrvo._deform_sample_backward.default
ref = op_f(value, ss, lsi, loc, w)
ref_g = op_b(go, value, ss, lsi, loc, w, False)
t_op_f = timeit(lambda: op_f(value, ss, lsi, loc, w))
t_op_b = timeit(lambda: op_b(go, value, ss, lsi, loc, w, False))
print(f"op fwd {t_op_f:9.1f} us   op bwd {t_op_b:9.1f} us", flush=True)

px = [h * w_ for h, w_ in shapes]
SOFF = {"23": ([-1, -1, 0, px[2] * Dd], (px[2] + px[3]) * Dd), "3": ([-1, -1, -1, 0], px[3] * Dd),
        "": ([], 0)}
rows = []


def fwd_case(name, gg, order, pol, k=0, threads=256, lv=""):
    soff, nf = SOFF[lv]
    fn = lambda: X.forward(value, flat, loc, w, gg, order, pol, k, threads, soff, nf)  # noqa: E731
    try:
        o = fn()
    except Exception as e:  # noqa: BLE001
        print(f"fwd {name}: {e}", flush=True)
        return
    err = (o - ref).abs().max().item()
    t = timeit(fn)
    rows.append(("fwd", name, t, t_op_f / t, err))
    print(f"fwd {name:34s} {t:9.1f} us  op/this {t_op_f / t:5.2f}x  max diff {err:.1e}", flush=True)


def bwd_case(name, gg, order, pol, k=0, threads=256, lv=""):
    soff, nf = SOFF[lv]
    fn = lambda: X.backward(go, value, flat, loc, w, gg, order, pol, k, threads, soff, nf)  # noqa: E731
    try:
        o = fn()
    except Exception as e:  # noqa: BLE001
        print(f"bwd {name}: {e}", flush=True)
        return
    err = max(((a - b).abs().max() / b.abs().max()).item() for a, b in zip(o, ref_g))
    t = timeit(fn)
    rows.append(("bwd", name, t, t_op_b / t, err))
    print(f"bwd {name:34s} {t:9.1f} us  op/this {t_op_b / t:5.2f}x  max rel diff {err:.1e}", flush=True)


for gg, order, pol in [(8, 1, 1), (4, 0, 0), (4, 0, 1), (4, 0, 4), (2, 0, 1), (8, 0, 1), (4, 1, 1)]:
    fwd_case(f"G{gg} order{order} pol{pol}", gg, order, pol)
for gg, order, pol in [(8, 1, 0), (8, 0, 1), (4, 0, 1)]:
    bwd_case(f"G{gg} order{order} pol{pol}", gg, order, pol)
print("\nbest fwd:", sorted([r for r in rows if r[0] == "fwd"], key=lambda r: r[2])[:5])
print("best bwd:", sorted([r for r in rows if r[0] == "bwd"], key=lambda r: r[2])[:5], flush=True)

peers = os.environ.get("PEERS")
if peers:
    sys.path.insert(0, peers)
    import bench_side_by_side as bs  # noqa: E402
    import tempfile
    _, msda = bs.build_peers(peers, tempfile.mkdtemp(prefix="peers-"))
    pf = timeit(lambda: msda.ms_deform_attn_forward(value, ss, lsi, loc, w, 64))
    pb = timeit(lambda: msda.ms_deform_attn_backward(value, ss, lsi, loc, w, go, 64))
    print(f"peer fwd {pf:9.1f} us (peer/op {pf / t_op_f:.2f}x)   peer bwd {pb:9.1f} us (peer/op {pb / t_op_b:.2f}x)")
    for r in sorted(rows, key=lambda r: (r[0], r[2])):
        p = pf if r[0] == "fwd" else pb
        print(f"{r[0]} {r[1]:34s} {r[2]:9.1f} us  peer/this {p / r[2]:5.2f}x")
