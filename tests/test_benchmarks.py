"""The benchmark scripts stay runnable: every op case module imports and builds its cases, and each
radar-scale CPU case runs once (a benchmark that rots silently is found here, not on the GPU)."""
import importlib
import importlib.util
import os
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

MODULES = ["fps", "knn", "gather", "deform_sample", "cost_volume", "cpu_peers"]


def test_every_op_case_module_is_listed():
    """bench_ops runs every module of op_cases: MODULES (the ones smoke-run below) must be all of them."""
    import pkgutil

    from benchmarks import op_cases
    assert sorted(m.name for m in pkgutil.iter_modules(op_cases.__path__)) == sorted(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_op_cases_build_and_run_at_radar_scale(name):
    mod = importlib.import_module(f"benchmarks.op_cases.{name}")
    cases = mod.cases("cpu")
    if name == "cpu_peers" and not any(importlib.util.find_spec(p) for p in ("torch_cluster", "fpsample")):
        assert cases == [], "cpu_peers has rows although no peer is installed"
        pytest.skip("no CPU peer (torch_cluster, fpsample) installed")
    assert cases, name
    radar = [c for c in cases if c.scale == "radar" and c.cpu]
    assert radar, f"{name}: no radar-scale CPU case"
    for case in radar[:3]:
        for impl, fn in list(case.impls.items())[:2]:  # ours and the first baseline
            out = fn()
            if isinstance(out, torch.Tensor):
                assert torch.isfinite(out.float()).all(), (case.op, impl)


def test_bench_model_and_count_ops_import():
    for name in ("benchmarks.bench_model", "benchmarks.count_ops", "benchmarks.bench_synth"):
        importlib.import_module(name)


def test_bench_model_cpu_smoke_run(tmp_path):
    """Every CPU row of the model benchmark runs (tiny config, few runs) and lands in its result
    file, with a per-module breakdown for each backend (one profiled forward: parsing the
    profiler's events is most of this benchmark's time)."""
    import json

    from benchmarks import bench_model
    assert bench_model.main(["--device", "cpu", "--quick", "--runs", "2", "--reference-runs", "1", "--profile-reps", "1",
                             "--num-points", "64", "--image-size", "64", "96", "--out", str(tmp_path)]) == 0
    (js,) = [p for p in tmp_path.iterdir() if p.suffix == ".json"]
    result = json.loads(js.read_text())
    rows = result["rows"]
    assert {r["row"] for r in rows} == {"eager", "eager, BN folded", "predictor pair (eager, BN folded, incl. copies)"}
    assert all(r["status"] == "ok" and r["median_ms"] > 0 for r in rows), rows
    for backend in ("custom", "reference"):
        got = [r for r in result["breakdown"] if r["backend"] == backend]
        assert [r["module"] for r in got] == [m for m in bench_model.LABELS if m in {r["module"] for r in got}] and len(got) == len(bench_model.LABELS), got
        assert all(r["calls_per_forward"] >= 1 and r["cpu_ms"] > 0 for r in got), got


def test_bench_model_breakdown_merges_host_region_and_gpu_annotation():
    from benchmarks.bench_model import merge_breakdown
    events = [  # what key_averages gives on CUDA for 4 profiled forwards: two events per label
        {"module": "fusion", "backend": "custom", "calls": 4, "cpu_us": 8000.0, "device_us": 2000.0},
        {"module": "fusion", "backend": "custom", "calls": 4, "cpu_us": 0.0, "device_us": 7600.0},
        {"module": "radar_pointnet", "backend": "custom", "calls": 8, "cpu_us": 400.0, "device_us": 0.0},
    ]
    rows = merge_breakdown(events, reps=4)
    assert [r["module"] for r in rows] == ["radar_pointnet", "fusion"]  # model order
    fusion = rows[1]
    assert fusion["calls_per_forward"] == 1
    assert (fusion["cpu_ms"], fusion["kernel_ms"], fusion["gpu_span_ms"]) == (2.0, 0.5, 1.9)
    assert rows[0]["calls_per_forward"] == 2 and rows[0]["gpu_span_ms"] == 0.0


def test_l2_gather_ceiling_cpu_smoke_run(tmp_path):
    """The L2 gather ceiling probe runs (tiny scale) and writes both rows with a positive rate."""
    import json

    from benchmarks import l2_gather_ceiling
    assert l2_gather_ceiling.main(["--device", "cpu", "--runs", "2", "--scale", "0.0005", "--out", str(tmp_path)]) == 0
    (js,) = [p for p in tmp_path.iterdir() if p.suffix == ".json"]
    rows = json.loads(js.read_text())["rows"]
    assert len(rows) == 2 and all(r["median_ms"] > 0 and r["effective_TB_per_s"] > 0 for r in rows), rows


def test_call_overhead_cpu_smoke_run(tmp_path):
    """The call-overhead benchmark times every op both ways and writes one row per op."""
    import json

    from benchmarks import bench_call_overhead
    assert bench_call_overhead.main(["--repeats", "1", "--calls", "3", "--out", str(tmp_path)]) == 0
    (js,) = [p for p in tmp_path.iterdir() if p.suffix == ".json"]
    rows = json.loads(js.read_text())["rows"]
    ops = [r for r in rows if not r["op"].startswith("autograd floor")]
    assert {r["op"] for r in ops} >= {"gather", "knn", "cost_volume_first_layer", "deform_sample"}
    assert all(r["public_us"] > 0 and r["through_autograd_us"] > 0 for r in ops), rows
    with_grads = {r["op"] for r in ops if r.get("fwd_bwd_us", 0) > 0}
    assert with_grads == {"cost_volume_preact", "cost_volume_first_layer", "softmax_aggregate", "deform_sample"}, rows
    (floor,) = [r for r in rows if r["op"].startswith("autograd floor")]
    assert floor["fwd_bwd_us"] > 0


def test_environment_commit_override(monkeypatch):
    """FOURDRVO_COMMIT names the commit where the checkout's .git is stale (the GPU machine's)."""
    from benchmarks import common
    monkeypatch.setenv("FOURDRVO_COMMIT", "abc1234")
    assert common.environment("cpu")["commit"] == "abc1234"
    monkeypatch.delenv("FOURDRVO_COMMIT")
    assert common.environment("cpu")["commit"] != "abc1234"


def test_bench_model_training_rows_on_cpu(tmp_path):
    """``--only-train`` on the CPU: the eager step is timed (custom backend only by default: the
    reference step spent a whole GPU call); the CUDA-graph row says why it cannot run."""
    import json

    from benchmarks import bench_model
    assert bench_model.main(["--device", "cpu", "--quick", "--runs", "2", "--only-train", "--train-sweep", "2",
                             "--num-points", "64", "--image-size", "64", "96", "--out", str(tmp_path)]) == 0
    (js,) = [p for p in tmp_path.iterdir() if p.suffix == ".json"]
    assert js.name.endswith("-train.json")
    all_rows = json.loads(js.read_text())["rows"]
    assert [r["backend"] for r in all_rows] == ["custom", "custom"]
    rows = {r["row"]: r for r in all_rows}
    assert set(rows) == {"train step (fwd+bwd+Adam)", "train step (CUDA graph)"}
    assert rows["train step (fwd+bwd+Adam)"]["status"] == "ok"
    graph = rows["train step (CUDA graph)"]
    assert graph["batch"] == 2 and graph["status"].startswith("failed: RuntimeError: cuda_graph=on")
    assert "needs a CUDA device" in graph["status"]


def test_bench_model_graph_training_summary_picks_the_best_batch():
    from benchmarks.bench_model import graph_training_summary
    rows = [{"row": "train step (CUDA graph)", "batch": 8, "median_ms": 10.0, "pairs_per_s": 800.0, "status": "ok"},
            {"row": "train step (CUDA graph)", "batch": 32, "median_ms": 20.0, "pairs_per_s": 1600.0, "status": "ok"},
            {"row": "train step (CUDA graph)", "batch": 64, "status": "failed: OutOfMemoryError: ..."},
            {"row": "train step (fwd+bwd+Adam)", "batch": 8, "median_ms": 50.0, "pairs_per_s": 9000.0, "status": "ok"}]
    assert graph_training_summary(rows) == {"train_graph_b8_median_ms": 10.0,
                                            "train_graph_best": {"batch": 32, "pairs_per_s": 1600.0}}
    assert graph_training_summary(rows[2:]) == {}


def test_bench_ops_quick_writes_only_at_the_end(tmp_path, monkeypatch):
    """--quick times radar-scale cases only, and the result files appear only once every row is
    measured (no partial files from a run that is stopped)."""
    from benchmarks import bench_ops
    real = bench_ops.time_fn
    scales = []

    def spy(fn, device, **kw):
        assert not any(tmp_path.iterdir()), "a result file was written before the run ended"
        return real(fn, device, runs=2, warmup=1, min_runs=2, budget_s=0.05)

    monkeypatch.setattr(bench_ops, "time_fn", spy)
    orig_cases = bench_ops.all_cases
    monkeypatch.setattr(bench_ops, "all_cases",
                        lambda *a: (scales.append(c.scale) or c for c in orig_cases(*a)))
    assert bench_ops.main(["--device", "cpu", "--quick", "--only", "gather", "--out", str(tmp_path)]) == 0
    assert scales and set(scales) == {"radar"}
    names = sorted(p.name for p in tmp_path.iterdir())
    assert len(names) == 2 and names[0].endswith(".json") and names[1].endswith(".md"), names
    assert not any(n.startswith(".tmp-") for n in names)


def test_results_default_to_an_untracked_folder():
    from benchmarks import common
    assert common.RESULTS_DIR == os.path.join(ROOT, "runs", "benchmarks")
    with open(os.path.join(ROOT, ".gitignore")) as f:
        assert "/runs/" in f.read().split()


def _fpsample_equal_to_ours(p, k, theirs):
    """fpsample's bucket FPS starts from its own reordering's point 0: ours started at its first
    pick must then pick the same points in the same order (both are exact FPS)."""
    import fourdrvo_ops
    for b, t in enumerate(theirs):
        t = torch.as_tensor(t.astype("int64"))
        ours = fourdrvo_ops.furthest_point_sample(p[b:b + 1], k, None, t[:1])[0]
        assert torch.equal(ours, t), b


@pytest.mark.parametrize("peer", ["torch_cluster", "fpsample"])
def test_cpu_peer_rows_run_and_agree_with_ours(peer):
    """The rows of benchmarks/op_cases/cpu_peers.py (present only where the peer is installed) run
    and compute what ours computes: a peer row that measures something else would be a wrong
    comparison."""
    pytest.importorskip(peer)
    from benchmarks.op_cases import cpu_peers
    rows = [c for c in cpu_peers.cases("cpu", ("radar",)) if peer in c.impls]
    assert rows, f"{peer} is installed but no radar case of cpu_peers has a {peer} row"
    for case in rows:
        assert peer in case.meta["peers"]
        ours, theirs = case.impls["ours"](), case.impls[peer]()
        if case.op == "knn":  # torch_cluster: [2, E] edges, the same neighbour sets as ours
            _, idx = ours
            B, M, k = idx.shape
            col = theirs[1].view(B, M, k) - (torch.arange(B) * idx.shape[1])[:, None, None]
            assert torch.equal(col.sort(-1).values, idx.sort(-1).values), case.size
        elif peer == "fpsample":
            (p,) = case.meta["inputs"]
            _fpsample_equal_to_ours(p, ours.shape[1], theirs)
        else:  # torch_cluster fps: flat indices, the batch's clouds one after the other
            (p,) = case.meta["inputs"]
            B, k = ours.shape
            assert torch.equal(theirs.view(B, k) - torch.arange(B)[:, None] * p.shape[1], ours), case.size


@pytest.mark.parametrize("peer,op", [("torch_cluster", "knn"), ("fpsample", "fps")])
def test_bench_ops_cpu_puts_peer_over_ours_beside_each_peer_row(peer, op, tmp_path, monkeypatch):
    pytest.importorskip(peer)
    import json

    from benchmarks import bench_ops
    real = bench_ops.time_fn
    monkeypatch.setattr(bench_ops, "time_fn",
                        lambda fn, device, **kw: real(fn, device, runs=2, warmup=1, min_runs=2, budget_s=0.05))
    assert bench_ops.main(["--device", "cpu", "--quick", "--only", op, "--out", str(tmp_path)]) == 0
    (js,) = [p for p in tmp_path.iterdir() if p.suffix == ".json"]
    rows = [r for r in json.loads(js.read_text())["rows"] if r["impl"] == peer and "threads=" in r["size"]]
    assert rows, f"no cpu_peers row of {peer}"
    assert all(float(r["peer_over_ours"]) > 0 for r in rows), rows


def test_compare_ops_takes_each_sides_best_median_and_marks_slower_rows(tmp_path, capsys):
    import json

    spec = importlib.util.spec_from_file_location("compare_ops", os.path.join(ROOT, "benchmarks", "compare_ops.py"))
    cmp_ = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cmp_)

    def result(name, rows):
        path = tmp_path / name
        path.write_text(json.dumps({"env": {}, "rows": [
            {"op": op, "size": size, "scale": "radar", "impl": impl, "median_ms": ms} for op, size, impl, ms in rows]}))
        return str(path)

    new = [result("n1.json", [("knn", "8x256", "ours", 1.2), ("fps", "8x1024", "ours", 2.0),
                              ("knn", "8x256", "torch", 9.0), ("gather", "1x64", "ours", 0.5)]),
           result("n2.json", [("knn", "8x256", "ours", 1.0), ("fps", "8x1024", "ours", 2.2)])]
    old = [result("o1.json", [("knn", "8x256", "ours", 1.1), ("fps", "8x1024", "ours", 1.8),
                              ("deform", "1x1", "ours", 3.0)])]
    assert cmp_.main(["--new", *new, "--old", *old]) == 0
    out = capsys.readouterr().out
    knn = next(l for l in out.splitlines() if l.startswith("| knn"))
    fps = next(l for l in out.splitlines() if l.startswith("| fps"))
    assert "| 1 | 1.1 | 0.909 |" in knn and "SLOWER" not in knn          # best of 1.2 and 1.0
    assert "| 2 | 1.8 | 1.111 | SLOWER |" in fps
    assert "| gather | 1x64 | radar | only in new" in out and "| deform | 1x1 | radar | only in old" in out
    assert "2 rows compared, 1 more than 5% slower" in out
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert cmp_.main(["--new", str(bad), "--old", *old]) == 2
    assert "bad.json: not a bench_ops result file" in capsys.readouterr().err


