"""4DRVO-Net model: shapes through every level, forward/backward, backend parity, composition
algebra, Euler round trips, robustness (no NaN/Inf), checkpoints, predictor, torch.compile."""
import json
import math
import os

import numpy as np
import pytest
import torch

import fourdrvo_ops
from fourdrvo.geometry import (euler_to_matrix, invert_pose, matrix_to_euler, matrix_to_euler_traceable,
                               pose_from_euler_t, transform_points)
from fourdrvo.inference import load_predictor
from fourdrvo.model import (CheckpointMismatchError, FourDRVONet, ModelConfig, get_backend, load_checkpoint,
                            save_checkpoint)
from fourdrvo.model.backend import OP_NAMES
from fourdrvo.model.confidence import PointConfidence, velocity_features
from fourdrvo.model.fusion import project_to_level
from fourdrvo.model.image_pyramid import feature_map_sizes
from fourdrvo.model.refinement import compose_residual, warp_points
from helpers import skip_without_cuda

SMALL_HW = (40, 64)
T_CAM_RADAR_R = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # radar x-fwd -> camera z


pytestmark = pytest.mark.usefixtures("one_thread")


def small_config(**kw) -> ModelConfig:
    base = dict(num_points=64, image_size=SMALL_HW)
    base.update(kw)
    return ModelConfig(**base)


def camera(hw, B):
    H, W = hw
    f = 0.8 * W
    K = torch.tensor([[f, 0.0, W / 2.0], [0.0, f, H / 2.0], [0.0, 0.0, 1.0]]).repeat(B, 1, 1)
    T = torch.eye(4).repeat(B, 1, 1)
    T[:, :3, :3] = T_CAM_RADAR_R
    T[:, :3, 3] = torch.tensor([0.0, 0.3, -0.2])
    return K, T


def _scene(g, M):
    """A static structured scene in frame k (radar frame): two walls, a facade, poles."""
    kind = torch.randint(0, 4, (M,), generator=g)
    u = torch.rand(M, generator=g)
    z = torch.rand(M, generator=g) * 3.0 - 1.0
    x = 4.0 + 36.0 * u
    y = torch.where(kind == 0, torch.full_like(u, 6.0), torch.full_like(u, -7.0))
    y = torch.where(kind == 2, -7.0 + 13.0 * torch.rand(M, generator=g), y)
    x = torch.where(kind == 2, torch.full_like(u, 38.0), x)
    poles = torch.tensor([[10.0, 3.0], [18.0, -4.0], [27.0, 2.0], [33.0, -2.5]])
    pick = torch.randint(0, 4, (M,), generator=g)
    x = torch.where(kind == 3, poles[pick, 0] + 0.1 * torch.randn(M, generator=g), x)
    y = torch.where(kind == 3, poles[pick, 1] + 0.1 * torch.randn(M, generator=g), y)
    rcs = (kind.float() * 7.0 - 10.0) + torch.randn(M, generator=g)
    return torch.stack([x, y, z], -1), rcs


