"""Bare deform_sample forward / backward op at Deformable-DETR size (the side-by-side's inputs)."""
import statistics
import torch
import fourdrvo_ops  # noqa: F401
dev = torch.device("cuda")
print("DEVICE", torch.cuda.get_device_name(), torch.__version__, flush=True)
def timeit(fn, runs=30, warmup=3):
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    ts = []
    for _ in range(runs):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record(); fn(); b.record(); b.synchronize()
        ts.append(a.elapsed_time(b) * 1e3)
    return statistics.median(ts)
g = torch.Generator(device=dev).manual_seed(0)
for name, B, Q, H, shapes, P, D in [("radar", 8, 256, 4, [(48, 80)], 4, 16),
                                    ("DETR", 8, 10000, 8, [(100, 134), (50, 67), (25, 34), (13, 17)], 4, 32)]:
    L = len(shapes)
    ss = torch.tensor(shapes, device=dev, dtype=torch.long)
    lsi = torch.cat([ss.new_zeros(1), (ss[:, 0] * ss[:, 1]).cumsum(0)[:-1]])
    S = int((ss[:, 0] * ss[:, 1]).sum())
    value = torch.randn(B, S, H, D, device=dev, generator=g)
    loc = torch.rand(B, Q, H, L, P, 2, device=dev, generator=g)
    w = torch.rand(B, Q, H, L, P, device=dev, generator=g).softmax(-1)
    go = torch.randn(B, Q, H * D, device=dev, generator=g)
    f = timeit(lambda: torch.ops.fourdrvo.deform_sample.default(value, ss, lsi, loc, w))
    b = timeit(lambda: torch.ops.fourdrvo._deform_sample_backward.default(go, value, ss, lsi, loc, w, False))
    print(f"bare op {name}: forward {f:.1f} us, backward {b:.1f} us", flush=True)
