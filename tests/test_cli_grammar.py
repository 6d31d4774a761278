"""The command-line grammar shared by the subcommands: --threads, typed --set, --data KIND:PATH or
a bare folder, and the trajectory files other tools (evo, kiss-icp) read and write."""
from __future__ import annotations

import argparse
import os

import numpy as np
import pytest

from fourdrvo.cli import main
from fourdrvo.cli import threads as T
from fourdrvo.data.sources import detect_format, parse_data_spec
from fourdrvo.eval.trajectories import load_trajectory_dir, write_trajectories
from fourdrvo.geometry import euler_to_matrix, make_pose, relative_to_absolute
from fourdrvo.train.config import TrainConfig, apply_overrides


def drive(n, dx=0.5, yaw=0.01):
    rel = make_pose(euler_to_matrix(np.array([0.0, 0.0, yaw])), np.array([dx, 0.0, 0.0]))
    return relative_to_absolute(np.stack([rel] * (n - 1)))


# ---- threads ---------------------------------------------------------------------------------
def test_thread_default_follows_affinity_and_load(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    monkeypatch.setattr(os, "getloadavg", lambda: (0.2, 0.0, 0.0))
    assert T.available_cores() == 4 and T.default_threads() == 4      # idle: every allowed core
    monkeypatch.setattr(os, "getloadavg", lambda: (2.5, 0.0, 0.0))
    assert T.default_threads() == 2                                   # 1 + 1.5 idle cores
    monkeypatch.setattr(os, "getloadavg", lambda: (12.0, 0.0, 0.0))
    assert T.default_threads() == 1                                   # saturated: one thread


def test_thread_count_precedence(monkeypatch):
    monkeypatch.setattr(os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert T.resolve_threads(None) == 3 and T.resolve_threads(1) == 1
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert T.resolve_threads(None) == T.available_cores()
    with pytest.raises(ValueError, match="--threads"):
        T.resolve_threads(0)


def test_apply_threads_sets_torch_and_opencv():
    import cv2
    import torch

    before = torch.get_num_threads(), cv2.getNumThreads()
    try:
        assert T.apply_threads(1) == 1
        assert torch.get_num_threads() == 1 and cv2.getNumThreads() == 1
    finally:
        torch.set_num_threads(before[0])
        cv2.setNumThreads(before[1])


@pytest.mark.parametrize("command", ["demo", "train", "eval", "baselines", "synth"])
def test_every_computing_command_takes_threads(command):
    from fourdrvo.cli import build_parser

    sub = build_parser()._subparsers._group_actions[0].choices[command]
    assert "--threads" in sub._option_string_actions


# ---- typed --set ------------------------------------------------------------------------------
@pytest.mark.parametrize("setting, message", [
    ("epochs=two", "--set epochs=two: epochs takes an integer"),
    ("epochs=2.5", "--set epochs=2.5: epochs takes an integer"),
    ("lr=abc", "--set lr=abc: lr takes a number"),
    ("bf16=maybe", "--set bf16=maybe: bf16 takes true or false"),
    ("model.point_channels=8,16", "model.point_channels takes 4 integers"),
    ("epoch=2", "unknown key epoch; closest: epochs"),
    ("model.fusoin=none", "unknown key model.fusoin; closest: model.fusion"),
])
def test_set_errors_are_one_line(setting, message, capsys):
    assert main(["train", "--data", "/nonexistent", "--set", setting]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_set_values_take_their_field_types():
    d = apply_overrides(TrainConfig().to_dict(), ["epochs=3", "lr=5e-4", "bf16=true", "model.fusion=none",
                                                  "model.point_channels=[8, 16, 24, 32]", "time_limit_min=2"])
    assert d["epochs"] == 3 and type(d["epochs"]) is int
    assert d["lr"] == 5e-4 and d["bf16"] is True and d["time_limit_min"] == 2.0
    assert d["model"]["fusion"] == "none" and d["model"]["point_channels"] == [8, 16, 24, 32]
    TrainConfig.from_dict(d)


# ---- --data ------------------------------------------------------------------------------------
def test_data_spec(tmp_path):
    vod = tmp_path / "vod"
    (vod / "radar").mkdir(parents=True)
    (vod / "lidar").mkdir()
    assert detect_format(vod) == "vod" and parse_data_spec(f"npz:{vod}") == ("npz", str(vod))
    with pytest.raises(ValueError, match="neither a View-of-Delft folder"):
        detect_format(tmp_path)
    with pytest.raises(ValueError, match="does not exist"):
        parse_data_spec(str(tmp_path / "nope"))
    with pytest.raises(ValueError, match="unknown frame-source kind 'vodx'"):
        parse_data_spec("vodx:/x")


# ---- trajectory files --------------------------------------------------------------------------
def test_evo_names_the_trajectories_after_their_methods(tmp_path):
    """evo reads our files, and the name it derives (its legend) is the method."""
    file_interface = pytest.importorskip("evo.tools.file_interface")
    traj = pytest.importorskip("evo.cli.traj")
    args = argparse.Namespace(show_full_names=False, subcommand="kitti")
    P = {"gt": drive(30), "4drvo-net": drive(30, 0.49), "kiss-icp": drive(30, 0.51)}
    for m, poses in P.items():
        write_trajectories(tmp_path, m, "03", poses)
    seq_dir = tmp_path / "trajectories" / "03"
    for m, poses in P.items():
        kitti, tum = seq_dir / f"{m}.kitti", seq_dir / f"{m}.tum"
        assert traj.to_compact_name(str(kitti), args) == m
        assert traj.to_compact_name(str(tum), argparse.Namespace(show_full_names=False, subcommand="tum")) == m
        np.testing.assert_allclose(file_interface.read_kitti_poses_file(str(kitti)).poses_se3, poses, atol=1e-12)
        t = file_interface.read_tum_trajectory_file(str(tum))
        np.testing.assert_allclose(t.positions_xyz, poses[:, :3, 3], atol=1e-12)
        assert len(t.timestamps) == len(poses)


def test_eval_reads_its_own_run_folder_and_kiss_icp_results(tmp_path, capsys):
    gt, ours = drive(40), drive(40, 0.52)
    write_trajectories(tmp_path / "run", "gt", "03", gt)
    write_trajectories(tmp_path / "run", "ours", "03", ours)
    write_trajectories(tmp_path / "run", "other", "03", drive(40, 0.6))
    # kiss_icp_pipeline's results folder: <seq>_poses_{kitti,tum}.txt and <seq>_gt_{kitti,tum}.txt
    kiss = tmp_path / "kiss"
    kiss.mkdir()
    np.savetxt(kiss / "03_poses_kitti.txt", drive(40, 0.55)[:, :3].reshape(-1, 12))
    np.savetxt(kiss / "03_gt_kitti.txt", gt[:, :3].reshape(-1, 12))
    np.savetxt(kiss / "03_poses_tum.txt", np.zeros((40, 8)), fmt="%.4f")   # not read: KITTI wins in auto
    np.testing.assert_allclose(load_trajectory_dir(kiss, name="pred[k]")["03"], drive(40, 0.55))
    np.testing.assert_allclose(load_trajectory_dir(kiss, name="gt", method="gt")["03"], gt)
    with pytest.raises(ValueError, match="no method 'nope'; its methods: other, ours"):
        load_trajectory_dir(tmp_path / "run", name="pred[nope]", method="nope")
    out = tmp_path / "res"
    assert main(["eval", "--gt", str(tmp_path / "run"), "--pred", f"ours={tmp_path / 'run'}",
                 "--pred", f"kiss-icp={kiss}", "--lengths", "5,10", "--out", str(out), "--no-plots"]) == 0
    run = out / "latest"
    np.testing.assert_allclose(load_trajectory_dir(run, method="ours")["03"], ours, atol=1e-12)
    np.testing.assert_allclose(load_trajectory_dir(run, method="kiss-icp")["03"], drive(40, 0.55), atol=1e-12)
    assert "| kiss-icp |" in capsys.readouterr().out
    # #METHOD: another method of a run folder, under a new name
    out2 = tmp_path / "res2"
    assert main(["eval", "--gt", str(tmp_path / "run"), "--pred", f"second={tmp_path / 'run'}#other",
                 "--pred", f"ours={tmp_path / 'run'}", "--lengths", "5,10", "--out", str(out2), "--no-plots"]) == 0
    np.testing.assert_allclose(load_trajectory_dir(out2 / "latest", method="second")["03"], drive(40, 0.6), atol=1e-12)
    assert main(["eval", "--gt", str(tmp_path / "run"), "--pred", f"x={tmp_path / 'run'}#", "--out", str(out2)]) == 2
    assert "--pred: expected [NAME=]DIR[#METHOD]" in capsys.readouterr().err


# ---- plots ---------------------------------------------------------------------------------------
def test_trajectory_plot_fits_a_long_narrow_path():
    """An 81 m x 12 m drive: equal scale, and the box has the path's shape (no forced square)."""
    import matplotlib.pyplot as plt

    from fourdrvo.eval.plots import trajectory_figure

    s = np.linspace(0.0, 1.0, 150)
    gt = np.tile(np.eye(4), (150, 1, 1))
    gt[:, 0, 3], gt[:, 1, 3] = 81.0 * s, 12.0 * s ** 2
    fig = trajectory_figure(gt, {"m": gt})
    fig.canvas.draw()
    ax = fig.axes[0]
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    box = ax.get_window_extent()
    assert (box.height / box.width) == pytest.approx((y1 - y0) / (x1 - x0), rel=0.02)   # equal scale
    assert 81.0 * 12.0 / ((x1 - x0) * (y1 - y0)) > 0.5          # the path's extent fills the box
    assert box.width > 3 * box.height
    plt.close(fig)


def test_errors_vs_length_on_short_clips_says_why_it_is_empty():
    import matplotlib.pyplot as plt

    from fourdrvo.eval import metrics as M
    from fourdrvo.eval.plots import errors_vs_length_figure

    short = M.pooled_relative_errors([(drive(20), drive(20, 0.55))])     # 9.5 m: no 20 m segment
    fig = errors_vs_length_figure({"a": short, "b": short})
    texts = [t.get_text() for a in fig.axes for t in a.texts]
    assert texts and all("shorter than 20 m" in t for t in texts)
    plt.close(fig)
    long = M.pooled_relative_errors([(drive(200), drive(200, 0.55))])
    fig = errors_vs_length_figure({"a": long})
    assert not any(a.texts for a in fig.axes) and len(fig.axes[0].lines[0].get_xdata()) > 0
    plt.close(fig)


def test_confidence_overlay_uses_a_perceptually_uniform_colormap(tmp_path, monkeypatch):
    from fourdrvo.eval import plots

    seen = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, path: seen.append(fig.axes[0].collections[0].get_cmap().name))
    plots.plot_confidence_overlay(np.zeros((40, 60, 3), np.uint8), np.array([[5.0, 5], [30, 20]]), [0.2, 0.9],
                                  tmp_path / "c.png")
    assert seen == ["viridis"]
