"""BatchNorm folding (``fourdrvo.model.fold_batchnorm``): the folded inference copy gives the eval
model's outputs (random BatchNorm statistics and affines, every ablation that changes what is
folded, the bundled trained weights), dispatches fewer ops with no BatchNorm left, leaves the
original untouched, refuses what it cannot do (training mode, twice, ``train()``, checkpoints),
and is what the ``Predictor`` runs by default. CUDA and ``torch.compile(fullgraph=True)`` too."""
import collections
import os

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from fourdrvo.inference import Predictor, load_predictor
from fourdrvo.model import FourDRVONet, fold_batchnorm, get_backend, is_folded, load_checkpoint, save_checkpoint
from fourdrvo.model.radar_pointnet import RadarSetAbstraction
from helpers import skip_without_cuda
from test_model import camera, small_config, synthetic_batch

HW = (64, 96)
N = 64
OUTPUTS = ("euler", "t", "T", "confidence", "confidence_xyz")
WEIGHTS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                       "fourdrvo", "assets", "weights", "4drvo-net-synthetic.safetensors")
RTOL = 1e-5  # relative to the largest magnitude of each output

CONFIGS = {
    "default": {},
    "fusion_none": {"fusion": "none"},
    "fusion_concat": {"fusion": "concat"},
    "fusion_transformer": {"fusion": "transformer"},
    "unified_mlp": {"point_encoder": "unified_mlp"},
    "no_confidence": {"use_confidence": False},
    "no_velocity": {"velocity_guidance": False},
    "refine0": {"refinement_levels": 0},
    "no_refine_ec": {"refine_embedding_and_confidence": False},
}


pytestmark = pytest.mark.usefixtures("one_thread")


def _bns(model):
    return [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]


@torch.no_grad()
def randomise_batchnorms(model, seed=0):
    """Give every BatchNorm statistics and an affine far from the identity (negative scales too),
    so folding them is not a no-op."""
    g = torch.Generator().manual_seed(seed)
    for bn in _bns(model):
        c = bn.num_features
        sign = torch.where(torch.rand(c, generator=g) < 0.2, -1.0, 1.0)
        bn.running_mean.copy_(0.3 * torch.randn(c, generator=g))
        bn.running_var.copy_(0.3 + 2.0 * torch.rand(c, generator=g))
        bn.weight.copy_(sign * (0.5 + torch.rand(c, generator=g)))
        bn.bias.copy_(0.2 * torch.randn(c, generator=g))
    return model


def make_model(cfg_kw=None, backend="reference", seed=0, randomise=True):
    torch.manual_seed(seed)
    model = FourDRVONet(small_config(num_points=N, image_size=HW, **(cfg_kw or {})), backend)
    if randomise:
        randomise_batchnorms(model, seed)
    return model.eval()


def batch_for(cfg, B=2, seed=3, device="cpu"):
    b = synthetic_batch(B, cfg.num_points, hw=tuple(cfg.image_size), seed=seed, images=cfg.uses_images)
    return {k: v.to(device) for k, v in b.items()}


def run(model, batch):
    with torch.inference_mode():
        return model(batch)


def max_rel_err(ref, got):
    """``max |got - ref| / max |ref|`` (the scale floored at 1e-6: ``confidence`` may be all ones)."""
    return ((got.double() - ref.double()).abs().max() / ref.double().abs().max().clamp_min(1e-6)).item()


def assert_outputs_close(ref, got, rtol=RTOL):
    assert set(got) >= set(OUTPUTS)
    for k in OUTPUTS:
        assert got[k].shape == ref[k].shape and got[k].dtype == ref[k].dtype, k
        assert torch.isfinite(got[k]).all(), k
        err = max_rel_err(ref[k], got[k])
        assert err <= rtol, f"{k}: max error {err:.3g} x max|ref| (tolerance {rtol:g})"


