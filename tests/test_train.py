"""fourdrvo train: resume equivalence, DDP on gloo, checkpoint safety."""
import json
import math
import os
import subprocess
import sys

import pytest
import torch

from fourdrvo.data.synthetic.generate import SynthConfig, generate_dataset
from fourdrvo.train.config import TrainConfig, apply_overrides
from fourdrvo.train.loop import train
from fourdrvo.train.state import find_checkpoint

# A small radar-only model keeps these CPU tests fast; the loop is the same for every config.
SMALL = {"fusion": "none", "num_points": 64, "point_channels": [16, 16, 24, 32], "branch_channels": 8,
         "k_group": 8, "cv_mlp1": [32, 16, 16], "cv_mlp2": [32, 16], "cv_nsample_q_initial": 8,
         "embed_mlp": [32, 16, 16], "refine_mlp": [32, 16], "pose_hidden": 32, "confidence_hidden": 16, "dropout": 0.0}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("trainset")
    generate_dataset(str(out), SynthConfig(n_clips=2, n_frames=10, seed=5, image_size=(320, 200)), progress=False)
    return str(out)


def _cfg(data_dir, out, **kw):
    d = dict(data=data_dir, out=str(out), epochs=3, batch_size=4, workers=0, seed=3, device="cpu",
             backend="custom", lr_step=2, max_steps_per_epoch=2, max_val_pairs=4, progress=False,
             val_split="test", model=dict(SMALL))
    d.update(kw)
    return TrainConfig.from_dict(d)


def _log(run_dir):
    return [json.loads(line) for line in open(os.path.join(run_dir, "log.jsonl"))]


def test_resume_continues_exactly(data_dir, tmp_path):
    full = train(_cfg(data_dir, tmp_path / "full"))
    part = train(_cfg(data_dir, tmp_path / "part", epochs=1))
    assert len(part["history"]) == 1
    resumed = train(_cfg(data_dir, tmp_path / "part"), resume=str(tmp_path / "part"))
    a = [r["train_loss"] for r in _log(full["run_dir"])]
    b = [r["train_loss"] for r in _log(resumed["run_dir"])]
    assert len(a) == len(b) == 3
    assert a == b  # bit-identical floats: same data order, RNG, optimizer and scheduler state
    sa, sb = full["model"].state_dict(), resumed["model"].state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert _log(full["run_dir"])[-1]["lr"] == pytest.approx(1e-4)  # decayed x0.1 after 2 epochs


def test_checkpoint_files_and_best(data_dir, tmp_path):
    res = train(_cfg(data_dir, tmp_path / "r", epochs=2))
    ck = os.path.join(res["run_dir"], "checkpoints")
    for e in (1, 2):
        for suffix in (".safetensors", ".json", ".state.pt"):
            assert os.path.isfile(os.path.join(ck, f"epoch_{e:03d}{suffix}"))
    best = json.load(open(os.path.join(ck, "best.json")))
    assert best["epoch"] in (1, 2) and best["val_score"] > 0
    # every validated epoch reports the errors by motion: None where no frame turns, stands or moves
    for row in _log(res["run_dir"]):
        for key in ("val_turn_gain", "val_rae_still", "val_yaw_bias", "val_step_gain"):
            assert row[key] is None or math.isfinite(row[key]), (key, row[key])
        if row.get("val_score") is not None:                 # the validation clips move
            assert math.isfinite(row["val_step_gain"]) and row["val_step_gain"] != 0.0
    state = torch.load(os.path.join(ck, "epoch_002.state.pt"), weights_only=True)
    assert state["epoch"] == 2
    assert find_checkpoint(res["run_dir"]).endswith("epoch_002")


