"""fourdrvo demo end to end on CPU with a short clip: the bundled model and GICP, every output sane."""
import json
import math
import os

import numpy as np
import pytest
from conftest import CUDA

from fourdrvo.cli import main
from fourdrvo.cli.demo import BUNDLED
from fourdrvo.model.checkpoint import read_checkpoint_meta


def test_bundled_model_is_shipped_and_small():
    assert BUNDLED.is_file(), f"{BUNDLED} is missing"
    assert BUNDLED.stat().st_size <= 25 * 2 ** 20
    meta = read_checkpoint_meta(str(BUNDLED))
    assert meta["config"]["fusion"] == "arcfm" and meta["config"]["num_points"] == 256


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    args = ["demo", "--data", str(root / "clip"), "--out", str(root / "out"), "--frames", "50", "--baselines", "gicp",
            "--device", "cpu", "--no-progress"]
    assert main(args) == 0
    return root, args


def test_demo_writes_table_trajectories_and_plots(demo_run):
    root, _ = demo_run
    run = root / "out" / "latest"
    table = json.loads((run / "table.json").read_text())
    # the default --refine both: the network, the network refined against KISS-ICP's local map, GICP
    assert set(table["methods"]) == {"4drvo-net", "4drvo-net+map", "gicp"}
    for name, m in table["methods"].items():
        for seq in m["per_sequence"].values():
            # 50 frames drive > 20 m: the paper's shortest segment exists, so t_rel / r_rel are numbers
            assert seq["t_rel"] is not None and math.isfinite(seq["t_rel"]) and math.isfinite(seq["r_rel"]), name
            assert seq["n_frames"] == 50
    md = (run / "table.md").read_text()
    assert "| 4drvo-net |" in md and "| 4drvo-net+map |" in md and "| gicp |" in md
    for method in ("gt", "4drvo-net", "4drvo-net+map", "gicp"):
        kitti = np.loadtxt(run / "trajectories" / "synth_000" / f"{method}.kitti")
        tum = np.loadtxt(run / "trajectories" / "synth_000" / f"{method}.tum")
        assert kitti.shape == (50, 12) and tum.shape == (50, 8)
        assert np.isfinite(kitti).all() and np.isfinite(tum).all()
    # the model moves forward along the generated road, about as far as the ground truth
    gt = np.loadtxt(run / "trajectories" / "synth_000" / "gt.kitti")[:, [3, 7, 11]]
    est = np.loadtxt(run / "trajectories" / "synth_000" / "4drvo-net.kitti")[:, [3, 7, 11]]
    length = np.linalg.norm(np.diff(gt, axis=0), axis=1).sum()
    assert length > 5.0
    assert np.linalg.norm(est[-1] - gt[-1]) < 0.5 * length
    plots = sorted(os.listdir(run / "plots"))
    assert "trajectory_synth_000.png" in plots and "errors_vs_length.png" in plots
    assert any(p.startswith("confidence_4drvo-net_synth_000_") for p in plots)


def test_demo_reuses_its_cached_clip(demo_run, capsys):
    root, args = demo_run
    stamp = os.path.getmtime(root / "clip" / "demo.json")
    assert main(args) == 0
    assert "generated a" not in capsys.readouterr().out
    assert os.path.getmtime(root / "clip" / "demo.json") == stamp


def test_demo_refuses_to_overwrite_a_foreign_folder(tmp_path, capsys):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "precious.txt").write_text("keep me")
    assert main(["demo", "--data", str(foreign), "--out", str(tmp_path / "o"), "--frames", "30", "--no-progress"]) == 2
    assert "not a demo clip cache" in capsys.readouterr().err
    assert (foreign / "precious.txt").read_text() == "keep me"


def test_demo_bad_arguments_name_the_problem(tmp_path, capsys):
    assert main(["demo", "--checkpoint", str(tmp_path / "none.safetensors"), "--no-progress"]) == 2
    assert "--checkpoint" in capsys.readouterr().err
    assert main(["demo", "--baselines", "nope", "--data", str(tmp_path / "c"), "--no-progress"]) == 2
    assert "nope" in capsys.readouterr().err


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_demo_on_cuda_matches_cpu(demo_run, tmp_path):
    root, _ = demo_run
    assert main(["demo", "--data", str(root / "clip"), "--out", str(tmp_path / "gpu"), "--frames", "50",
                 "--baselines", "", "--device", "cuda", "--no-progress", "--no-plots"]) == 0
    cpu = np.loadtxt(root / "out" / "latest" / "trajectories" / "synth_000" / "4drvo-net.kitti")
    gpu = np.loadtxt(tmp_path / "gpu" / "latest" / "trajectories" / "synth_000" / "4drvo-net.kitti")
    # same weights, same seeded point sampling: the trajectories agree up to float32 kernel rounding
    # accumulated over 50 frames
    np.testing.assert_allclose(gpu, cpu, atol=2e-2)
