"""tools/gpu_check.sh on the CPU: stages run in STAGES order, "+" groups side by side, an unknown
stage is refused, PACK=1 leaves one archive, and the train stage continues a run with its own
settings (it once passed --config beside --resume, which replaced them)."""
from __future__ import annotations

import json
import os
import subprocess
import tarfile

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "tools", "gpu_check.sh")


def run(tmp_path, out: str, **env):
    full = {**os.environ, "OUT": str(tmp_path / out), **{k: str(v) for k, v in env.items()}}
    return subprocess.run(["bash", SCRIPT], env=full, capture_output=True, text=True, timeout=600)


def summary(tmp_path, out: str) -> str:
    with tarfile.open(tmp_path / out / "logs.tgz") as tf:
        return tf.extractfile("./summary.log").read().decode()


def test_an_unknown_stage_is_refused_before_anything_runs(tmp_path):
    r = run(tmp_path, "o", STAGES="build+tset")
    assert r.returncode == 2
    assert "STAGES: unknown stage 'tset'" in r.stdout
    assert not (tmp_path / "o" / "build.log").exists()


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """Training data made by the data stage (3 clips x 4 frames), shared by the tests below."""
    root = tmp_path_factory.mktemp("gpu-check-data")
    r = run(root, "o", STAGES="data", TRAIN_DATA=root / "d", SYNTH_CLIPS=3, SYNTH_FRAMES=4)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "data: 3 x 4 frames in" in r.stdout
    assert (root / "d" / "clips" / "split.json").is_file()
    return root / "d"


def test_stages_run_in_order_and_groups_side_by_side_then_pack(tmp_path, data_dir):
    # the data is there, so the data stage only says so; then the tests with the peers beside them
    # (the peers stage ends at once, the tests a few seconds later)
    r = run(tmp_path, "o", STAGES="data tests+peers", TRAIN_DATA=data_dir,
            PEERS_DIR=tmp_path / "none", TEST_ARGS="tests/test_fixtures.py", PACK=1)
    assert r.returncode == 0, r.stdout + r.stderr
    assert sorted(os.listdir(tmp_path / "o")) == ["logs.tgz"]
    lines = summary(tmp_path, "o").splitlines()
    assert [ln.split("] ", 1)[1].split(":")[0].split(" ")[0] for ln in lines] == ["data", "peers", "pytest", "total"]
    assert "is there" in lines[0] and "pytest -m cuda tests/test_fixtures.py exit=0" in lines[2]


def test_peers_stage_imports_this_trees_ops(tmp_path):
    # the script's own folder, not the working directory, is on its sys.path: the stage once failed
    # with ModuleNotFoundError: fourdrvo_ops on the GPU machine
    peers = tmp_path / "peers"
    peers.mkdir()
    # (an editable install would import the ops anyway: the check is that the tree is on sys.path,
    # as a GPU machine's build_ext --inplace needs)
    (peers / "bench_side_by_side.py").write_text(
        "import os, sys\nprint('| tree on sys.path |', os.getcwd() in sys.path, '|')\nimport fourdrvo_ops\n")
    r = run(tmp_path, "o", STAGES="peers", PEERS_DIR=peers)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "peers exit=0" in r.stdout
    assert "| tree on sys.path | True |" in r.stdout


def test_train_stage_continues_a_run_with_its_own_settings(tmp_path, data_dir):
    runs = tmp_path / "runs"
    sets = "device=cpu,max_steps_per_epoch=1,batch_size=2,workers=0,val_every=5"
    first = run(tmp_path, "a", STAGES="train", TRAIN_DATA=data_dir, TRAIN_DIR=runs, TRAIN_MINUTES=2,
                TRAIN_SETS=f"{sets},epochs=1,lr_step=7")
    assert first.returncode == 0, first.stdout + first.stderr
    again = run(tmp_path, "b", STAGES="train", TRAIN_DATA=data_dir, TRAIN_DIR=runs, TRAIN_MINUTES="auto",
                CALL_SECONDS=200, TRAIN_SETS=f"{sets},epochs=2")
    assert again.returncode == 0, again.stdout + again.stderr
    assert "--resume" in again.stdout and "--config" not in again.stdout.split("started 4drvo-net:")[1]
    run_dir = runs / "4drvo-net"
    assert json.load(open(run_dir / "checkpoints" / "last.json"))["epoch"] == 2
    cfg = json.load(open(run_dir / "config.json"))
    assert cfg["lr_step"] == 7 and cfg["epochs"] == 2  # the first call's setting survived the resume
    assert sorted(p.name for p in (tmp_path / "b").iterdir() if p.name.startswith("train-runs"))


def test_train_stage_returns_only_the_best_checkpoint_when_asked(tmp_path, data_dir):
    runs = tmp_path / "runs"
    sets = "device=cpu,max_steps_per_epoch=1,batch_size=2,workers=0,val_every=1,epochs=2"
    r = run(tmp_path, "a", STAGES="train", TRAIN_DATA=data_dir, TRAIN_DIR=runs, TRAIN_MINUTES=2,
            TRAIN_SETS=sets, TRAIN_RETURN="best")
    assert r.returncode == 0, r.stdout + r.stderr
    parts = sorted((tmp_path / "a").glob("train-runs.tgz.part-*"))
    names = subprocess.run(f"cat {' '.join(map(str, parts))} | tar tzf -", shell=True, capture_output=True,
                           text=True, check=True).stdout.split()
    best = json.load(open(runs / "4drvo-net" / "checkpoints" / "best.json"))["checkpoint"]
    assert any(n.endswith(f"{best}.safetensors") for n in names), names
    assert not any(n.endswith(".state.pt") for n in names), names


def test_data_stage_writes_a_validation_set_of_its_own_and_new_runs_validate_on_it(tmp_path, data_dir):
    val = tmp_path / "val"
    r = run(tmp_path, "o", STAGES="data", TRAIN_DATA=data_dir, SYNTH_VAL_CLIPS=1, SYNTH_VAL_FRAMES=5,
            VAL_DATA=val)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "validation data: 1 x 5 frames in" in r.stdout and "data: 3 x 4" not in r.stdout   # training data kept
    assert json.load(open(val / "clips" / "split.json")) == {"train": [], "val": ["synth_000"], "test": []}
    runs = tmp_path / "runs"
    sets = "device=cpu,max_steps_per_epoch=1,batch_size=2,workers=0,val_every=1,epochs=1"
    r = run(tmp_path, "a", STAGES="train", TRAIN_DATA=data_dir, TRAIN_DIR=runs, TRAIN_MINUTES=2, TRAIN_SETS=sets,
            SYNTH_VAL_CLIPS=1, VAL_DATA=val)
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.load(open(runs / "4drvo-net" / "config.json"))["val_data"] == str(val)
    row = json.loads(open(runs / "4drvo-net" / "log.jsonl").read().splitlines()[-1])
    assert row["val_rte"] is not None
