"""``fourdrvo eval`` / ``fourdrvo baselines`` end to end, and the evaluation pipeline's contracts."""
from __future__ import annotations

import json
import math
import os
import re

import numpy as np
import pytest

from fourdrvo.data.sources import open_frame_source, write_npz_clip
from fourdrvo.eval import metrics as M
from fourdrvo.eval.pipeline import evaluate_source, make_run_dir, mark_latest
from fourdrvo.cli import main
from fourdrvo.geometry import euler_to_matrix, make_pose
from fourdrvo.geometry import relative_to_absolute
from fourdrvo.io import read_kitti, read_tum, write_kitti, write_tum
from fourdrvo.records import PairPrediction, SequenceData

from test_baselines import make_clip  # the synthetic street of the baseline tests

PNG = b"\x89PNG\r\n\x1a\n"


def drive(n, dx, yaw_deg=0.0):
    rel = make_pose(euler_to_matrix(np.array([0.0, 0.0, math.radians(yaw_deg)])), np.array([dx, 0.0, 0.0]))
    return relative_to_absolute(np.stack([rel] * (n - 1)))


@pytest.fixture
def traj_dirs(tmp_path):
    gt, a, b = tmp_path / "gt", tmp_path / "a", tmp_path / "b"
    seqs = {"03": (drive(300, 0.5, 0.6), drive(300, 0.53, 0.65), drive(300, 0.5, 0.0)),
            "short": (drive(30, 0.5), drive(30, 0.6), drive(30, 0.5))}     # 14.5 m: no 20 m segment
    for s, (g, p, q) in seqs.items():
        write_kitti(gt / f"{s}.txt", g)
        write_kitti(a / f"{s}.txt", p)
        write_tum(b / f"{s}.tum.txt", q)          # formats can be mixed; detected per file
    return tmp_path, seqs


