"""One line naming the file or argument for every bad input and bad disk (issue: nothing silent):
the CLI's error handler, broken checkpoints and pointers, injected ENOSPC / EROFS at each write."""
import errno
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import fourdrvo.io as fio
from fourdrvo.cli import error_message, main
from fourdrvo.train.state import find_checkpoint, load_training_state, save_epoch

from test_checkpoint_faults import row, setup

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def run(tmp_path):
    """A run directory with epochs 1 and 2 (the tiny model of the fault tests)."""
    model, opt, sched, cfg = setup(tmp_path)
    rows = []
    for e in (1, 2):
        rows.append(row(e))
        save_epoch(str(tmp_path), model, opt, sched, e, rows, cfg)
    return tmp_path


def _files(root):
    return {os.path.relpath(os.path.join(d, n), root): open(os.path.join(d, n), "rb").read()
            for d, _, ns in os.walk(root) for n in ns}


# ------------------------------------------------------------------------------ the handler
class Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


@pytest.mark.parametrize("kind", ["pickle", "truncated", "empty", "garbage", "rng_type", "no_rng"])
def test_a_broken_state_file_is_one_line_naming_it(run, kind):
    path = str(run / "checkpoints" / "epoch_002.state.pt")
    good = torch.load(path, weights_only=True)
    if kind == "pickle":
        torch.save({"format": "fourdrvo-train-state-v1", "x": Evil()}, path)
    elif kind == "truncated":
        data = open(path, "rb").read()
        open(path, "wb").write(data[: len(data) // 2])
    elif kind == "empty":
        open(path, "wb").close()
    elif kind == "garbage":
        open(path, "wb").write(b"\x80\x02garbage" * 10)
    elif kind == "rng_type":
        torch.save({**good, "rng": {**good["rng"], "torch": [1, 2, 3]}}, path)
    elif kind == "no_rng":
        torch.save({k: v for k, v in good.items() if k != "rng"}, path)
    with pytest.raises(ValueError) as ei:
        load_training_state(path[: -len(".state.pt")])
    msg = error_message(ei.value)
    assert path in msg and "\n" not in msg
    if kind == "pickle":
        assert "refused" in msg
    if kind == "rng_type":
        assert "RNG state" in msg


@pytest.mark.parametrize("content, match", [
    ('{"epoch": 2}', "no 'checkpoint' key"),
    ('{"epoch": 2, "checkpoint": "../../elsewhere/epoch_002"}', "not a checkpoint of the run"),
    ('{"epoch": 2, "checkpoint": "epoch_009"}', "epoch_009.safetensors, which does not exist"),
    ("{not json", "not valid JSON"),
])
def test_a_bad_last_json_is_a_sentence_naming_it(run, content, match):
    p = run / "checkpoints" / "last.json"
    p.write_text(content)
    with pytest.raises((ValueError, FileNotFoundError), match=match) as ei:
        find_checkpoint(str(run))
    assert str(p) in error_message(ei.value)


def test_a_sidecar_without_its_hash_or_with_bad_weights_names_the_file(run):
    from fourdrvo.io import sha256_file
    from fourdrvo.model.checkpoint import load_checkpoint

    stem = str(run / "checkpoints" / "epoch_002")
    meta = json.load(open(stem + ".json"))
    json.dump({k: v for k, v in meta.items() if k != "weights_sha256"}, open(stem + ".json", "w"))
    with pytest.raises(ValueError, match=r"epoch_002\.json lacks the key 'weights_sha256'"):
        load_checkpoint(stem + ".safetensors")
    open(stem + ".safetensors", "wb").write(b"\xff" * 64)   # bad bytes, with a matching hash
    json.dump({**meta, "weights_sha256": sha256_file(stem + ".safetensors")}, open(stem + ".json", "w"))
    with pytest.raises(ValueError, match=r"epoch_002\.safetensors: not a readable safetensors file"):
        load_checkpoint(stem + ".safetensors")
    open(stem + ".json", "w").write("{")
    with pytest.raises(ValueError, match=r"epoch_002\.json: checkpoint sidecar is not valid JSON"):
        load_checkpoint(stem + ".safetensors")


def test_a_pointer_stands_for_its_checkpoint(run):
    from fourdrvo.model.checkpoint import load_checkpoint, resolve_pointer

    best = run / "checkpoints" / "best.json"
    assert resolve_pointer(str(best)) == str(run / "checkpoints" / "epoch_002.safetensors")
    model, meta = load_checkpoint(str(best))
    assert meta["extra"]["epoch"] == 2


def test_a_dataloader_worker_error_is_unwrapped_to_its_line():
    from torch.utils.data import DataLoader, Dataset

    class Bad(Dataset):
        def __len__(self):
            return 2

        def __getitem__(self, i):
            raise ValueError("/data/radar/00007.bin: 13 bytes, not a multiple of 28")

    with pytest.raises(ValueError) as ei:
        list(DataLoader(Bad(), num_workers=1))
    assert "Traceback" in str(ei.value)  # torch's wrapping, what the handler must undo
    assert error_message(ei.value) == "/data/radar/00007.bin: 13 bytes, not a multiple of 28"


def test_an_unexpected_error_is_one_line_without_traceback(monkeypatch, capsys):
    import fourdrvo.cli.doctor as doctor

    def boom(args):
        raise RuntimeError("something\nbroke")

    monkeypatch.setattr(doctor, "run", boom)
    monkeypatch.delenv("FOURDRVO_DEBUG", raising=False)
    assert main(["doctor"]) == 1
    err = capsys.readouterr().err
    assert err.strip() == "fourdrvo doctor: error: RuntimeError: something broke (FOURDRVO_DEBUG=1 shows the traceback)"


def test_predict_sequence_names_predictor_sequence_and_frame():
    from fourdrvo.eval.pipeline import predict_sequence
    from fourdrvo.records import PairPrediction, SequenceData

    class NaNNet:
        name = "4drvo-net"

        def reset(self):
            pass

        def predict(self, seq, k, init):
            if k == 2:
                raise torch.linalg.LinAlgError("linalg.svd: The algorithm failed to converge")
            return PairPrediction(np.eye(4))

    frames = [np.zeros((5, 7)) for _ in range(5)]
    seq = SequenceData("03", frames, np.tile(np.eye(4), (4, 1, 1)))
    with pytest.raises(ValueError, match="predictor '4drvo-net' failed on sequence '03', frame 2: linalg.svd"):
        predict_sequence(NaNNet(), seq, progress=False)


def test_golden_model_check_never_runs_a_pickle():
    src = open(os.path.join(ROOT, "tools", "golden_model_check.py")).read()
    calls = [line for line in src.splitlines() if "torch.load(" in line]
    assert calls and all("weights_only=True" in c for c in calls)


# ------------------------------------------------------------------------- injected disk errors
def _fail_at(monkeypatch, n, err, name=None):
    """os.replace (the commit step of atomic_write) fails on its n-th call (counting only those
    whose target is called ``name``, where given) with ``err``."""
    real = os.replace
    count = [0]

    def replace(src, dst):
        count[0] += name is None or os.path.basename(dst) == name
        if count[0] == n and (name is None or os.path.basename(dst) == name):
            raise OSError(err, os.strerror(err))
        return real(src, dst)

    monkeypatch.setattr(fio.os, "replace", replace)
    return count


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EROFS])
def test_a_disk_error_at_each_write_of_an_epoch_names_the_file_and_damages_nothing(run, monkeypatch, err):
    model, opt, sched, cfg = setup(run)
    rows = [row(1), row(2)]
    n_writes = 7  # weights, sidecar, state, log.jsonl, log.csv, best.json, last.json
    for n in range(1, n_writes + 1):
        before = _files(run)
        count = _fail_at(monkeypatch, n, err)
        with pytest.raises(OSError) as ei:
            save_epoch(str(run), model, opt, sched, 3, rows + [row(3)], cfg)
        monkeypatch.undo()
        msg = error_message(ei.value)
        assert msg.startswith(str(run)) and os.strerror(err) in msg and "\n" not in msg
        after = _files(run)
        # every file that existed is intact unless this very epoch replaced it already
        for rel, data in before.items():
            if not rel.startswith("checkpoints/epoch_003") and after.get(rel) != data:
                assert rel in ("log.jsonl", "log.csv", "checkpoints/best.json") and n > 4, (n, rel)
        assert not [r for r in after if os.path.basename(r).startswith(".tmp-")]
        assert find_checkpoint(str(run)).endswith("epoch_002")
        assert count[0] == n
    # one more write than the protocol has: it succeeds
    save_epoch(str(run), model, opt, sched, 3, rows + [row(3)], cfg)
    assert find_checkpoint(str(run)).endswith("epoch_003")


