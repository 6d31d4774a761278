"""Learning signal: 4 synthetic frame pairs with different known motions are overfitted in 200
CPU steps; the pose errors L_e and L_t (not the total loss, which the learnable s_e / s_t terms
can make negative) of the finest estimate must drop at least 10x."""
import time

import torch

from fourdrvo.model import FourDRVONet, get_backend

from test_model import small_config, synthetic_batch


def test_overfit_four_pairs_radar_only():
    torch.manual_seed(0)
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        # a slim network (same structure, fewer channels) keeps 200 CPU steps fast
        cfg = small_config(fusion="none", dropout=0.0, point_channels=(16, 32, 32, 48), branch_channels=8,
                           cv_mlp1=(64, 32, 32), cv_mlp2=(64, 32), embed_mlp=(64, 32, 32), refine_mlp=(64, 32),
                           pose_hidden=64, confidence_hidden=32)
        # custom fps / knn where this build has them (the reference serves the rest): the loop is op-bound
        model = FourDRVONet(cfg, get_backend("custom", fallback="reference")).train()
        batch = synthetic_batch(4, 64, images=False, seed=11)
        # four different motions: the network must tell the pairs apart (no constant answer fits)
        assert batch["t_gt"][:, 0].std() > 0.1 and batch["euler_gt"][:, 2].std() > 0.005
        opt = torch.optim.Adam(model.parameters(), lr=3e-3)
        sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=[150], gamma=0.2)
        hist_e, hist_t = [], []
        t0 = time.perf_counter()
        for _ in range(200):
            out = model(batch)
            losses = model.loss(out, batch)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            opt.step()
            sched.step()
            hist_e.append(losses["L_e_final"].item())
            hist_t.append(losses["L_t_final"].item())
        elapsed = time.perf_counter() - t0
    finally:
        torch.set_num_threads(n_threads)
    first_e, first_t = hist_e[0], hist_t[0]
    last_e, last_t = sum(hist_e[-5:]) / 5, sum(hist_t[-5:]) / 5
    msg = f"L_e {first_e:.4g} -> {last_e:.4g}, L_t {first_t:.4g} -> {last_t:.4g} in {elapsed:.1f} s"
    print(msg)
    assert last_e <= first_e / 10, msg
    assert last_t <= first_t / 10, msg
    # a constant prediction cannot do this well: the best constant's error is the spread of the targets
    const_t = (batch["t_gt"] - batch["t_gt"].mean(0)).norm(dim=-1).mean().item()
    assert last_t < const_t / 3, msg