def test_validation_bn_sensitivity_reestimates_only_the_batchnorm_statistics(tmp_path, capsys):
    from benchmarks.validation_bn_sensitivity import main, reestimate_batchnorm
    from fourdrvo.data.synthetic.generate import SynthConfig, generate_dataset
    from fourdrvo.model.checkpoint import save_checkpoint
    from fourdrvo.model.config import ModelConfig
    from fourdrvo.model.net import build_model
    from fourdrvo.train.config import TrainConfig
    from fourdrvo.train.loop import build_datasets

    data = tmp_path / "syn"
    generate_dataset(str(data), SynthConfig(n_clips=3, n_frames=5, seed=2, image_size=(320, 200), lidar_points=0),
                     progress=False)
    cfg = ModelConfig.from_dict({**ModelConfig().to_dict(), "num_points": 64, "image_size": [96, 160],
                                 "point_channels": [16, 16, 24, 32], "image_channels": [8, 16, 16, 24],
                                 "fusion_channels": 16, "k_group": 8, "dropout": 0.0})
    model = build_model(cfg)
    train_ds, _ = build_datasets(TrainConfig(data=str(data), augment=True), cfg)
    weights = {k: v.clone() for k, v in model.state_dict().items() if "running" not in k and "num_batches" not in k}
    stats = {k: v.clone() for k, v in model.state_dict().items() if k.endswith("running_mean")}
    assert reestimate_batchnorm(model, train_ds, batches=50, batch_size=2) == len(train_ds) // 2
    after = model.state_dict()
    assert not model.training
    assert all(torch.equal(after[k], v) for k, v in weights.items())
    assert any(not torch.equal(after[k], v) for k, v in stats.items())
    again = build_model(cfg)
    again.load_state_dict({k: v for k, v in weights.items()}, strict=False)
    reestimate_batchnorm(again, train_ds, batches=50, batch_size=2)
    # seeded batches and augmentation: the same statistics again
    assert all(torch.equal(again.state_dict()[k], after[k]) for k in stats)

    ckpt = tmp_path / "m.safetensors"
    save_checkpoint(build_model(cfg), str(ckpt))
    assert main([str(ckpt), "--data", str(data), "--batches", "2", "--batch-size", "2"]) == 0
    rows = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| m.safetensors")]
    assert [r.split(" | ")[1] for r in rows] == ["as saved", "re-estimated (2 batches)"]
