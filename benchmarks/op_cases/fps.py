"""FPS benchmark cases (issue sizes: radar and LiDAR scale) against the reference. The CPU peers
(torch_cluster, fpsample) are timed beside ours in cpu_peers.py."""
import fourdrvo_ops
from fourdrvo_ops import reference as R

from . import SCALES, Case, random_clouds


def cases(device, scales=SCALES):
    out = []
    if "radar" in scales:
        for B, N, k in [(8, 256, 128), (8, 512, 256)]:
            p = random_clouds(B, N, device, 0)
            out.append(Case("fps", f"B={B} N={N}->{k}", "radar",
                            {"ours": lambda p=p, k=k: fourdrvo_ops.furthest_point_sample(p, k),
                             "reference": lambda p=p, k=k: R.furthest_point_sample(p, k)}))
    if "large" in scales:
        for B, N, k in [(8, 16384, 1024), (1, 131072, 4096)]:
            p = random_clouds(B, N, device, 1)
            impls = {"ours": lambda p=p, k=k: fourdrvo_ops.furthest_point_sample(p, k)}
            if B * N * k <= 8 * 16384 * 1024:  # the Python-loop reference at 131072 x 4096 takes minutes
                impls["reference"] = lambda p=p, k=k: R.furthest_point_sample(p, k)
            out.append(Case("fps", f"B={B} N={N}->{k}", "large", impls, cpu=(B * N * k <= 8 * 16384 * 1024)))
    return out