def test_eval_files_mode_end_to_end(traj_dirs, capsys):
    root, seqs = traj_dirs
    out = root / "res"
    rc = main(["eval", "--gt", str(root / "gt"), "--pred", f"mine={root / 'a'}", "--pred", str(root / "b"),
               "--out", str(out)])
    assert rc == 0
    latest = out / "latest"
    assert latest.is_symlink() and re.fullmatch(r"\d{8}-\d{6}(-\d+)?", os.readlink(latest))
    run = latest.resolve()
    table = json.loads((run / "table.json").read_text())
    assert table["sequences"] == ["03", "short"] and list(table["methods"]) == ["mine", "b"]
    exp = M.relative_errors(seqs["03"][0], seqs["03"][1])
    got = table["methods"]["mine"]["per_sequence"]["03"]
    assert got["t_rel"] == pytest.approx(exp.t_rel) and got["r_rel"] == pytest.approx(exp.r_rel)
    assert table["methods"]["mine"]["per_sequence"]["short"]["t_rel"] is None
    assert table["methods"]["mine"]["excluded_from_mean"] == ["short"]
    assert table["methods"]["mine"]["mean"]["t_rel"] == pytest.approx(exp.t_rel)   # mean over the valid one
    # b predicts no rotation on a turning drive: its r_rel is the rotation of the GT itself
    zero_rot = table["methods"]["b"]["per_sequence"]["03"]["r_rel"]
    assert zero_rot == pytest.approx(0.6 / 0.5, rel=0.05)
    # ... and it turns none of the 0.6 deg per frame: turn gain 0, where "mine" turns 0.65 / 0.6
    assert table["methods"]["b"]["mean"]["turn_gain"] == pytest.approx(0.0, abs=1e-9)
    assert table["methods"]["mine"]["mean"]["turn_gain"] == pytest.approx(0.65 / 0.6, rel=1e-6)
    assert table["methods"]["mine"]["per_sequence"]["short"]["turn_gain"] is None   # a straight clip
    md = (run / "table.md").read_text()
    assert "| Method | 03 t_rel | 03 r_rel | short t_rel | short r_rel | Mean t_rel | Mean r_rel |" in md
    assert f"| mine | {exp.t_rel:.3f} | {exp.r_rel:.3f} | n/a | n/a |" in md
    assert "| Method | RAE [deg] | RAE turning [deg] | turn gain | RAE standing [deg] | abs yaw bias [deg] | " \
        "step gain |" in md
    assert re.search(r"\| b \| [0-9.]+ \| 0\.6000 \| 0\.000 \| n/a \| 0\.3000 \| 1\.000 \|", md), md
    # the step gain: mine travels 0.53 of each 0.5 m step on 03 and 0.6 on short, b the right length
    assert table["methods"]["mine"]["per_sequence"]["03"]["step_gain"] == pytest.approx(0.53 / 0.5, rel=1e-9)
    assert table["methods"]["mine"]["mean"]["step_gain"] == pytest.approx((0.53 + 0.6) / 2 / 0.5, rel=1e-9)
    assert table["methods"]["b"]["mean"]["step_gain"] == pytest.approx(1.0, rel=1e-9)
    # the yaw bias: signed per sequence (b turns 0.6 deg per frame less than the truth, mine 0.05
    # more), the mean of its absolute values over the sequences (short is straight: 0)
    assert table["methods"]["b"]["per_sequence"]["03"]["yaw_bias_deg"] == pytest.approx(-0.6, abs=1e-9)
    assert table["methods"]["mine"]["per_sequence"]["03"]["yaw_bias_deg"] == pytest.approx(0.05, abs=1e-9)
    assert table["methods"]["mine"]["mean"]["yaw_bias_abs_deg"] == pytest.approx(0.025, abs=1e-9)
    for name in ("trajectory_03.png", "trajectory_short.png", "errors_vs_length.png"):
        assert (run / "plots" / name).read_bytes()[:8] == PNG
    assert np.array_equal(read_kitti(run / "trajectories" / "03" / "mine.kitti"), seqs["03"][1])
    assert np.allclose(read_tum(run / "trajectories" / "03" / "gt.tum")[1], seqs["03"][0], atol=1e-12)
    assert "results:" in capsys.readouterr().out


def test_eval_rejects_trajectories_of_different_lengths(traj_dirs, capsys):
    root, seqs = traj_dirs
    write_kitti(root / "a" / "03.txt", drive(299, 0.5))
    rc = main(["eval", "--gt", str(root / "gt"), "--pred", f"mine={root / 'a'}", "--out", str(root / "res")])
    err = capsys.readouterr().err
    assert rc == 2 and "299 poses" in err and "300" in err and "pred['mine']['03']" in err
    assert not (root / "res").exists()          # nothing written for a bad input


def test_eval_rejects_nan_and_empty(traj_dirs, capsys):
    root, _ = traj_dirs
    (root / "a" / "03.txt").write_text("1 0 0 nan 0 1 0 0 0 0 1 0\n" * 300)
    assert main(["eval", "--gt", str(root / "gt"), "--pred", str(root / "a"), "--out", str(root / "r")]) == 2
    assert "NaN" in capsys.readouterr().err
    (root / "empty").mkdir()
    assert main(["eval", "--gt", str(root / "empty"), "--pred", str(root / "b"), "--out", str(root / "r")]) == 2
    assert "gt: no trajectory files" in capsys.readouterr().err
    (root / "c").mkdir()
    (root / "c" / "03.txt").write_text("")
    assert main(["eval", "--gt", str(root / "gt"), "--pred", str(root / "c"), "--out", str(root / "r")]) == 2
    assert "empty trajectory file" in capsys.readouterr().err
    assert main(["eval", "--pred", str(root / "b")]) == 2
    assert "--gt: required" in capsys.readouterr().err


