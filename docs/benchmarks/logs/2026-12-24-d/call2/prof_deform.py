"""Where the radar-size deform_sample forward+backward time goes on CUDA (peers' radar case)."""
import time, torch
import fourdrvo_ops as ops
dev = torch.device("cuda")
g = torch.Generator(device=dev).manual_seed(0)
B, Q, H, shapes, P, D = 8, 256, 4, [(48, 80)], 4, 16
L = 1
ss = torch.tensor(shapes, device=dev, dtype=torch.long)
lsi = torch.cat([ss.new_zeros(1), (ss[:, 0] * ss[:, 1]).cumsum(0)[:-1]])
S = int((ss[:, 0] * ss[:, 1]).sum())
value = torch.randn(B, S, H, D, device=dev, generator=g, requires_grad=True)
loc = torch.rand(B, Q, H, L, P, 2, device=dev, generator=g, requires_grad=True)
w = torch.rand(B, Q, H, L, P, device=dev, generator=g).softmax(-1).requires_grad_()
go = torch.randn(B, Q, H * D, device=dev, generator=g)
bw = torch.ops.fourdrvo._deform_sample_backward.default
def host(fn, n=200):
    for _ in range(20): fn()
    torch.cuda.synchronize(); t0 = time.perf_counter()
    for _ in range(n): fn()
    t1 = time.perf_counter(); torch.cuda.synchronize(); t2 = time.perf_counter()
    return (t1 - t0) / n * 1e6, (t2 - t0) / n * 1e6
print("fwd (host us, wall us)", host(lambda: ops.deform_sample(value, ss, lsi, loc, w)))
print("fwd+grad", host(lambda: torch.autograd.grad(ops.deform_sample(value, ss, lsi, loc, w), (value, loc, w), go)))
print("bare bwd op", host(lambda: bw(go, value.detach(), ss, lsi, loc.detach(), w.detach(), False)))
x = torch.randn(4, device=dev, requires_grad=True); o4 = torch.ones(4, device=dev)
print("autograd.grad of x*2", host(lambda: torch.autograd.grad(x * 2, (x,), o4)))
from torch.profiler import profile, ProfilerActivity
with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
    for _ in range(20):
        torch.autograd.grad(ops.deform_sample(value, ss, lsi, loc, w), (value, loc, w), go)
    torch.cuda.synchronize()
print(prof.key_averages().table(sort_by="self_cuda_time_total", row_limit=12))
print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