def state_copy(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def assert_state_equal(model, saved):
    now = model.state_dict()
    assert list(now) == list(saved)
    for k, v in saved.items():
        assert now[k].dtype == v.dtype and now[k].shape == v.shape, k
        assert torch.equal(now[k].reshape(-1).view(torch.uint8), v.reshape(-1).view(torch.uint8)), k  # bitwise


class OpCounter(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops[str(func.overloadpacket)] += 1
        return func(*args, **(kwargs or {}))


def count_ops(model, batch):
    counter = OpCounter()
    with torch.inference_mode(), counter:
        model(batch)
    return counter.ops


# ------------------------------------------------------------------------------------------------
# outputs: folded == unfolded eval model
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(CONFIGS))
def test_folded_matches_unfolded_random_batchnorms(name):
    model = make_model(CONFIGS[name])
    b = batch_for(model.cfg)
    ref = run(model, b)
    folded = fold_batchnorm(model)
    assert is_folded(folded) and not is_folded(model)
    assert_outputs_close(ref, run(folded, b))
    # the random BatchNorms matter: the same network with identity-like BatchNorms differs by far
    # more than the tolerance (so the comparison above would see a BatchNorm that was dropped)
    plain = make_model(CONFIGS[name], randomise=False)  # same seed: the same weights, fresh BatchNorms
    bn_keys = {k for k in model.state_dict() if any(s in k for s in ("running_", "num_batches"))}
    bn_keys |= {f"{n}.{p}" for n, m in model.named_modules()
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for p in ("weight", "bias")}
    ps = plain.state_dict()
    assert all(torch.equal(v, ps[k]) for k, v in model.state_dict().items() if k not in bn_keys)
    other = run(plain, b)
    keys = ["euler", "t"] + (["confidence"] if model.cfg.use_confidence else [])
    for k in keys:
        assert max_rel_err(ref[k], other[k]) > 1e3 * RTOL, k


def test_folded_matches_unfolded_custom_backend():
    """The fused cost-volume first layers through the compiled ``cost_volume_preact`` (custom ops,
    reference for any op this build lacks) with the folded weights."""
    model = make_model(backend=get_backend("custom", fallback="reference"), seed=1)
    b = batch_for(model.cfg, seed=5)
    ref = run(model, b)
    assert_outputs_close(ref, run(fold_batchnorm(model), b))


MISFOLD_BNS = ["point_encoder.levels.0.embed_s.bn", "point_encoder.levels.0.embed_v.bn",  # merged branches
               "point_encoder.levels.0.embed_p.bn", "cost_volume.bn1", "cost_volume.bn_s1",  # fused first layers
               "cost_volume.bn_s2", "image_encoder.stem.1", "image_encoder.stages.0.0.bn2",   # convolutions
               "image_encoder.stages.0.0.short.1"]


@pytest.mark.parametrize("mode", ["mean_dropped", "channels_shifted"])
@pytest.mark.parametrize("bn_name", MISFOLD_BNS)
def test_comparison_detects_a_misfolded_batchnorm(bn_name, mode):
    """The tolerance is tight enough to fail a folding bug in one BatchNorm of each kind that is
    folded: its mean term left out, or its channels off by one (a wrong slice)."""
    model = make_model(seed=2)
    b = batch_for(model.cfg, seed=4)
    folded = fold_batchnorm(model)
    assert_outputs_close(run(model, b), run(folded, b))
    bn = model.get_submodule(bn_name)
    assert isinstance(bn, torch.nn.modules.batchnorm._BatchNorm)
    with torch.no_grad():
        if mode == "mean_dropped":
            bn.running_mean.zero_()
        else:
            for t in (bn.running_mean, bn.running_var, bn.weight, bn.bias):
                t.copy_(t.roll(1))
    with pytest.raises(AssertionError, match="max error"):
        assert_outputs_close(run(model, b), run(folded, b))


def test_bundled_weights_folded_matches_unfolded():
    model, _ = load_checkpoint(WEIGHTS, backend=get_backend("custom", fallback="reference"))
    model.eval()
    cfg = model.cfg
    assert tuple(cfg.image_size) == (400, 640) and cfg.num_points == 256
    b = batch_for(cfg, B=1, seed=11)
    ref = run(model, b)
    folded = fold_batchnorm(model)
    assert not _bns(folded)
    assert_outputs_close(ref, run(folded, b))


# ------------------------------------------------------------------------------------------------
# structure: no BatchNorm left, fewer ops, the original untouched, inplace
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["default", "unified_mlp", "fusion_none"])
def test_folded_has_no_batchnorm_and_fewer_ops(name):
    model = make_model(CONFIGS[name])
    n_bn = len(_bns(model))
    assert n_bn > 0
    folded = fold_batchnorm(model)
    assert not _bns(folded)
    assert len(_bns(model)) == n_bn
    # the S / V / P branches are one block-diagonal layer (already one layer in the unified MLP)
    for lvl in folded.point_encoder.levels:
        assert isinstance(lvl, RadarSetAbstraction) and lvl.unified
        assert not any(hasattr(lvl, a) for a in ("embed_s", "embed_v", "embed_p"))
        assert lvl.embed.linear.in_features == 5 and lvl.embed.bn is None
    assert all(not p.requires_grad for p in folded.parameters())
    assert all(p.requires_grad for p in model.parameters())
    b = batch_for(model.cfg)
    ops_ref, ops_fold = count_ops(model, b), count_ops(folded, b)
    assert ops_ref["aten.batch_norm"] == n_bn
    assert not [k for k in ops_fold if "norm" in k], ops_fold
    # at least one op per BatchNorm gone (plus the reshapes around them and the branch cats)
    assert sum(ops_fold.values()) <= sum(ops_ref.values()) - n_bn


