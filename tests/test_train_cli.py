"""fourdrvo train from the command line: a copied run resumes into its copy, the log header covers
every column from epoch 1, a broken state file under --resume is one line."""
import csv
import dataclasses
import json
import os
import re
import shutil

import pytest

from fourdrvo.cli import main
from fourdrvo.data.synthetic.generate import SynthConfig, generate_dataset
from fourdrvo.train.state import LOG_COLUMNS

from test_train import SMALL


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli_train")
    data = root / "data"
    generate_dataset(str(data), SynthConfig(n_clips=2, n_frames=8, seed=5, image_size=(64, 40), lidar_points=8),
                     progress=False)
    cfg = root / "cfg.json"
    cfg.write_text(json.dumps({"model": SMALL, "batch_size": 2, "max_steps_per_epoch": 1, "max_val_pairs": 2,
                               "val_split": "test", "device": "cpu", "seed": 3, "lr_step": 2}))
    run = root / "run"
    assert main(["train", "--config", str(cfg), "--data", str(data), "--out", str(run), "--epochs", "1",
                 "--workers", "0", "--no-progress", "--set", "val_every=3"]) == 0
    return root, run


def test_a_copied_run_resumes_into_its_copy(trained):
    root, run = trained
    run2 = root / "run2"
    shutil.copytree(run, run2, symlinks=True)
    before = sorted(os.listdir(run / "checkpoints"))
    assert main(["train", "--resume", str(run2), "--set", "epochs=3", "--no-progress"]) == 0
    assert sorted(os.listdir(run / "checkpoints")) == before  # the original is untouched
    assert "epoch_003.safetensors" in os.listdir(run2 / "checkpoints")
    assert json.load(open(run2 / "checkpoints" / "last.json"))["epoch"] == 3
    # val_every=3: epoch 2 has no validation, epochs 1 (the first run's last) and 3 have; one header
    # for all from the start
    with open(run2 / "log.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == list(LOG_COLUMNS) and len(rows) == 4
    assert all(len(r) == len(LOG_COLUMNS) for r in rows)
    v = LOG_COLUMNS.index("val_score")
    assert rows[1][v] != "" and rows[2][v] == "" and rows[3][v] != ""
    scores = {int(r[0]): float(r[v]) for r in rows[1:] if r[v]}
    assert json.load(open(run2 / "checkpoints" / "best.json"))["epoch"] == min(scores, key=scores.get)
    # the curves of the whole log, the epoch before the resume included
    png = run2 / "curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [f for f in os.listdir(run2) if f.startswith(".") or f.endswith(".tmp")]


def test_a_run_from_before_the_augmentation_fields_resumes_with_the_augmentation_it_had(trained, tmp_path):
    """Its config.json has no aug_trans: it trained with the translation augmentation of that time,
    and an exact resume keeps it (a new run gets aug_trans 0)."""
    import argparse

    from fourdrvo.cli.train import add_arguments, config_from_args

    root, run = trained
    old = tmp_path / "old"
    shutil.copytree(run, old, symlinks=True)
    stored = json.load(open(old / "config.json"))
    assert stored["aug_trans"] == [0.0, 0.0, 0.0]
    json.dump({k: v for k, v in stored.items() if k not in ("aug_trans", "aug_rot_deg")}, open(old / "config.json", "w"))
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    cfg = config_from_args(parser.parse_args(["--resume", str(old)]))
    assert list(cfg.aug_trans) == [0.5, 0.3, 0.1] and list(cfg.aug_rot_deg) == [0.5, 0.5, 3.0]
    assert list(config_from_args(parser.parse_args(["--resume", str(run)])).aug_trans) == [0.0, 0.0, 0.0]


def test_training_curves_draw_every_epoch_and_leave_gaps_where_validation_was_skipped():
    import numpy as np
    from fourdrvo.eval.plots import training_curves_figure

    rows = [{"epoch": 1, "lr": 1e-3, "train_loss": -1.0, "val_t_rel": 0.3, "val_r_rel": 0.5, "val_score": 0.8},
            {"epoch": 2, "lr": 1e-3, "train_loss": -2.0},
            {"epoch": 3, "lr": 1e-4, "train_loss": -3.0, "val_t_rel": 0.2, "val_r_rel": 0.4, "val_score": 0.6}]
    fig = training_curves_figure(rows)
    lines = {ln.get_label(): ln for ax in fig.axes for ln in ax.get_lines()}
    assert list(lines["train_loss"].get_xdata()) == [1, 2, 3]
    score = np.asarray(lines["val_score"].get_ydata(), dtype=float)
    assert score[0] == 0.8 and np.isnan(score[1]) and score[2] == 0.6
    assert "best epoch 3" in lines
    with pytest.raises(ValueError, match="no epoch rows"):
        training_curves_figure([])


def test_a_resume_with_nothing_left_to_train_is_one_line_and_writes_nothing(trained, tmp_path, capsys):
    # epochs at or below the run's last epoch used to train nothing and exit 0
    _, run = trained
    run4 = tmp_path / "run4"
    shutil.copytree(run, run4, symlinks=True)
    before = {f: (run4 / f).read_bytes() for f in ("config.json", "log.csv")}
    assert main(["train", "--resume", str(run4), "--set", "epochs=1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("fourdrvo train: error: epochs: the resumed run is already at epoch 1 of 1; nothing to train "
                   "(--set epochs=N with N > 1 continues it)")
    assert {f: (run4 / f).read_bytes() for f in before} == before


def test_a_config_file_beside_resume_is_refused_before_it_replaces_the_run_settings(trained, tmp_path, capsys):
    # --config used to replace the stored settings (a file with epochs 24 / lr_step 8 turned a run of
    # epochs 120 / lr_step 40 into one that stopped at once, or changed its schedule)
    root, run = trained
    run5 = tmp_path / "run5"
    shutil.copytree(run, run5, symlinks=True)
    assert main(["train", "--config", str(root / "cfg.json"), "--resume", str(run5), "--set", "epochs=2",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fourdrvo train: error: --config: a resumed run keeps the settings in its config.json")
    assert json.load(open(run5 / "checkpoints" / "last.json"))["epoch"] == 1


def test_a_broken_state_under_resume_is_one_line(trained, tmp_path, capsys):
    _, run = trained
    run3 = tmp_path / "run3"
    shutil.copytree(run, run3, symlinks=True)
    p = run3 / "checkpoints" / "epoch_001.state.pt"
    p.write_bytes(p.read_bytes()[:100])
    assert main(["train", "--resume", str(run3), "--set", "epochs=2", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fourdrvo train: error: resume: ") and str(p) in err and "\n" not in err



@pytest.mark.parametrize("key, value, says", [
    ("epochs", -1, "epochs must be an integer >= 1, got -1"), ("batch_size", 0, "batch_size must be an integer >= 1"),
    ("lr", -1.0, "lr must be a finite number >= 0"), ("lr", float("inf"), "lr must be a finite number >= 0"),
    ("lr", "1e-3", "lr must be a finite number >= 0, got '1e-3'"),   # PyYAML reads 1e-3 as a string
    ("workers", -2, "workers must be an integer >= 0"), ("epochs", True, "epochs must be an integer"),
    ("grad_clip", -1.0, "grad_clip must be a finite number >= 0"),
    ("aug_still_m", -0.01, "aug_still_m must be a finite number >= 0"),
    ("aug_reverse", 1.5, "aug_reverse must be a probability in [0, 1], got 1.5"),
    ("aug_reverse", float("nan"), "aug_reverse must be a probability in [0, 1]"),
    ("aug_trans", [0.1, 0.1], "aug_trans must be 3 finite numbers >= 0 (x, y, z), got [0.1, 0.1]"),
    ("aug_rot_deg", [1.0, -1.0, 3.0], "aug_rot_deg must be 3 finite numbers >= 0"),
    ("aug_rot_deg", [1.0, float("nan"), 3.0], "aug_rot_deg must be 3 finite numbers >= 0")])
def test_train_config_names_a_number_it_cannot_use(key, value, says):
    from fourdrvo.train.config import _FLOAT_RANGE, _INT_MIN, TrainConfig

    assert set(_INT_MIN) | set(_FLOAT_RANGE) <= {f.name for f in dataclasses.fields(TrainConfig)}
    with pytest.raises(ValueError, match=re.escape(f"train config: {says}")):
        TrainConfig(**{key: value})


def test_train_refuses_zero_epochs_in_one_line_before_writing(tmp_path, capsys):
    data, out = tmp_path / "data", tmp_path / "run"
    generate_dataset(str(data), SynthConfig(n_clips=1, n_frames=3, seed=1, image_size=(64, 40), lidar_points=0),
                     progress=False)
    assert main(["train", "--data", str(data), "--out", str(out), "--set", "epochs=0"]) == 2
    assert capsys.readouterr().err.strip() == "fourdrvo train: error: train config: epochs must be an integer >= 1, got 0"
    assert not out.exists()
