"""The checkpoint protocol under crashes: the process is killed (os._exit, no cleanup) at every
step of writing epoch 2, then resumed; the run must end complete and right (last.json loads,
best.json is the best epoch, the log has every row once, no temporary file is left)."""
import json
import os

import pytest
import torch

from fourdrvo.io import FAULT_ENV, FAULT_EXIT
from fourdrvo.train.config import TrainConfig
from fourdrvo.train.state import LOG_COLUMNS, find_checkpoint, load_training_state, reconcile, save_epoch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = {"fusion": "none", "num_points": 64, "point_channels": [16, 16, 24, 32], "branch_channels": 8,
         "k_group": 8, "cv_mlp1": [32, 16, 16], "cv_mlp2": [32, 16], "cv_nsample_q_initial": 8,
         "embed_mlp": [32, 16, 16], "refine_mlp": [32, 16], "pose_hidden": 32, "confidence_hidden": 16,
         "dropout": 0.0}
# val_score per epoch: epoch 2 is the best, epoch 3 has no validation (val_every=2 style rows).
SCORES = {1: 0.5, 2: 0.2, 3: None}
EPOCHS = 3


def row(epoch):
    r = {"epoch": epoch, "lr": 1e-3, "steps": 1, "train_loss": 1.0 / epoch}
    if SCORES[epoch] is not None:
        r["val_score"] = SCORES[epoch]
    return r


def setup(run_dir):
    from fourdrvo.model.config import ModelConfig
    from fourdrvo.model.net import build_model

    torch.manual_seed(0)
    model = build_model(ModelConfig.from_dict({**ModelConfig().to_dict(), **SMALL}), "reference")
    opt = torch.optim.SGD(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=1)
    cfg = TrainConfig(out=str(run_dir), model=dict(SMALL))
    return model, opt, sched, cfg


def run_epochs(run_dir, first, rows):
    model, opt, sched, cfg = setup(run_dir)
    for e in range(first, EPOCHS + 1):
        if e == 2 and os.environ.get("FAULT_AT_EPOCH_2"):
            os.environ[FAULT_ENV] = os.environ["FAULT_AT_EPOCH_2"]
        rows.append(row(e))
        save_epoch(str(run_dir), model, opt, sched, e, rows, cfg)


def kill_child(run_dir, step, log):
    """One run of epochs 1-3 killed at ``step`` of epoch 2 (os._exit, no cleanup)."""
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    os.dup2(fd, 2)
    os.environ.update(FAULT_AT_EPOCH_2=f"kill:{step}", OMP_NUM_THREADS="1")
    torch.set_num_threads(1)
    run_epochs(run_dir, 1, [])


FILES = ["epoch_002.safetensors", "epoch_002.json", "epoch_002.state.pt", "log.jsonl", "log.csv", "best.json",
         "last.json"]
STEPS = ([f"write:{f}" for f in FILES] + [f"replace:{f}" for f in FILES]
         + [f"epoch_002:{s}" for s in ("files", "log", "best", "last", "pruned")])


@pytest.fixture(scope="module")
def killed_runs(tmp_path_factory):
    """One child per step, all started at once and each killed there. The children are forked from
    a forkserver that imported torch, torch._dynamo and this module once (18 imports of torch cost
    more than every kill together; torch.optim imports torch._dynamo on first use, as costly again)."""
    import multiprocessing

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([__name__, "torch._dynamo"])
    base = tmp_path_factory.mktemp("kills")
    procs = {}
    for i, step in enumerate(STEPS):
        run, log = base / f"run{i}", base / f"run{i}.stderr"
        p = ctx.Process(target=kill_child, args=(str(run), step, str(log)))
        p.start()
        procs[step] = (run, log, p)
    out = {}
    for step, (run, log, p) in procs.items():
        p.join(timeout=600)
        out[step] = (run, p.exitcode, log.read_text()[-2000:] if log.exists() else "")
    return out


def temp_files(run):
    return [n for d in (run, run / "checkpoints") for n in os.listdir(d) if n.startswith(".tmp-") or n.endswith(".tmp")]


@pytest.mark.parametrize("step", STEPS)
def test_kill_at_each_step_then_resume_is_complete(killed_runs, step):
    from fourdrvo.model.checkpoint import load_checkpoint

    run, rc, err = killed_runs[step]
    assert rc == FAULT_EXIT, err  # the fault fired at that step (not a crash elsewhere)
    if step.startswith("write:"):
        assert temp_files(run), "a kill mid-write leaves its temporary file (what resume must delete)"
    stem = find_checkpoint(str(run))
    done = int(os.path.basename(stem).split("_")[1])
    assert done == (2 if step in ("replace:last.json", "epoch_002:last", "epoch_002:pruned") else 1)
    rows = reconcile(str(run), done)
    assert not temp_files(run)
    run_epochs(run, done + 1, rows)

    stem = find_checkpoint(str(run))
    assert stem.endswith("epoch_003")
    model, _, _, _ = setup(run)
    load_checkpoint(stem + ".safetensors", model=model)
    assert load_training_state(stem)["epoch"] == 3
    log = [json.loads(line) for line in open(run / "log.jsonl")]
    assert log == [row(1), row(2), row(3)]
    lines = open(run / "log.csv").read().splitlines()
    assert lines[0].split(",") == list(LOG_COLUMNS) and len(lines) == 4
    assert all(len(line.split(",")) == len(LOG_COLUMNS) for line in lines)
    best = json.load(open(run / "checkpoints" / "best.json"))
    assert best["epoch"] == 2 and best["checkpoint"] == "epoch_002"
    assert not temp_files(run)


def test_reconcile_drops_a_stale_best_and_log_row(tmp_path):
    """The crash of the issue: epoch 4 logged and best.json moved to it, then a kill before
    last.json: resuming from epoch 3 must not keep either."""
    model, opt, sched, cfg = setup(tmp_path)
    rows = []
    for e in (1, 2):
        rows.append(row(e))
        save_epoch(str(tmp_path), model, opt, sched, e, rows, cfg)
    os.environ[FAULT_ENV] = "raise:epoch_003:best"
    try:
        rows.append({"epoch": 3, "lr": 1e-3, "steps": 1, "train_loss": 0.1, "val_score": 0.01})
        with pytest.raises(RuntimeError, match="injected fault at epoch_003:best"):
            save_epoch(str(tmp_path), model, opt, sched, 3, rows, cfg)
    finally:
        del os.environ[FAULT_ENV]
    assert json.load(open(tmp_path / "checkpoints" / "best.json"))["epoch"] == 3  # ahead of last.json
    assert find_checkpoint(str(tmp_path)).endswith("epoch_002")
    assert reconcile(str(tmp_path), 2) == [row(1), row(2)]
    assert json.load(open(tmp_path / "checkpoints" / "best.json"))["epoch"] == 2
    assert [json.loads(line)["epoch"] for line in open(tmp_path / "log.jsonl")] == [1, 2]