def test_fold_leaves_original_bitwise_unchanged():
    model = make_model(seed=3)
    b = batch_for(model.cfg, seed=6)
    ref = run(model, b)
    saved = state_copy(model)
    params = {n: p for n, p in model.named_parameters()}
    folded = fold_batchnorm(model)
    assert folded is not model
    assert_state_equal(model, saved)
    assert {n: p for n, p in model.named_parameters()} == params  # same Parameter objects
    # no storage shared with the copy (folding writes into the copy's weights)
    ptrs = {t.untyped_storage().data_ptr() for t in model.state_dict().values()}
    assert not ptrs & {t.untyped_storage().data_ptr() for t in folded.state_dict().values()}
    assert not model.training and not is_folded(model)
    out = run(model, b)
    for k in ref:
        assert torch.equal(ref[k], out[k]), k
    # the original can still be trained and folded again
    model.train()
    model.eval()
    assert_outputs_close(ref, run(fold_batchnorm(model), b))


def test_fold_inplace_returns_same_object():
    model = make_model(seed=4)
    b = batch_for(model.cfg, seed=7)
    ref = run(model, b)
    out = fold_batchnorm(model, inplace=True)
    assert out is model and is_folded(model) and not _bns(model)
    assert_outputs_close(ref, run(model, b))


# ------------------------------------------------------------------------------------------------
# errors
# ------------------------------------------------------------------------------------------------
def test_fold_refuses_training_mode():
    model = make_model().train()
    saved = state_copy(model)
    with pytest.raises(ValueError, match="training mode"):
        fold_batchnorm(model)
    with pytest.raises(ValueError, match="training mode"):
        fold_batchnorm(model, inplace=True)
    assert_state_equal(model, saved)
    assert not is_folded(model) and len(_bns(model)) > 0


def test_fold_twice_refused():
    folded = fold_batchnorm(make_model())
    with pytest.raises(ValueError, match="already folded"):
        fold_batchnorm(folded)
    with pytest.raises(ValueError, match="already folded"):
        fold_batchnorm(folded, inplace=True)
    inplace = fold_batchnorm(make_model(), inplace=True)
    with pytest.raises(ValueError, match="already folded"):
        fold_batchnorm(inplace)


def test_folded_train_refused_eval_allowed():
    folded = fold_batchnorm(make_model())
    flags = [m.training for m in folded.modules()]
    with pytest.raises(RuntimeError, match="folded.*cannot be trained"):
        folded.train()
    with pytest.raises(RuntimeError, match="folded"):
        folded.train(True)
    assert not folded.training
    assert [m.training for m in folded.modules()] == flags  # the refused call changed no module
    assert folded.eval() is folded and folded.train(False) is folded


def test_folded_copy_is_entirely_in_eval_mode():
    folded = fold_batchnorm(make_model())
    assert not folded.training
    in_training = [n for n, m in folded.named_modules() if m.training]
    assert not in_training, f"submodules of the eval copy in training mode: {in_training}"


def test_save_checkpoint_refuses_folded(tmp_path):
    model = make_model()
    folded = fold_batchnorm(model)
    path = tmp_path / "folded.safetensors"
    with pytest.raises(ValueError, match="folded.*save the original"):
        save_checkpoint(folded, str(path))
    assert not os.listdir(tmp_path)  # nothing (not even a temporary file) written
    save_checkpoint(model, str(path))  # the original still saves
    assert path.exists()


# ------------------------------------------------------------------------------------------------
# Predictor
# ------------------------------------------------------------------------------------------------
def _frames(cfg, n=3, seed=8):
    b = synthetic_batch(n, cfg.num_points + 16, hw=(80, 128), seed=seed)  # resampled and resized
    K, T = camera((80, 128), 1)
    return [{"points": b["pc1"][i].numpy(),
             "image": (b["img1"][i].permute(1, 2, 0).numpy() * 255).astype(np.uint8),
             "K": K[0].numpy(), "T_cam_radar": T[0].numpy()} for i in range(n)]