def synthetic_batch(B=2, N=64, hw=SMALL_HW, seed=0, images=True):
    """B frame pairs of a static scene with a known rigid motion T_{k<-k+1} per pair."""
    g = torch.Generator().manual_seed(seed)
    pcs1, pcs2, eul, tr = [], [], [], []
    for _ in range(B):
        xyz, rcs = _scene(g, 4 * N)
        e = (torch.rand(3, generator=g) - 0.5) * torch.tensor([0.01, 0.01, 0.08])
        t = torch.tensor([0.3, 0.0, 0.0]) + (torch.rand(3, generator=g) - 0.5) * torch.tensor([1.2, 0.3, 0.05])
        T = pose_from_euler_t(e, t)
        v_ego = t / 0.1
        i1 = torch.randperm(4 * N, generator=g)[:N]
        i2 = torch.randperm(4 * N, generator=g)[:N]
        p1 = xyz[i1]
        p2 = transform_points(invert_pose(T), xyz[i2])  # the same scene seen from frame k+1
        vr1 = -(p1 @ v_ego) / p1.norm(dim=-1)
        vr2 = -(p2 @ (T[:3, :3].T @ v_ego)) / p2.norm(dim=-1)
        pcs1.append(torch.cat([p1, vr1[:, None], rcs[i1, None]], -1))
        pcs2.append(torch.cat([p2, vr2[:, None], rcs[i2, None]], -1))
        eul.append(e)
        tr.append(t)
    euler, t = torch.stack(eul), torch.stack(tr)
    batch = {"pc1": torch.stack(pcs1), "pc2": torch.stack(pcs2), "euler_gt": euler, "t_gt": t,
             "T_gt": pose_from_euler_t(euler, t)}
    if images:
        H, W = hw
        yy, xx = torch.meshgrid(torch.linspace(0, 1, H), torch.linspace(0, 1, W), indexing="ij")
        tex = lambda s: (0.5 + 0.5 * torch.sin(20 * xx + s) * torch.cos(13 * yy - s)).expand(B, 3, H, W).clone()
        batch.update(img1=tex(0.0), img2=tex(0.4))
        batch["K"], batch["T_cam_radar"] = camera(hw, B)
    return batch


def _finite(out):
    return all(torch.isfinite(v).all() for v in out.values())


ABLATIONS = {
    "full": {},
    "unified_mlp": {"point_encoder": "unified_mlp"},
    "no_confidence": {"use_confidence": False},
    "no_velocity": {"velocity_guidance": False},
    "concat": {"fusion": "concat"},
    "transformer": {"fusion": "transformer"},
    "radar_only": {"fusion": "none"},
    "refine0": {"refinement_levels": 0},
    "refine1": {"refinement_levels": 1},
    "refine2": {"refinement_levels": 2},
    "no_refine_ec": {"refine_embedding_and_confidence": False},
}