def _eval_dirs(tmp_path):
    from test_eval_cli import drive

    for d in ("gt", "a"):
        fio.write_kitti(tmp_path / d / "s.txt", drive(30, 0.5 if d == "gt" else 0.55))
    return ["eval", "--gt", str(tmp_path / "gt"), "--pred", f"a={tmp_path / 'a'}", "--out", str(tmp_path / "res")]


def test_eval_disk_error_at_each_write_is_one_line_and_latest_stays(tmp_path, monkeypatch, capsys):
    args = _eval_dirs(tmp_path)
    assert main(args) == 0
    good = os.readlink(tmp_path / "res" / "latest")
    count = [0]
    real = os.replace

    def counting(src, dst):
        count[0] += 1
        return real(src, dst)

    monkeypatch.setattr(fio.os, "replace", counting)
    assert main(args) == 0
    monkeypatch.undo()
    n_writes = count[0]
    assert n_writes > 5
    good = os.readlink(tmp_path / "res" / "latest")
    capsys.readouterr()
    for n in range(1, n_writes + 1):
        _fail_at(monkeypatch, n, errno.ENOSPC)
        assert main(args) == 2
        monkeypatch.undo()
        err = capsys.readouterr().err.strip()
        assert err.startswith("fourdrvo eval: error: ") and "No space left on device" in err, err
        assert "\n" not in err and str(tmp_path / "res") in err
        assert os.readlink(tmp_path / "res" / "latest") == good, n  # never moved off the complete run
        assert (tmp_path / "res" / good / "table.json").is_file()