def test_predictor_folds_by_default_and_matches_unfolded():
    model = make_model(seed=5)
    saved = state_copy(model)
    p_fold = Predictor(model)
    p_plain = Predictor(model, fold_bn=False)
    assert p_plain.model is model and not is_folded(model) and len(_bns(model)) > 0
    assert p_fold.model is not model and is_folded(p_fold.model) and not _bns(p_fold.model)
    assert_state_equal(model, saved)
    frames = _frames(model.cfg)
    for a, c in ((0, 1), (1, 2)):
        T_f, conf_f = p_fold.predict_pair(frames[a], frames[c])
        T_p, conf_p = p_plain.predict_pair(frames[a], frames[c])
        assert T_f.shape == (4, 4) and T_f.dtype == np.float64 and conf_f.shape == conf_p.shape
        assert np.abs(T_f - T_p).max() <= RTOL * max(1.0, np.abs(T_p).max())
        assert np.abs(conf_f - conf_p).max() <= RTOL * np.abs(conf_p).max()
    assert np.allclose(p_fold.run_sequence(frames), p_plain.run_sequence(frames), rtol=0, atol=1e-5)
    assert_state_equal(model, saved)
    assert not is_folded(model) and len(_bns(model)) > 0
    # an already folded model is used as it is (not folded again)
    assert Predictor(p_fold.model).model is p_fold.model


def test_predictor_from_training_mode_model():
    """The Predictor switches the model to eval before folding (fold refuses training mode)."""
    model = make_model(seed=6).train()
    saved = state_copy(model)
    pred = Predictor(model)
    assert is_folded(pred.model) and not pred.model.training
    assert_state_equal(model, saved)
    pred.predict_pair(*_frames(model.cfg, 2))


@pytest.mark.parametrize("which", ["random_batchnorms", "bundled"])
def test_load_predictor_fold_bn(tmp_path, which):
    if which == "bundled":
        wpath = WEIGHTS
    else:
        wpath, _ = save_checkpoint(make_model(seed=7), str(tmp_path / "m.safetensors"))
    p_fold, p_plain = load_predictor(wpath), load_predictor(wpath, fold_bn=False)
    assert is_folded(p_fold.model) and not _bns(p_fold.model)
    assert not is_folded(p_plain.model) and _bns(p_plain.model)
    frames = _frames(p_plain.cfg, 2, seed=9)
    T_f, c_f = p_fold.predict_pair(*frames)
    T_p, c_p = p_plain.predict_pair(*frames)
    assert np.abs(T_f - T_p).max() <= RTOL and np.abs(c_f - c_p).max() <= RTOL * np.abs(c_p).max()


# ------------------------------------------------------------------------------------------------
# torch.compile
# ------------------------------------------------------------------------------------------------
def test_compile_fullgraph_folded_matches_eager():
    be = get_backend("custom")
    assert not be.missing_ops(), f"fourdrvo_ops lacks {be.missing_ops()}"
    folded = fold_batchnorm(make_model(backend=be, seed=8))
    b = batch_for(folded.cfg, seed=10)
    with torch.no_grad():
        eager = folded(b)
        torch._dynamo.reset()
        compiled = torch.compile(folded, fullgraph=True, backend="aot_eager")(b)
    assert_outputs_close(eager, compiled, rtol=1e-4)


# ------------------------------------------------------------------------------------------------
# CUDA (run on the GPU machine; skipped where no GPU is visible)
# ------------------------------------------------------------------------------------------------
@pytest.mark.cuda
@pytest.mark.parametrize("name", ["default", "unified_mlp", "fusion_none"])
def test_cuda_folded_matches_unfolded(name, full_fp32):
    # full float32: TF32 would differ by ~1e-3 relative per op (image-stem gradients by a few percent)
    model = make_model(CONFIGS[name], backend=get_backend("custom", fallback="reference"), seed=9).cuda()
    b = batch_for(model.cfg, seed=12, device="cuda")
    saved = state_copy(model)
    ref = run(model, b)
    folded = fold_batchnorm(model)
    assert all(p.is_cuda for p in folded.parameters()) and not _bns(folded)
    assert_state_equal(model, saved)
    assert_outputs_close(ref, run(folded, b), rtol=1e-4)
    # folding on the CPU and moving the copy gives the same network
    moved = fold_batchnorm(model.cpu()).cuda()
    assert_outputs_close(ref, run(moved, b), rtol=1e-4)