def test_old_training_states_are_deleted_and_the_run_still_resumes(data_dir, tmp_path):
    """keep_states: only the last N epochs keep their optimizer/RNG state (a resume needs the
    latest); every epoch keeps its weights and sidecar. A resume from an epoch without its state
    names the file and the setting."""
    res = train(_cfg(data_dir, tmp_path / "r", keep_states=1))
    ck = os.path.join(res["run_dir"], "checkpoints")
    assert sorted(n for n in os.listdir(ck) if n.endswith(".state.pt")) == ["epoch_003.state.pt"]
    for e in (1, 2, 3):
        assert os.path.isfile(os.path.join(ck, f"epoch_{e:03d}.safetensors"))
        assert os.path.isfile(os.path.join(ck, f"epoch_{e:03d}.json"))
    resumed = train(_cfg(data_dir, tmp_path / "r", epochs=4, keep_states=1), resume=res["run_dir"])
    assert [r["epoch"] for r in _log(resumed["run_dir"])] == [1, 2, 3, 4]
    assert sorted(n for n in os.listdir(ck) if n.endswith(".state.pt")) == ["epoch_004.state.pt"]
    with pytest.raises(FileNotFoundError, match=r"epoch_002\.state\.pt .*missing.*keep_states"):
        train(_cfg(data_dir, tmp_path / "r", epochs=5), resume=os.path.join(ck, "epoch_002.safetensors"))

    every = train(_cfg(data_dir, tmp_path / "all", keep_states=0))
    ck = os.path.join(every["run_dir"], "checkpoints")
    assert sorted(n for n in os.listdir(ck) if n.endswith(".state.pt")) == [
        f"epoch_{e:03d}.state.pt" for e in (1, 2, 3)]
    with pytest.raises(ValueError, match="keep_states must be an integer >= 0"):
        _cfg(data_dir, tmp_path / "bad", keep_states=-1)


def test_interrupted_checkpoint_write_keeps_previous(data_dir, tmp_path, monkeypatch):
    run = tmp_path / "crash"
    train(_cfg(data_dir, run, epochs=1))
    import fourdrvo.train.state as T

    def boom(path, write):
        raise KeyboardInterrupt("simulated crash while writing the state file")

    monkeypatch.setattr(T, "atomic_write", boom)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(data_dir, run, epochs=2), resume=str(run))
    monkeypatch.undo()
    # last.json still points at epoch 1, whose files are complete and load
    stem = find_checkpoint(str(run))
    assert stem.endswith("epoch_001")
    resumed = train(_cfg(data_dir, run, epochs=2), resume=str(run))
    assert [r["epoch"] for r in _log(resumed["run_dir"])] == [1, 2]


def test_checkpoint_from_other_config_is_rejected(data_dir, tmp_path):
    from fourdrvo.model.checkpoint import CheckpointMismatchError

    run = tmp_path / "a"
    train(_cfg(data_dir, run, epochs=1))
    other = dict(SMALL, k_group=4)
    with pytest.raises(CheckpointMismatchError, match="k_group"):
        train(_cfg(data_dir, run, epochs=2, model=other), resume=str(run))


def test_overrides():
    d = apply_overrides(TrainConfig().to_dict(), ["epochs=2", "model.fusion=none", "lr=5e-4"])
    assert d["epochs"] == 2 and d["model"]["fusion"] == "none" and d["lr"] == 5e-4
    with pytest.raises(ValueError, match="key=value"):
        apply_overrides({}, ["epochs"])
    with pytest.raises(ValueError, match="unknown"):
        TrainConfig.from_dict({"epochz": 1})


DDP_SCRIPT = r"""
import json, os, sys, torch
import torch.distributed as dist
sys.path.insert(0, {root!r})
from fourdrvo.train.config import TrainConfig
from fourdrvo.train.loop import train
cfg = TrainConfig.from_dict(json.loads({cfg!r}))
res = train(cfg)
state = {{k: v.clone() for k, v in res["model"].state_dict().items()}}
torch.save(state, os.path.join({outdir!r}, f"rank{{dist.get_rank()}}.pt"))
dist.destroy_process_group()
"""