# ------------------------------------------------------------------------------------------------
# shapes, dtypes, forward / backward
# ------------------------------------------------------------------------------------------------
def test_encoder_shapes_every_level():
    cfg = small_config()
    model = FourDRVONet(cfg, "reference")
    b = synthetic_batch(2, 64)
    xs, fs = model.point_encoder(model.ops, b["pc1"])
    fmaps = model.image_encoder(b["img1"])
    sizes = feature_map_sizes(SMALL_HW)
    assert sizes == [(10, 16), (5, 8), (3, 4), (2, 2)]
    assert feature_map_sizes((400, 640)) == [(100, 160), (50, 80), (25, 40), (13, 20)]
    for lvl in range(4):
        n = 64 // 2 ** (lvl + 1)
        assert xs[lvl].shape == (2, n, 5) and xs[lvl].dtype == torch.float32
        assert fs[lvl].shape == (2, n, cfg.point_channels[lvl]) and fs[lvl].dtype == torch.float32
        assert fmaps[lvl].shape == (2, cfg.image_channels[lvl]) + sizes[lvl]
        fused = model.fusion[str(lvl + 1)](model.ops, xs[lvl][..., :3], fs[lvl], fmaps[lvl], b["K"], b["T_cam_radar"], SMALL_HW)
        assert fused.shape == (2, n, cfg.fused_channels[lvl])
    # sampled points are real input points with their own v_r and RCS
    p = b["pc1"][0]
    for lvl in range(4):
        d = (xs[lvl][0][:, None, :] - p[None]).abs().sum(-1).min(1).values
        assert torch.all(d == 0)


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_forward_shapes_all_ablations(name):
    cfg = small_config(**ABLATIONS[name])
    model = FourDRVONet(cfg, "reference").eval()
    b = synthetic_batch(2, 64, images=cfg.uses_images)
    with torch.no_grad():
        out = model(b)
    L = cfg.refinement_levels + 1
    assert cfg.estimate_levels == tuple(range(4, 4 - L, -1))
    assert out["euler"].shape == (2, L, 3) and out["t"].shape == (2, L, 3)
    assert out["T"].shape == (2, 4, 4) and out["euler"].dtype == torch.float32
    finest = cfg.estimate_levels[-1]
    assert out["confidence"].shape == (2, 64 // 2 ** finest)
    assert out["confidence_xyz"].shape == (2, 64 // 2 ** finest, 3)
    assert _finite(out)
    if cfg.use_confidence:
        assert ((out["confidence"] > 0) & (out["confidence"] < 1)).all()
    else:
        assert torch.equal(out["confidence"], torch.ones_like(out["confidence"]))
    # the final T is the finest estimate
    assert torch.allclose(out["T"][:, :3, 3], out["t"][:, -1])
    assert torch.allclose(out["T"][:, :3, :3], euler_to_matrix(out["euler"][:, -1]), atol=1e-5)


def test_forward_backward_fused_b2():
    cfg = small_config(dropout=0.0)
    model = FourDRVONet(cfg, "reference").train()
    b = synthetic_batch(2, 64)
    out = model(b)
    losses = model.loss(out, b)
    assert losses["L_e"].shape == (4,) and losses["L_t"].shape == (4,)
    losses["loss"].backward()
    named = list(model.named_parameters())
    no_grad = [n for n, p in named if p.grad is None]
    assert not no_grad, f"parameters without gradient: {no_grad[:5]}"
    assert all(torch.isfinite(p.grad).all() for _, p in named)
    zero = [n for n, p in named if p.grad.abs().sum() == 0]
    assert not zero, f"parameters with an all-zero gradient: {zero[:8]}"
    # the camera branch carries gradient (fusion is not a dead end)
    assert model.image_encoder.stem[0].weight.grad.abs().sum() > 0
    assert model.criterion.s_e.grad is not None and model.criterion.s_t.grad is not None


@pytest.mark.parametrize("name", [n for n in ABLATIONS if n != "full"])
def test_every_parameter_is_trained_in_every_ablation(name):
    """No dead parameters: each module built for an ablation receives a (finite, non-zero) gradient."""
    cfg = small_config(dropout=0.0, **ABLATIONS[name])
    model = FourDRVONet(cfg, "reference").train()
    b = synthetic_batch(2, 64, seed=9, images=cfg.uses_images)
    model.loss(model(b), b)["loss"].backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not dead, f"{name}: parameters without gradient: {dead[:6]}"
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())
    if cfg.uses_images:
        assert sorted(model.fusion.keys()) == [str(lvl) for lvl in FourDRVONet.fused_levels(cfg)]


def test_loss_definition():
    cfg = small_config()
    model = FourDRVONet(cfg, "reference")
    assert model.criterion.s_e.item() == -2.5 and model.criterion.s_t.item() == 0.0
    B = 3
    e = torch.randn(B, 4, 3)
    t = torch.randn(B, 4, 3)
    batch = {"euler_gt": torch.randn(B, 3), "t_gt": torch.randn(B, 3)}
    got = model.loss({"euler": e, "t": t}, batch)
    Le = (batch["euler_gt"][:, None] - e).norm(dim=-1).mean(0)
    Lt = (batch["t_gt"][:, None] - t).norm(dim=-1).mean(0)
    per = Le * math.exp(2.5) - 2.5 + Lt
    assert torch.allclose(got["L_e"], Le, atol=1e-6) and torch.allclose(got["L_t"], Lt, atol=1e-6)
    assert torch.allclose(got["loss"], (torch.tensor([8.0, 4.0, 2.0, 1.0]) * per).sum(), rtol=1e-5)


# ------------------------------------------------------------------------------------------------
# backends
# ------------------------------------------------------------------------------------------------
def _parity(backend):
    cfg = small_config(dropout=0.0)
    torch.manual_seed(0)
    model = FourDRVONet(cfg, "reference").train()
    b = synthetic_batch(2, 64, seed=3)
    results = []
    for be in ("reference", backend):
        model.set_backend(be)
        model.zero_grad()
        out = model(b)
        model.loss(out, b)["loss"].backward()
        results.append((out, {n: p.grad.clone() for n, p in model.named_parameters()}))
    (o_ref, g_ref), (o_cus, g_cus) = results
    for k in o_ref:
        assert torch.allclose(o_ref[k], o_cus[k], rtol=1e-4, atol=1e-5), k
    for n in g_ref:
        assert torch.allclose(g_ref[n], g_cus[n], rtol=1e-3, atol=1e-5), n


def test_backend_parity_custom_with_reference_fallback():
    """Custom fps/knn (and whatever else this build exports) inside the model vs the reference."""
    be = get_backend("custom", fallback="reference")
    assert len(be.missing_ops()) < len(OP_NAMES)
    _parity(be)


def test_backend_parity_custom_strict():
    be = get_backend("custom")
    assert not be.missing_ops(), f"fourdrvo_ops lacks {be.missing_ops()}"
    _parity(be)


@pytest.mark.parametrize("op", ["furthest_point_sample", "knn"])
def test_custom_sampling_ops_match_reference_at_model_sizes(op):
    b = synthetic_batch(2, 256, images=False)
    xyz = b["pc1"][..., :3].contiguous()
    cus, ref = get_backend("custom"), get_backend("reference")
    if op == "furthest_point_sample":
        for k in (128, 64, 32, 16):
            assert torch.equal(cus.furthest_point_sample(xyz, k), ref.furthest_point_sample(xyz, k))
    else:
        q = xyz[:, :32].contiguous()
        for k in (4, 6, 16, 32):
            d1, i1 = cus.knn(q, xyz, k)
            d2, i2 = ref.knn(q, xyz, k)
            assert torch.equal(i1, i2) and torch.allclose(d1, d2)


def test_unknown_op_error_names_op():
    be = get_backend("custom")
    with pytest.raises(AttributeError, match="not_an_op"):
        be._op("not_an_op")
    with pytest.raises(ValueError, match="backend"):
        get_backend("cuda")


# ------------------------------------------------------------------------------------------------
# geometry / composition algebra
# ------------------------------------------------------------------------------------------------
def test_zero_residual_returns_input_pose_exactly():
    g = torch.Generator().manual_seed(1)
    R = euler_to_matrix(torch.rand(4, 3, generator=g) - 0.5)
    t = torch.randn(4, 3, generator=g)
    R2, t2 = compose_residual(torch.zeros(4, 3), torch.zeros(4, 3), R, t)
    assert torch.equal(R2, R) and torch.equal(t2, t)


def test_refinement_module_with_zero_head_keeps_pose_exactly():
    cfg = small_config(fusion="none")
    model = FourDRVONet(cfg, "reference").eval()
    for ref in model.refinement:
        for head in (ref.pose.rot, ref.pose.trans):
            torch.nn.init.zeros_(head[-1].weight)
            torch.nn.init.zeros_(head[-1].bias)
    b = synthetic_batch(2, 64, images=False)
    with torch.no_grad():
        out = model(b)
    R4 = euler_to_matrix(out["euler"][:, 0])
    assert torch.equal(out["T"][:, :3, :3], R4)
    assert torch.equal(out["t"][:, -1], out["t"][:, 0])


def test_residual_composition_is_left_multiplication():
    g = torch.Generator().manual_seed(2)
    e, de = torch.rand(3, 3, generator=g) - 0.5, 0.1 * (torch.rand(3, 3, generator=g) - 0.5)
    t, dt = torch.randn(3, 3, generator=g), torch.randn(3, 3, generator=g)
    R2, t2 = compose_residual(de, dt, euler_to_matrix(e), t)
    T_expected = pose_from_euler_t(de, dt) @ pose_from_euler_t(e, t)
    assert torch.allclose(R2, T_expected[:, :3, :3], atol=1e-6)
    assert torch.allclose(t2, T_expected[:, :3, 3], atol=1e-6)


def test_warp_with_known_pose_maps_pc2_onto_pc1():
    b = synthetic_batch(2, 64, images=False)
    # PC2 made from the *same* points as PC1: warping with the true T_{k<-k+1} recovers PC1
    p1 = b["pc1"][..., :3]
    p2 = transform_points(invert_pose(b["T_gt"]), p1)
    R, t = b["T_gt"][:, :3, :3], b["T_gt"][:, :3, 3]
    assert torch.allclose(warp_points(R, t, p2), p1, atol=1e-4)
    # and a wrong pose does not
    assert not torch.allclose(warp_points(R, -t, p2), p1, atol=1e-2)


def test_euler_round_trips():
    g = torch.Generator().manual_seed(3)
    e = (torch.rand(500, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([2 * math.pi, 0.99 * math.pi,
                                                                                       2 * math.pi], dtype=torch.float64)
    R = euler_to_matrix(e)
    e2 = matrix_to_euler_traceable(R)
    assert torch.allclose(e2, e, atol=1e-9)
    assert torch.allclose(e2, matrix_to_euler(R), atol=1e-12)
    assert torch.allclose(euler_to_matrix(e2), R, atol=1e-12)
    # float32 path, small inter-frame rotations as the network sees them
    e32 = (torch.rand(200, 3, generator=g) - 0.5) * 0.2
    assert torch.allclose(matrix_to_euler_traceable(euler_to_matrix(e32)), e32, atol=1e-6)
    # numpy agrees with torch
    assert np.allclose(matrix_to_euler(R.numpy()), e.numpy(), atol=1e-9)


def test_euler_gimbal_lock_and_gradients_finite():
    e = torch.tensor([[0.3, math.pi / 2, 0.2], [math.pi / 2, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64,
                     requires_grad=True)
    R = euler_to_matrix(e)
    out = matrix_to_euler_traceable(R)
    assert torch.isfinite(out).all()
    assert torch.allclose(euler_to_matrix(out), R, atol=1e-5)
    out.sum().backward()
    assert torch.isfinite(e.grad).all()


def test_projection_uses_level_scaled_intrinsics():
    K, T = camera(SMALL_HW, 1)
    # a point straight ahead projects to the principal point at every level
    xyz = torch.tensor([[[10.0, 0.0, 0.3]]])  # camera (x, y) = (-y, -z + 0.3) = (0, 0)
    for s in (4, 8, 16, 32):
        uv, valid = project_to_level(xyz, K, T, s, SMALL_HW, 0.1)
        assert torch.allclose(uv[0, 0], torch.tensor([32.0 / s, 20.0 / s]), atol=1e-5) and valid.item() == 1.0
    behind = torch.tensor([[[-5.0, 0.0, 0.0], [10.0, 50.0, 0.0]]])
    uv, valid = project_to_level(behind, K, T, 4, SMALL_HW, 0.1)
    assert valid.tolist() == [[0.0, 0.0]] and torch.isfinite(uv).all()


def test_velocity_features_use_cloud_median():
    v_cloud = torch.tensor([[1.0, -2.0, 3.0, -4.0, 5.0]])
    f = velocity_features(v_cloud[:, :2], v_cloud)
    assert torch.equal(f, torch.tensor([[[1.0, 2.0], [2.0, 1.0]]]))


@pytest.mark.parametrize("with_prior", [False, True])
def test_confidence_without_velocity_guidance_ignores_the_velocity(with_prior):
    torch.manual_seed(0)
    f, prior = torch.randn(2, 5, 8), torch.rand(2, 5, 1)
    vel_a, vel_b = torch.rand(2, 5, 2), 10 * torch.rand(2, 5, 2)
    guided = PointConfidence(8, 16, with_prior).eval()
    plain = PointConfidence(8, 16, with_prior, with_velocity=False).eval()
    args = (prior,) if with_prior else ()
    assert not torch.equal(guided(f, vel_a, *args), guided(f, vel_b, *args))
    assert torch.equal(plain(f, vel_a, *args), plain(f, vel_b, *args))
    assert plain.hidden.linear.in_features == guided.hidden.linear.in_features - 2


# ------------------------------------------------------------------------------------------------
# robustness: no NaN / Inf
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", ["behind_camera", "outside_image", "duplicated", "zero_velocity", "all_invisible"])
def test_no_nan_or_inf_on_degenerate_input(case):
    cfg = small_config(dropout=0.0)
    model = FourDRVONet(cfg, "reference").train()
    b = synthetic_batch(2, 64, seed=5)
    for key in ("pc1", "pc2"):
        pc = b[key]
        if case == "behind_camera":
            pc[:, ::2, 0] = -pc[:, ::2, 0]               # half the points behind the camera
            pc[:, 1::8, 0] = 0.0                          # and some exactly at depth ~0
        elif case == "outside_image":
            pc[:, ::2, 1] = pc[:, ::2, 1] * 50.0          # far to the side: outside the image
        elif case == "duplicated":
            pc[:] = pc[:, :1]                            # every point identical
        elif case == "zero_velocity":
            pc[..., 3] = 0.0
        elif case == "all_invisible":
            pc[..., 0] = -pc[..., 0].abs() - 1.0          # nothing in front of the camera
    out = model(b)
    assert _finite(out)
    model.loss(out, b)["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


# ------------------------------------------------------------------------------------------------
# config, checkpoints, predictor
# ------------------------------------------------------------------------------------------------
def test_config_round_trip_and_validation():
    cfg = ModelConfig(num_points=512, fusion="concat", refinement_levels=2)
    d = cfg.to_dict()
    assert ModelConfig.from_dict(json.loads(json.dumps(d))) == cfg
    assert ModelConfig().num_points == 256 and ModelConfig().image_size == (400, 640)
    with pytest.raises(ValueError, match="fusion"):
        ModelConfig(fusion="late")
    with pytest.raises(ValueError, match="refinement_levels"):
        ModelConfig(refinement_levels=4)
    with pytest.raises(ValueError, match="unknown"):
        ModelConfig.from_dict({"num_pointz": 3})


def test_paper_sizes_512_points_forward():
    cfg = ModelConfig(num_points=512, image_size=SMALL_HW, fusion="none")
    model = FourDRVONet(cfg, get_backend("custom", fallback="reference")).eval()
    with torch.no_grad():
        out = model(synthetic_batch(1, 512, images=False))
    assert out["confidence"].shape == (1, 256) and _finite(out)


def test_checkpoint_round_trip_and_mismatch(tmp_path):
    cfg = small_config()
    model = FourDRVONet(cfg, "reference").eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    wpath, mpath = save_checkpoint(model, str(tmp_path / "ckpt.safetensors"), extra={"epoch": 7})
    assert os.path.exists(wpath) and os.path.exists(mpath)
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")]
    loaded, meta = load_checkpoint(wpath, backend="reference")
    assert meta["extra"] == {"epoch": 7} and loaded.cfg == cfg
    b = synthetic_batch(1, 64)
    with torch.no_grad():
        assert torch.equal(model(b)["T"], loaded.eval()(b)["T"])
    other = FourDRVONet(small_config(fusion="concat"), "reference")
    with pytest.raises(CheckpointMismatchError, match="'fusion'"):
        load_checkpoint(wpath, model=other)
    # same config, tampered weights: the parameter is named
    from safetensors.torch import load_file, save_file
    state = load_file(wpath)
    state["pose_head.rot.0.weight"] = torch.zeros(3, 3)
    save_file(state, wpath)
    with pytest.raises(ValueError, match="SHA-256"):
        load_checkpoint(wpath)
    meta_d = json.load(open(mpath))
    import hashlib
    meta_d["weights_sha256"] = hashlib.sha256(open(wpath, "rb").read()).hexdigest()
    json.dump(meta_d, open(mpath, "w"))
    with pytest.raises(CheckpointMismatchError, match="pose_head.rot.0.weight"):
        load_checkpoint(wpath)


def test_predictor_pair_and_sequence(tmp_path):
    cfg = small_config()
    model = FourDRVONet(cfg, "reference").eval()
    wpath, _ = save_checkpoint(model, str(tmp_path / "m.safetensors"))
    pred = load_predictor(wpath, "cpu")
    b = synthetic_batch(3, 80, images=True, hw=(80, 128))  # other point count and image size: resampled / resized
    K, T = camera((80, 128), 1)
    frames = [{"points": b["pc1"][i].numpy(), "image": (b["img1"][i].permute(1, 2, 0).numpy() * 255).astype(np.uint8),
               "K": K[0].numpy(), "T_cam_radar": T[0].numpy()} for i in range(3)]
    T01, conf = pred.predict_pair(frames[0], frames[1])
    assert T01.shape == (4, 4) and T01.dtype == np.float64 and conf.shape == (32,)
    assert np.allclose(T01[:3, :3] @ T01[:3, :3].T, np.eye(3), atol=1e-9) and np.allclose(T01[3], [0, 0, 0, 1])
    T01b, _ = pred.predict_pair(frames[0], frames[1])
    assert np.array_equal(T01, T01b)  # deterministic preprocessing
    traj = pred.run_sequence(frames)
    assert traj.shape == (3, 4, 4) and np.array_equal(traj[0], np.eye(4))
    T12, _ = pred.predict_pair(frames[1], frames[2])
    assert np.allclose(traj[2], T01 @ T12, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# torch.compile
# ------------------------------------------------------------------------------------------------
def _compile_check(backend):
    cfg = small_config()
    model = FourDRVONet(cfg, backend).eval()
    b = synthetic_batch(2, 64)
    with torch.no_grad():
        eager = model(b)
        torch._dynamo.reset()
        compiled = torch.compile(model, fullgraph=True, backend="aot_eager")(b)
    for k in eager:
        assert torch.allclose(eager[k], compiled[k], rtol=1e-4, atol=1e-5), k


def test_compile_fullgraph_custom_backend():
    be = get_backend("custom")
    assert not be.missing_ops(), f"fourdrvo_ops lacks {be.missing_ops()}"
    _compile_check(be)


def test_compile_fullgraph_model_code_with_opaque_ops():
    """The model's own code (everything but the ops) traces with fullgraph=True: ops this build
    does not export are wrapped as opaque test-local custom ops around the reference."""
    from test_model_opaque import opaque_backend
    _compile_check(opaque_backend())


# ------------------------------------------------------------------------------------------------
# CUDA (run on the GPU machine; skipped where no GPU is visible)
# ------------------------------------------------------------------------------------------------
@pytest.mark.cuda
def test_cuda_forward_backward_matches_cpu(full_fp32):
    # full float32: TF32 would differ by ~1e-3 relative per op (image-stem gradients by a few percent)
    cfg = small_config(dropout=0.0)
    torch.manual_seed(0)
    model = FourDRVONet(cfg, get_backend("custom", fallback="reference")).train()
    b = synthetic_batch(2, 64, seed=4)
    out_cpu = model(b)
    model.loss(out_cpu, b)["loss"].backward()
    g_cpu = {n: p.grad.clone() for n, p in model.named_parameters()}
    model.zero_grad()
    model.cuda()
    bc = {k: v.cuda() for k, v in b.items()}
    out_gpu = model(bc)
    model.loss(out_gpu, bc)["loss"].backward()
    for k in out_cpu:
        assert torch.allclose(out_cpu[k], out_gpu[k].cpu(), rtol=1e-3, atol=1e-4), k
    for n, p in model.named_parameters():
        assert torch.allclose(g_cpu[n], p.grad.cpu(), rtol=1e-2, atol=1e-4), n


@pytest.mark.cuda
def test_cuda_graph_capture_of_whole_forward_matches_eager():
    skip_without_cuda()
    be = get_backend("custom")
    assert not be.missing_ops(), f"fourdrvo_ops lacks {be.missing_ops()}"
    model = FourDRVONet(small_config(), be).cuda().eval()
    static = {k: v.cuda() for k, v in synthetic_batch(2, 64, seed=6).items()}
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s), torch.inference_mode():
        for _ in range(2):
            model(static)
    torch.cuda.current_stream().wait_stream(s)
    graph = torch.cuda.CUDAGraph()
    with torch.inference_mode(), torch.cuda.graph(graph):
        out = model(static)
    new = synthetic_batch(2, 64, seed=7)
    for k in static:
        static[k].copy_(new[k])
    graph.replay()
    with torch.inference_mode():
        ref = model({k: v.cuda() for k, v in new.items()})
    for k in ref:
        assert torch.allclose(out[k], ref[k], rtol=1e-4, atol=1e-5), k


def test_bf16_autocast_forward_backward():
    """Training under bf16 autocast (fourdrvo.train.loop on CUDA): op inputs keep one dtype, poses stay float32."""
    cfg = small_config(dropout=0.0)
    model = FourDRVONet(cfg, "reference").train()
    b = synthetic_batch(2, 64, seed=8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(b)
    assert out["T"].dtype == torch.float32 and out["euler"].dtype == torch.float32 and _finite(out)
    terms = model.loss({k: v.float() for k, v in out.items()}, b)
    terms["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    model.eval()
    with torch.no_grad():
        ref = model(b)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model(b)
    assert torch.allclose(low["t"], ref["t"], atol=5e-3)


def test_predictor_evaluator_protocol(tmp_path):
    """name / reset() / predict(seq, k, init) as fourdrvo.eval.pipeline calls them."""
    from types import SimpleNamespace
    cfg = small_config()
    wpath, _ = save_checkpoint(FourDRVONet(cfg, "reference").eval(), str(tmp_path / "m.safetensors"))
    pred = load_predictor(wpath, "cpu")
    b = synthetic_batch(3, 64)
    K, T = camera(SMALL_HW, 1)
    imgs = [(b["img1"][i].permute(1, 2, 0).numpy() * 255).astype(np.uint8) for i in range(3)]
    seq = SimpleNamespace(name="s0", frames=[b["pc1"][i].numpy() for i in range(3)], images=imgs,
                          K=K[0].numpy(), T_cam_radar=T[0].numpy())
    assert isinstance(pred.name, str) and pred.name
    pred.reset()
    p0 = pred.predict(seq, 0, np.eye(4))
    p1 = pred.predict(seq, 1, np.eye(4))
    assert p0.T.shape == (4, 4) and p0.confidence.shape == (32,) and p0.points.shape == (32, 3)
    frames = [{"points": seq.frames[i], "image": imgs[i], "K": seq.K, "T_cam_radar": seq.T_cam_radar} for i in range(3)]
    T01, conf = pred.predict_pair(frames[0], frames[1])
    assert np.array_equal(p0.T, T01) and np.array_equal(p0.confidence, conf)
    assert not np.array_equal(p0.T, p1.T)
    pred.reset()
    assert not pred._cache
    radar_only = SimpleNamespace(name="s1", frames=seq.frames, images=None, K=None, T_cam_radar=None)
    with pytest.raises(ValueError, match="images"):
        pred.predict(radar_only, 0, np.eye(4))
