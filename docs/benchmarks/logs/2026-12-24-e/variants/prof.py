import torch, fourdrvo_ops  # noqa
dev = torch.device("cuda")
g = torch.Generator(device=dev).manual_seed(0)
shapes = [(100, 134), (50, 67), (25, 34), (13, 17)]
B, Q, H, P, D = 8, 10000, 8, 4, 32
ss = torch.tensor(shapes, device=dev, dtype=torch.long)
lsi = torch.cat([ss.new_zeros(1), (ss[:, 0] * ss[:, 1]).cumsum(0)[:-1]])
S = int((ss[:, 0] * ss[:, 1]).sum())
value = torch.randn(B, S, H, D, device=dev, generator=g)
loc = torch.rand(B, Q, H, 4, P, 2, device=dev, generator=g)
w = torch.rand(B, Q, H, 4, P, device=dev, generator=g).softmax(-1)
go = torch.randn(B, Q, H * D, device=dev, generator=g)
o = torch.ops.fourdrvo.deform_sample.default(value, ss, lsi, loc, w)
r = torch.ops.fourdrvo._deform_sample_backward.default(go, value, ss, lsi, loc, w, False)
torch.cuda.synchronize()
