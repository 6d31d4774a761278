import sys, time, statistics
tree = sys.argv[1]
sys.path.insert(0, tree)
import torch
import fourdrvo_ops
assert fourdrvo_ops.__file__.startswith(tree), fourdrvo_ops.__file__
torch.set_num_threads(int(sys.argv[2]))
g = torch.Generator().manual_seed(0)
out = []
for B, N in ((8, 256), (4, 4096), (2, 16384)):
    q = torch.randn(B, N, 3, generator=g) * 20
    r = torch.randn(B, N, 3, generator=g) * 20
    fourdrvo_ops.knn(q, r, 16)
    ts = []
    for _ in range(7):
        t0 = time.perf_counter(); fourdrvo_ops.knn(q, r, 16); ts.append(time.perf_counter() - t0)
    out.append(f"B={B} N={N}: {1e3 * statistics.median(ts):.2f} ms")
print(tree, "|", " ; ".join(out))