def test_eval_checkpoint_mode_reports_missing_loader(tmp_path, capsys):
    ck = tmp_path / "m.ckpt"
    ck.write_bytes(b"x")
    rc = main(["eval", "--data", str(tmp_path), "--checkpoint", str(ck), "--loader", "no_such_module:load"])
    assert rc == 2 and "loader: cannot load 'no_such_module:load'" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------
# frame-source pipeline
# ------------------------------------------------------------------------------------------------
class Oracle:
    """A predictor returning the ground truth and a confidence per point (like the model would)."""
    name = "oracle"

    def reset(self):
        self.calls = 0

    def predict(self, seq, k, init):
        self.calls += 1
        pts = np.asarray(seq.frames[k])[:, :3]
        return PairPrediction(seq.gt_rel[k], confidence=np.linspace(0, 1, len(pts)), points=pts)


@pytest.fixture(scope="module")
def clip_seq():
    frames, gt_rel = make_clip(n=25, seed=1)
    return SequenceData("s1", frames, gt_rel)


def test_evaluate_source_with_oracle_and_confidence_overlay(tmp_path, clip_seq):
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])
    T_cam_radar = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1.0]])  # x fwd -> z cam
    images = [np.full((720, 1280, 3), 90, np.uint8)] * len(clip_seq.frames)
    seq = SequenceData(clip_seq.name, clip_seq.frames, clip_seq.gt_rel, images=images, K=K, T_cam_radar=T_cam_radar)
    oracle = Oracle()
    run = evaluate_source([seq], [oracle], tmp_path / "out", lengths=[5.0, 10.0], confidence_frames=[0, 3],
                            progress=False)
    assert oracle.calls == len(seq.frames) - 1
    t = json.loads((run / "table.json").read_text())
    r = t["methods"]["oracle"]["per_sequence"]["s1"]
    assert r["t_rel"] == pytest.approx(0, abs=1e-9) and r["r_rel"] == pytest.approx(0, abs=1e-9)
    assert r["paper"]["n_segments"] > 0 and t["methods"]["oracle"]["runtime"]["mean_ms"] > 0
    zero = t["reference"]["zero_motion"]["s1"]
    assert zero["t_rel"] == pytest.approx(1.0, rel=0.1)     # standing still misses the whole segment
    for k in (0, 3):
        assert (run / "plots" / f"confidence_oracle_s1_{k:06d}.png").read_bytes()[:8] == PNG
    assert not (run / "plots" / "confidence_oracle_s1_000001.png").exists()


def test_baselines_cli_on_npz_clip(tmp_path, clip_seq, capsys):
    write_npz_clip(tmp_path / "clips" / f"{clip_seq.name}.npz", clip_seq)
    back = list(open_frame_source(f"npz:{tmp_path / 'clips'}"))
    assert len(back) == 1 and all(np.array_equal(a, b) for a, b in zip(back[0].frames, clip_seq.frames))
    rc = main(["baselines", "--data", f"npz:{tmp_path / 'clips'}", "--methods", "gicp,doppler,kiss-icp",
               "--lengths", "5,10", "--out", str(tmp_path / "res"), "--no-progress"])
    assert rc == 0
    run = (tmp_path / "res" / "latest").resolve()
    t = json.loads((run / "table.json").read_text())
    assert list(t["methods"]) == ["gicp", "doppler", "kiss-icp"]
    for m, d in t["methods"].items():
        assert d["runtime"]["mean_ms"] > 0 and "settings" in d
        assert d["per_sequence"]["s1"]["t_rel"] < 0.2, m
        P = read_kitti(run / "trajectories" / "s1" / f"{m}.kitti")
        assert P.shape == (len(clip_seq.frames), 4, 4)
    assert t["methods"]["gicp"]["settings"]["max_correspondence_distance"] == 1.0
    assert "## Runtime per frame [ms]" in (run / "table.md").read_text()
    assert "doppler" in capsys.readouterr().out
    # The run folder (each trajectory as .kitti and .tum) feeds files mode as it is, NAME picking
    # the method: that is how models and baselines evaluated separately end up in one table.
    for fmt in ("auto", "kitti", "tum"):
        rc = main(["eval", "--gt", str(run), "--pred", f"gicp={run}", "--pred", f"doppler={run / 'trajectories'}",
                   "--format", fmt, "--lengths", "5,10", "--out", str(tmp_path / f"files-{fmt}"), "--no-plots"])
        assert rc == 0, fmt
        t2 = json.loads((tmp_path / f"files-{fmt}" / "latest" / "table.json").read_text())
        assert t2["methods"]["gicp"]["per_sequence"]["s1"]["t_rel"] == pytest.approx(
            t["methods"]["gicp"]["per_sequence"]["s1"]["t_rel"], rel=1e-6)