def _fail_open_at(monkeypatch, n, err):
    """The n-th file ``fourdrvo.io.write_file`` opens fails to write with ``err`` (no file name)."""
    count = [0]

    class Full:
        def __init__(self, path, mode):
            self.f = open(path, mode)

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.f.close()

        def write(self, data):
            raise OSError(err, os.strerror(err))

    def fake_open(path, mode="r", *a, **kw):
        count[0] += 1
        return Full(path, mode) if count[0] == n else open(path, mode, *a, **kw)

    monkeypatch.setattr(fio, "open", fake_open, raising=False)
    return count


SYNTH = ["synth", "--clips", "1", "--frames", "2", "--image-size", "64", "40", "--lidar-points", "8", "--no-progress"]


def test_synth_disk_error_at_each_write_is_one_line_naming_the_file(tmp_path, monkeypatch, capsys):
    count = _fail_open_at(monkeypatch, 0, errno.ENOSPC)
    assert main(SYNTH + ["--out", str(tmp_path / "ok")]) == 0
    n_writes = count[0]
    # 2 scans + 2 x (calib, pose, image) per frame, the clip list, its rig record, the split and the
    # manifest twice (incomplete first, complete last)
    assert n_writes == 2 * 8 + 5
    capsys.readouterr()
    for n in range(1, n_writes + 1):
        _fail_open_at(monkeypatch, n, errno.ENOSPC if n % 2 else errno.EROFS)
        assert main(SYNTH + ["--out", str(tmp_path / f"s{n}")]) == 2
        monkeypatch.undo()
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"fourdrvo synth: error: {tmp_path / f's{n}'}") and "\n" not in err, err
        assert os.strerror(errno.ENOSPC if n % 2 else errno.EROFS) in err



@pytest.mark.parametrize("args, says", [
    (["--clips", "-1"], "n_clips: must be an integer >= 1, got -1"),
    (["--clips", "0"], "n_clips: must be an integer >= 1, got 0"),
    (["--image-size", "0", "10"], "image_size: expected two integers >= 16 (W, H), got (0, 10)"),
    (["--workers", "0"], "--workers: expected a positive integer, got 0"),
    (["--split", "0.9", "0.2", "0"], "split: expected three fractions in [0, 1] summing to 1 (train, val, test), "
                                     "got (0.9, 0.2, 0.0)")])
def test_synth_refuses_bad_counts_and_sizes_in_one_line_writing_nothing(tmp_path, capsys, args, says):
    out = tmp_path / "o"
    assert main(SYNTH + ["--out", str(out)] + args) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"fourdrvo synth: error: {says}"
    assert not out.exists()

def test_demo_disk_error_writing_its_cache_names_the_file_and_keeps_a_complete_cache(tmp_path, monkeypatch, capsys):
    import dataclasses

    import fourdrvo.data.synthetic.generate as G
    from fourdrvo.cli import demo

    real = G.generate_dataset
    monkeypatch.setattr(G, "generate_dataset", lambda out, cfg, **kw: real(
        out, dataclasses.replace(cfg, image_size=(64, 40)), **{**kw, "workers": 0}))
    root = str(tmp_path / "clip")
    demo.ensure_clip(root, 20, 7, False)
    before = _files(root)
    # other parameters: the cache is regenerated, and the manifest write (the last) fails
    _fail_at(monkeypatch, 1, errno.ENOSPC, name="demo.json")
    with pytest.raises(OSError) as ei:
        demo.ensure_clip(root, 21, 7, False)
    msg = error_message(ei.value)
    assert msg.endswith("demo.json: No space left on device") and "clip.tmp" in msg
    assert not os.path.exists(root) or _files(root) == before