def test_ddp_two_gloo_processes_match_single_process(data_dir, tmp_path):
    """2 ranks x 2 samples vs one process on the same 4-sample global batches. BatchNorm statistics
    are per rank in DDP, so the single-process reference runs each rank's half as its own forward
    (gradient accumulation, each half's loss / 2), which is exactly what DDP averages."""
    # SGD: Adam divides by sqrt(v), which turns float-rounding noise in gradients that are ~0 (e.g. a
    # bias in front of BatchNorm) into full-size +-lr steps, so only SGD can be compared elementwise.
    cfgd = _cfg(data_dir, tmp_path / "ddp", epochs=1, max_steps_per_epoch=2, val_split="", optimizer="sgd",
                lr=0.01).to_dict()
    outdir = str(tmp_path)
    script = tmp_path / "ddp.py"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    script.write_text(DDP_SCRIPT.format(root=root, cfg=json.dumps(cfgd), outdir=outdir))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29533",
                        str(script)], capture_output=True, text=True, timeout=600, env=env, cwd=root)
    assert r.returncode == 0, r.stderr[-3000:]
    s0 = torch.load(os.path.join(outdir, "rank0.pt"), weights_only=True)
    s1 = torch.load(os.path.join(outdir, "rank1.pt"), weights_only=True)
    params = [k for k in s0 if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert all(torch.equal(s0[k], s1[k]) for k in params)

    ref, init = _single_process_equivalent(data_dir, tmp_path / "single", cfgd)
    for k in params:
        # float32 sums in another order (gloo all-reduce vs one backward): ~1e-5 relative, far below
        # the weight change of training (asserted below).
        torch.testing.assert_close(s0[k], ref[k], rtol=1e-4, atol=2e-5, msg=lambda m, k=k: f"{k}: {m}")
    moved = max(float((s0[k] - init[k]).abs().max()) for k in params)
    assert moved > 1e-3  # the comparison is not vacuous: training moved the weights


def _single_process_equivalent(data_dir, out, cfgd):
    """The same optimisation on one process: each global batch = the two ranks' shards."""
    import numpy as np
    from torch.utils.data.distributed import DistributedSampler

    from fourdrvo.data.pairs import collate_pairs
    from fourdrvo.model.net import build_model
    from fourdrvo.train.config import model_config
    from fourdrvo.train.loop import build_datasets

    cfg = TrainConfig.from_dict(dict(cfgd, out=str(out)))
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    mcfg = model_config(cfg)
    ds, _ = build_datasets(cfg, mcfg)
    model = build_model(mcfg, cfg.backend)
    init = {k: v.clone() for k, v in model.state_dict().items()}
    from fourdrvo.train.loop import make_optimizer

    opt = make_optimizer(cfg, model)
    epoch = 1
    shards = []
    for rank in range(2):
        s = DistributedSampler(ds, num_replicas=2, rank=rank, shuffle=True, seed=cfg.seed, drop_last=True)
        s.set_epoch(epoch)
        shards.append(list(s))
    per = cfg.batch_size // 2
    # Each DDP rank is a process whose torch RNG (training-time point sampling and augmentation draw
    # from it) starts from the same state after model construction: emulate one stream per rank.
    streams = [torch.get_rng_state(), torch.get_rng_state()]
    model.train()
    for step in range(cfg.max_steps_per_epoch):
        opt.zero_grad()
        for rank in range(2):
            torch.set_rng_state(streams[rank])
            idx = shards[rank][step * per:(step + 1) * per]
            batch = collate_pairs([ds[i] for i in idx])
            out = model(batch)
            (model.loss(out, batch)["loss"] / 2).backward()
            streams[rank] = torch.get_rng_state()
        opt.step()
    return model.state_dict(), init



def test_time_limit_stops_at_an_epoch_boundary_and_resumes(data_dir, tmp_path, capsys):
    # A budget far below one epoch: the run stops after epoch 1 (never mid-epoch), says how to go on,
    # and a resume without the limit finishes the schedule with the loss curve of an uninterrupted run.
    run = tmp_path / "budget"
    res = train(_cfg(data_dir, run, time_limit_min=1e-6))
    assert [r["epoch"] for r in res["history"]] == [1]
    assert "time limit: stopping after epoch 1 of 3" in capsys.readouterr().out
    assert find_checkpoint(str(run)).endswith("epoch_001")
    resumed = train(_cfg(data_dir, run), resume=str(run))
    full = train(_cfg(data_dir, tmp_path / "full"))
    assert [r["train_loss"] for r in _log(resumed["run_dir"])] == [r["train_loss"] for r in _log(full["run_dir"])]


def test_non_finite_loss_stops_with_a_clear_error(data_dir, tmp_path, monkeypatch):
    from fourdrvo.model.net import FourDRVONet

    orig = FourDRVONet.loss

    def nan_loss(self, out, batch):
        terms = orig(self, out, batch)
        terms["loss"] = terms["loss"] * float("nan")
        return terms

    monkeypatch.setattr(FourDRVONet, "loss", nan_loss)
    with pytest.raises(FloatingPointError, match="epoch 1, step .*not finite"):
        train(_cfg(data_dir, tmp_path / "nan", epochs=1))


def test_init_fine_tunes_from_weights_with_a_fresh_schedule(data_dir, tmp_path):
    from fourdrvo.model.checkpoint import CheckpointMismatchError

    src = train(_cfg(data_dir, tmp_path / "src", epochs=1))
    stem = find_checkpoint(str(tmp_path / "src"))
    # lr 0: the fine-tuning run must start from (and keep) exactly the source parameters
    res = train(_cfg(data_dir, tmp_path / "ft", epochs=1, lr=0.0, init=stem + ".safetensors"))
    a = dict(src["model"].named_parameters())
    b = dict(res["model"].named_parameters())
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert _log(res["run_dir"])[0]["epoch"] == 1  # epochs count afresh
    other = dict(SMALL, k_group=4)
    with pytest.raises(CheckpointMismatchError, match="k_group"):
        train(_cfg(data_dir, tmp_path / "bad", epochs=1, init=stem + ".safetensors", model=other))
    with pytest.raises(ValueError, match="not both"):
        train(_cfg(data_dir, tmp_path / "src", init=stem + ".safetensors"), resume=str(tmp_path / "src"))


def test_validation_from_its_own_dataset(data_dir, tmp_path):
    """val_data: validation clips from another root (long clips of a seed of their own, so that the
    drift over 100 m segments can choose the checkpoint), not the training root's split; a val_data
    without that split is an error naming it, not a run without validation."""
    from fourdrvo.model import ModelConfig
    from fourdrvo.train.loop import build_datasets

    val_root = tmp_path / "val"
    generate_dataset(str(val_root), SynthConfig(n_clips=1, n_frames=14, seed=6, image_size=(320, 200),
                                                split=(0.0, 1.0, 0.0)), progress=False)
    mcfg = ModelConfig(**SMALL)
    cfg = _cfg(data_dir, tmp_path / "r", val_split="val", val_data=str(val_root))
    train_ds, val_ds = build_datasets(cfg, mcfg)
    assert len(val_ds) == 13 and len(train_ds) > 0         # the 14-frame clip of val_data, all its pairs
    _, own = build_datasets(_cfg(data_dir, tmp_path / "r2", val_split="test"), mcfg)
    assert len(own) != len(val_ds)
    res = train(_cfg(data_dir, tmp_path / "r3", epochs=1, val_split="val", val_data=str(val_root)))
    assert _log(res["run_dir"])[-1]["val_rte"] is not None
    with pytest.raises(ValueError, match="val_data"):
        build_datasets(_cfg(data_dir, tmp_path / "r4", val_split="test", val_data=str(val_root)), mcfg)