def test_frame_source_and_sequence_errors(tmp_path, clip_seq):
    with pytest.raises(ValueError, match="data: unknown frame-source kind 'vodx'"):
        open_frame_source("vodx:/nonexistent")
    with pytest.raises(ValueError, match="neither a View-of-Delft folder"):
        open_frame_source(str(tmp_path))
    with pytest.raises(ValueError, match=r"gt_rel: sequence 's1' has 23 relative poses for 25 frames"):
        SequenceData("s1", clip_seq.frames, clip_seq.gt_rel[:-1]).validate()
    with pytest.raises(ValueError, match=r"frames: sequence 'e' has 0 frame"):
        SequenceData("e", [], np.zeros((0, 4, 4))).validate()
    with pytest.raises(ValueError, match="source: no sequences"):
        evaluate_source([], [Oracle()], tmp_path / "o", progress=False)
    with pytest.raises(ValueError, match="predictors: nothing"):
        evaluate_source([clip_seq], [], tmp_path / "o")

    class Broken(Oracle):
        name = "broken"

        def predict(self, seq, k, init):
            return PairPrediction(np.full((4, 4), np.nan))

    with pytest.raises(ValueError, match="predictor 'broken' gave a non-finite"):
        evaluate_source([clip_seq], [Broken()], tmp_path / "o", progress=False)


def test_run_dirs_are_unique_and_latest_moves(tmp_path):
    a = make_run_dir(tmp_path)
    b = make_run_dir(tmp_path)
    assert a != b and a.is_dir() and b.is_dir()
    assert not (tmp_path / "latest").exists()  # a run is marked only once complete
    mark_latest(b)
    assert (tmp_path / "latest").resolve() == b.resolve()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_confidence_overlay_checks_its_inputs(tmp_path):
    from fourdrvo.eval import plots as viz

    img = np.zeros((40, 60, 3), np.uint8)
    with pytest.raises(ValueError, match="confidence: expected 3 values"):
        viz.plot_confidence_overlay(img, np.zeros((3, 2)), np.zeros(2), tmp_path / "c.png")
    with pytest.raises(ValueError, match="image: expected"):
        viz.plot_confidence_overlay(np.zeros((4, 4, 5)), np.zeros((3, 2)), np.zeros(3), tmp_path / "c.png")
    p = viz.plot_confidence_overlay(img, np.array([[10.0, 10], [500, 5], [20, 30]]), [0.1, 0.5, 0.9],
                                    tmp_path / "c.png", depth=[1.0, 1.0, -1.0])
    assert p.read_bytes()[:8] == PNG and sorted(os.listdir(tmp_path)) == ["c.png"]


def test_method_styles_stay_distinct_past_ten_methods():
    # matplotlib's default cycle repeats after 10 colours: an 11-method table drew two methods alike
    from fourdrvo.eval.plots import method_styles
    for n in (3, 11, 25):
        styles = method_styles([f"m{i}" for i in range(n)])
        keys = {(tuple(s["color"]), s["linestyle"]) for s in styles.values()}
        assert len(keys) == n
