"""FPS benchmark cases (issue sizes: radar and LiDAR scale), with the CPU peers that are installed
side by side: torch_cluster's fps (flat points + batch vector) and fpsample's FPS (numpy, one cloud
per call). Peers are optional: a missing one simply has no row."""
import fourdrvo_ops
from fourdrvo_ops import reference as R

from . import SCALES, Case, flat_batch, installed_peer, random_clouds


def fps_peers(p, k, device):
    """Peer FPS implementations of ``k`` samples from every cloud of ``p`` (CPU only), each
    starting at point 0 like ours."""
    impls = {}
    if device != "cpu":
        return impls
    tc, fs = installed_peer("torch_cluster"), installed_peer("fpsample")
    if tc is not None:
        flat, batch = flat_batch(p)
        ratio = k / p.shape[1]
        impls["torch_cluster"] = lambda flat=flat, batch=batch, ratio=ratio: tc.fps(flat, batch, ratio=ratio,
                                                                                      random_start=False)
    if fs is not None:
        clouds = [c.numpy() for c in p.cpu()]  # converted once, outside the timed call
        impls["fpsample"] = lambda clouds=clouds, k=k: [fs.fps_sampling(c, k, start_idx=0) for c in clouds]
    return impls


def cases(device, scales=SCALES):
    out = []
    if "radar" in scales:
        for B, N, k in [(8, 256, 128), (8, 512, 256)]:
            p = random_clouds(B, N, device, 0)
            out.append(Case("fps", f"B={B} N={N}->{k}", "radar",
                            {"ours": lambda p=p, k=k: fourdrvo_ops.furthest_point_sample(p, k),
                             "reference": lambda p=p, k=k: R.furthest_point_sample(p, k),
                             **fps_peers(p, k, device)}))
    if "large" in scales:
        for B, N, k in [(8, 16384, 1024), (1, 131072, 4096)]:
            p = random_clouds(B, N, device, 1)
            impls = {"ours": lambda p=p, k=k: fourdrvo_ops.furthest_point_sample(p, k)}
            if B * N * k <= 8 * 16384 * 1024:  # the Python-loop reference at 131072 x 4096 takes minutes
                impls["reference"] = lambda p=p, k=k: R.furthest_point_sample(p, k)
            impls.update(fps_peers(p, k, device))
            out.append(Case("fps", f"B={B} N={N}->{k}", "large", impls, cpu=(B * N * k <= 8 * 16384 * 1024)))
    return out
