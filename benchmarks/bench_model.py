"""End-to-end benchmark of 4DRVO-Net: one frame pair (B=1, N=256, 640x400) and friends.

Rows (each with median and p90 over >= 100 timed runs after warm-up; CUDA events on the GPU):
  * eager B=1, per op backend ("custom" = fourdrvo_ops, "reference" = pure PyTorch), same run;
  * GPU: torch.compile B=1 (fullgraph), CUDA-graph replay of the whole forward B=1 (also BN folded,
    and through ``Predictor`` with its host copies), B=64
    throughput (frame pairs/s), training step at batch 8 (forward + loss + backward + fused Adam, as
    ``fourdrvo train`` builds it), the training step replayed from a CUDA graph
    (``fourdrvo.train.captured_step``) over a batch-size sweep (``--train-sweep``, default 8,16,32,64;
    frame pairs/s of training), optionally the step under ``torch.compile`` (``--train-compile``);
  * CPU: eager B=1 with the reported number of torch threads (2 by default), optional training step;
  * a per-module breakdown from the model's profiler labels (radar_pointnet, image_pyramid,
    fusion, cost_volume, confidence, pose_head, refinement).
The custom backend falls back to the reference for any op this build of fourdrvo_ops does not
export yet; the fallback list is written into the results, so a number is never mislabelled.

    python benchmarks/bench_model.py --device cpu --quick
    python benchmarks/bench_model.py --device cuda --runs 200
    python benchmarks/bench_model.py --device cuda --only-train      # the training-step rows only
Results: JSON + Markdown under --out (default runs/benchmarks/, untracked), named model-<device>-<date>,
with device, torch, CUDA, commit.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import traceback
from typing import Callable, Dict, List, Optional

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from common import device_slug, environment, markdown_table, time_fn, write_atomic  # noqa: E402

from fourdrvo.inference import Predictor  # noqa: E402
from fourdrvo.inference.graphed import GraphedForward  # noqa: E402
from fourdrvo.model import FourDRVONet, ModelConfig, fold_batchnorm, get_backend  # noqa: E402
from fourdrvo.model.backend import OpBackend  # noqa: E402
from fourdrvo.train.captured_step import CapturedTrainStep  # noqa: E402

LABELS = ["radar_pointnet", "image_pyramid", "fusion", "cost_volume", "confidence", "pose_head", "refinement"]
COLUMNS = ["row", "backend", "batch", "median_ms", "p90_ms", "runs", "pairs_per_s", "status"]
BREAKDOWN_COLUMNS = ["module", "backend", "calls_per_forward", "cpu_ms", "kernel_ms", "gpu_span_ms"]

# View-of-Delft camera (fx = fy = 1495.47 at 1936x1216) and radar extrinsics, scaled to the input.
VOD_K = [[1495.468642, 0.0, 961.272442], [0.0, 1495.468642, 624.89592], [0.0, 0.0, 1.0]]
VOD_T_CAM_RADAR = [[-0.013857, -0.9997468, 0.01772762, 0.05283124],
                   [0.10934269, -0.01913807, -0.99381983, 0.98100483],
                   [0.99390751, -0.01183297, 0.1095802, 1.44445002],
                   [0.0, 0.0, 0.0, 1.0]]


def make_batch(B: int, cfg: ModelConfig, device: str, seed: int = 0) -> Dict[str, torch.Tensor]:
    """A VoD-like frame-pair batch: points in the camera field of view up to 60 m."""
    g = torch.Generator().manual_seed(seed)
    H, W = cfg.image_size
    N = cfg.num_points

    def cloud():
        r = 3.0 + 57.0 * torch.rand(B, N, generator=g)
        az = (torch.rand(B, N, generator=g) - 0.5) * math.radians(60)
        x, y = r * torch.cos(az), r * torch.sin(az)
        z = torch.rand(B, N, generator=g) * 3.0 - 1.0
        v = torch.randn(B, N, generator=g) * 3.0
        rcs = torch.randn(B, N, generator=g) * 10.0
        return torch.stack([x, y, z, v, rcs], -1)

    K = torch.tensor(VOD_K)
    K[0] *= W / 1936.0
    K[1] *= H / 1216.0
    pc1 = cloud()
    batch = {"pc1": pc1, "pc2": pc1 + 0.05 * torch.randn(pc1.shape, generator=g),
             "img1": torch.rand(B, 3, H, W, generator=g), "img2": torch.rand(B, 3, H, W, generator=g),
             "K": K.expand(B, 3, 3).clone(), "T_cam_radar": torch.tensor(VOD_T_CAM_RADAR).expand(B, 4, 4).clone(),
             "euler_gt": 0.01 * torch.randn(B, 3, generator=g), "t_gt": torch.randn(B, 3, generator=g)}
    return {k: v.to(device) for k, v in batch.items()}


def make_backend(name: str) -> OpBackend:
    return get_backend("custom", fallback="reference") if name == "custom" else get_backend(name)


def train_optimizer(model: FourDRVONet, device: str) -> torch.optim.Optimizer:
    """Adam as ``fourdrvo train`` builds it (``make_optimizer``): fused on CUDA."""
    return torch.optim.Adam(model.parameters(), lr=1e-4, fused=device.startswith("cuda") or None)


def _status(exc: BaseException) -> str:
    line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return f"failed: {type(exc).__name__}: {line[:160]}"


class Bench:
    def __init__(self, args, device: str) -> None:
        self.args, self.device = args, device
        self.rows: List[Dict[str, object]] = []
        self.cfg = ModelConfig(num_points=args.num_points, image_size=tuple(args.image_size))
        torch.manual_seed(0)
        self.model = FourDRVONet(self.cfg, "reference").to(device).eval()

    # ---- helpers -------------------------------------------------------------------------------
    def timed(self, row: str, backend: str, batch: int, fn: Callable[[], object], budget: float,
              warmup: int = 5, pairs: Optional[int] = None) -> Optional[Dict[str, object]]:
        rec: Dict[str, object] = {"row": row, "backend": backend, "batch": batch}
        try:
            runs = self.args.runs if backend != "reference" else min(self.args.runs, self.args.reference_runs)
            if self.args.quick:  # a smoke run: one warm-up call (lazy initialisation), not a steady state
                warmup = min(warmup, 1)
            t = time_fn(fn, self.device, runs=runs, warmup=warmup, min_runs=runs, budget_s=budget)
            rec.update(t)
            if pairs:
                rec["pairs_per_s"] = pairs / (t["median_ms"] / 1e3)
            rec["status"] = "ok"
        except Exception as exc:  # a failing row is reported, the others still run
            rec["status"] = _status(exc)
            if self.args.verbose:
                traceback.print_exc()
            if self.device.startswith("cuda"):
                torch.cuda.synchronize()
                torch.cuda.empty_cache()
        self.rows.append(rec)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in rec.items()}), flush=True)
        return rec

    def failed_row(self, row: str, backend: str, batch: int, exc: BaseException) -> None:
        self.rows.append({"row": row, "backend": backend, "batch": batch, "status": _status(exc)})
        print(json.dumps(self.rows[-1]), flush=True)
        if self.args.verbose:
            traceback.print_exc()
        if self.device.startswith("cuda"):
            torch.cuda.synchronize()
            torch.cuda.empty_cache()

    def budget(self, slow: bool = False) -> float:
        if self.args.quick:
            return 3.0 if not slow else 6.0
        return 120.0 if not slow else 240.0

    # ---- rows -------------------------------------------------------------------------------------
    def folded(self) -> FourDRVONet:
        """The BatchNorm-folded inference copy the Predictor runs (``fold_batchnorm``), custom ops."""
        self.model.set_backend(make_backend("custom")).eval()
        return fold_batchnorm(self.model)

    def eager(self, backend: str, B: int, row: str = "eager", model: Optional[FourDRVONet] = None) -> None:
        model = model if model is not None else self.model.set_backend(make_backend(backend)).eval()
        batch = make_batch(B, self.cfg, self.device)

        def fn():
            with torch.inference_mode():
                return model(batch)
        self.timed(row, backend, B, fn, self.budget(backend == "reference"), pairs=B)

    def compiled(self, B: int = 1) -> None:
        self.model.set_backend(make_backend("custom")).eval()
        batch = make_batch(B, self.cfg, self.device)
        torch._dynamo.reset()
        cm = torch.compile(self.model, mode=self.args.compile_mode, fullgraph=True)

        def fn():
            with torch.inference_mode():
                return cm(batch)
        self.timed(f"torch.compile ({self.args.compile_mode})", "custom", B, fn, self.budget(), warmup=3, pairs=B)

    def cuda_graph(self, B: int, row: str = "cuda graph replay", model: Optional[FourDRVONet] = None) -> None:
        """Replay of the whole forward captured by ``GraphedForward`` (what the Predictor runs on
        CUDA), on static inputs: the graph alone, without the per-pair input copies."""
        model = model if model is not None else self.model.set_backend(make_backend("custom")).eval()
        try:
            graphed = GraphedForward(model, make_batch(B, self.cfg, self.device))
        except Exception as exc:
            self.rows.append({"row": row, "backend": "custom", "batch": B, "status": _status(exc)})
            print(self.rows[-1], flush=True)
            torch.cuda.synchronize()
            return
        self.timed(row, "custom", B, graphed.graph.replay, self.budget(), pairs=B)

    def predictor(self) -> None:
        """What a user of ``Predictor.predict_pair`` waits for on two preprocessed frames: host to
        device copies, the forward (CUDA graph, BN folded: the defaults), the pose back on the host
        and its orthonormalisation."""
        model = self.model.set_backend(make_backend("custom")).eval()
        pred = Predictor(model, self.device)
        b = make_batch(1, self.cfg, "cpu")
        a = {"pc": b["pc1"][0], "img": b["img1"][0], "K": b["K"][0], "T_cam_radar": b["T_cam_radar"][0]}
        c = {"pc": b["pc2"][0], "img": b["img2"][0], "K": b["K"][0], "T_cam_radar": b["T_cam_radar"][0]}
        graph = "cuda graph" if pred.cuda_graph else "eager"
        self.timed(f"predictor pair ({graph}, BN folded, incl. copies)", "custom", 1,
                   lambda: pred._predict_prepared(a, c), self.budget(), pairs=1)

    def train_step(self, backend: str, B: int = 8) -> None:
        """The eager training step (forward, loss, backward, fused Adam) on a batch on the device."""
        torch.manual_seed(0)
        model = FourDRVONet(self.cfg, make_backend(backend)).to(self.device).train()
        opt = train_optimizer(model, self.device)
        batch = make_batch(B, self.cfg, self.device, seed=1)

        def fn():
            out = model(batch)
            loss = model.loss(out, batch)["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        self.timed("train step (fwd+bwd+Adam)", backend, B, fn, self.budget(slow=True), warmup=2, pairs=B)

    def graph_train_step(self, B: int, row: str = "train step (CUDA graph)") -> None:
        """The training loop's step replayed from a CUDA graph (``CapturedTrainStep``, fused Adam):
        per batch the copies into the graph's static inputs (from a batch already on the device),
        the learning-rate check, the replay and the copy of the loss terms. ``pairs_per_s`` is the
        training throughput at this batch size."""
        torch.manual_seed(0)
        model = FourDRVONet(self.cfg, make_backend("custom")).to(self.device).train()
        opt = train_optimizer(model, self.device)
        batch = make_batch(B, self.cfg, self.device, seed=1)
        try:
            step = CapturedTrainStep(model, model, opt, prepare=lambda b: b, required=True)
            step(batch)  # warm-up, capture and the first replay
        except Exception as exc:  # the row says why (an out-of-memory batch size, say); the others run
            self.failed_row(row, "custom", B, exc)
            return
        self.timed(row, "custom", B, lambda: step(batch), self.budget(slow=True), warmup=3, pairs=B)
        del step
        if self.device.startswith("cuda"):
            torch.cuda.empty_cache()  # the next batch size captures its own graph pool

    def compiled_train_step(self, B: int = 8) -> None:
        """Forward + loss under ``torch.compile`` (``--train-compile-mode``; reduce-overhead replays
        forward and backward from CUDA graphs), backward and fused Adam called as in the eager step."""
        mode = self.args.train_compile_mode
        row = f"train step (torch.compile {mode})"
        torch.manual_seed(0)
        model = FourDRVONet(self.cfg, make_backend("custom")).to(self.device).train()
        opt = train_optimizer(model, self.device)
        batch = make_batch(B, self.cfg, self.device, seed=1)
        torch._dynamo.reset()
        loss_of = torch.compile(lambda b: model.loss(model(b), b)["loss"], mode=mode)

        def fn():
            torch.compiler.cudagraph_mark_step_begin()  # the previous step's outputs are dead
            loss = loss_of(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        self.timed(row, "custom", B, fn, self.budget(slow=True), warmup=3, pairs=B)

    def train_rows(self, backends: List[str]) -> None:
        """Eager training step at B=8 per backend, the CUDA-graph step over the batch-size sweep and,
        with ``--train-compile``, the compiled step at B=8."""
        for be in backends:
            self.train_step(be, 8)
        for B in self.args.train_sweep:
            self.graph_train_step(B)
        if self.args.train_compile:
            self.compiled_train_step(8)

    def breakdown(self, backend: str = "custom") -> List[Dict[str, object]]:
        from torch.profiler import ProfilerActivity, profile, schedule

        self.model.set_backend(make_backend(backend)).eval()
        batch = make_batch(1, self.cfg, self.device)
        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if self.device.startswith("cuda") else [])
        reps = self.args.profile_reps or (5 if self.args.quick else 20)
        # Two profiled warm-up steps are discarded: the profiler's own start-up lands in them.
        with profile(activities=acts, schedule=schedule(wait=0, warmup=2, active=reps),
                     acc_events=True) as prof, \
                torch.inference_mode():
            for _ in range(reps + 2):
                self.model(batch)
                if self.device.startswith("cuda"):
                    torch.cuda.synchronize()
                prof.step()
        out = merge_breakdown([
            {"module": ev.key, "backend": backend, "calls": ev.count, "cpu_us": ev.cpu_time_total,
             "device_us": getattr(ev, "device_time_total", None) or getattr(ev, "cuda_time_total", 0.0)}
            for ev in prof.key_averages() if ev.key in LABELS], reps)
        for r in out:
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}), flush=True)
        return out


def merge_breakdown(events: List[Dict[str, object]], reps: int) -> List[Dict[str, object]]:
    """One row per (module, backend) from the profiler's averaged events for the labels.

    On CUDA the profiler reports each ``record_function`` label twice: the host-side region (its
    CPU time, and as device time the sum of the kernels launched inside it) and a GPU user
    annotation (no CPU time; as device time the span on the GPU timeline from the region's first
    kernel to its last, idle gaps included). Rows: ``cpu_ms`` host time, ``kernel_ms`` kernel time,
    ``gpu_span_ms`` the annotation's span (0 on the CPU), each per forward."""
    rows: Dict[tuple, Dict[str, object]] = {}
    for ev in events:
        key = (ev["module"], ev["backend"])
        r = rows.setdefault(key, {"module": ev["module"], "backend": ev["backend"], "calls_per_forward": 0,
                                  "cpu_ms": 0.0, "kernel_ms": 0.0, "gpu_span_ms": 0.0})
        if ev["cpu_us"] > 0:  # the host-side region
            r["calls_per_forward"] = int(ev["calls"]) // reps
            r["cpu_ms"] += ev["cpu_us"] / 1e3 / reps
            r["kernel_ms"] += ev["device_us"] / 1e3 / reps
        else:  # the GPU user annotation of the same label
            r["gpu_span_ms"] += ev["device_us"] / 1e3 / reps
    return sorted(rows.values(), key=lambda r: (r["backend"], LABELS.index(r["module"])))


def timing_rows(bench: "Bench", args, device: str, backends: List[str]) -> None:
    for be in backends:
        bench.eager(be, 1)
    if device.startswith("cuda"):
        bench.cuda_graph(1)
        folded = bench.folded()
        bench.eager("custom", 1, row="eager, BN folded", model=folded)
        bench.cuda_graph(1, row="cuda graph replay, BN folded", model=folded)
        bench.predictor()
        bench.eager("custom", 64, row="throughput")
        if args.graph_b64:
            bench.cuda_graph(64)
        bench.train_rows(backends)
        if not args.skip_compile:  # last: its compilation takes minutes, every other row is in by then
            bench.compiled(1)
    else:
        bench.eager("custom", 1, row="eager, BN folded", model=bench.folded())
        bench.predictor()
        if args.cpu_train:
            bench.train_step(backends[0], 8)


def run_device(args, device: str) -> Dict[str, object]:
    if device == "cpu":
        torch.set_num_threads(args.threads)
    bench = Bench(args, device)
    backends = (args.backend or ("custom" if args.only_train else "custom,reference")).split(",")
    n_params = sum(p.numel() for p in bench.model.parameters())
    print(f"== {device}: 4DRVO-Net N={bench.cfg.num_points} image {bench.cfg.image_size} params {n_params}", flush=True)
    breakdown = []
    if args.only_compile:  # eager beside torch.compile, nothing else (a short GPU call)
        bench.eager("custom", 1)
        bench.compiled(1)
    elif args.only_train:  # the training-step rows, nothing else (a short GPU call)
        bench.train_rows(backends)
    else:
        timing_rows(bench, args, device, backends)
        for be in backends:
            breakdown += bench.breakdown(be)
    env = environment(device)
    env["threads"] = torch.get_num_threads()
    if hasattr(os, "getloadavg"):
        env["load_average_1m"] = round(os.getloadavg()[0], 2)  # other jobs on the host skew CPU numbers
    env["params"] = n_params
    env["config"] = bench.cfg.to_dict()
    env["custom_ops_falling_back_to_reference"] = list(get_backend("custom").missing_ops())
    med = {(r["row"], r["backend"]): r.get("median_ms") for r in bench.rows if r.get("status") == "ok"}
    if ("eager", "custom") in med and ("eager", "reference") in med:
        env["eager_speedup_custom_vs_reference"] = med[("eager", "reference")] / med[("eager", "custom")]
    env.update(graph_training_summary(bench.rows))
    return {"env": env, "rows": bench.rows, "breakdown": breakdown}


def graph_training_summary(rows: List[Dict[str, object]]) -> Dict[str, object]:
    """The CUDA-graph training step's B=8 latency and its best throughput over the sweep."""
    ok = [r for r in rows if r["row"] == "train step (CUDA graph)" and r.get("status") == "ok"]
    out: Dict[str, object] = {}
    b8 = [r for r in ok if r["batch"] == 8]
    if b8:
        out["train_graph_b8_median_ms"] = b8[0]["median_ms"]
    if ok:
        best = max(ok, key=lambda r: r["pairs_per_s"])
        out["train_graph_best"] = {"batch": best["batch"], "pairs_per_s": best["pairs_per_s"]}
    return out


def save(args, result: Dict[str, object]) -> str:
    env = result["env"]
    threads = f"-{env['threads']}t" if env["cuda"] is None or "CPU" in str(env["device"]) else ""
    stem = (f"model-{device_slug(env)}{threads}-{env['date'][:10]}" + ("-compile" if args.only_compile else "")
            + ("-train" if args.only_train else ""))
    base = os.path.join(args.out, stem)
    write_atomic(base + ".json", json.dumps(result, indent=1))
    fb = env["custom_ops_falling_back_to_reference"]
    md = [f"# 4DRVO-Net end to end on {env['device']}", "",
          f"torch {env['torch']}, CUDA {env['cuda']}, commit {env['commit']}, {env['date']}, "
          f"torch threads {env['threads']}, parameters {env['params']}"
          + (f", host load average {env['load_average_1m']}" if "load_average_1m" in env else "")
          + f", host CPU {env['cpu']}", "",
          f"Input: B frame pairs, N={env['config']['num_points']} radar points, image "
          f"{env['config']['image_size'][1]}x{env['config']['image_size'][0]}; median / p90 in ms."
          + (" Quick mode (few runs)." if args.quick else ""), ""]
    if fb:
        md += [f"**The custom backend ran with reference fallbacks for ops this build does not export: "
               f"{', '.join(fb)}.** Its numbers are not the custom-kernel numbers.", ""]
    if "eager_speedup_custom_vs_reference" in env:
        md += [f"Eager B=1, custom vs reference backend: {env['eager_speedup_custom_vs_reference']:.2f}x", ""]
    if "train_graph_b8_median_ms" in env:
        md += [f"Training step from a CUDA graph at B=8: {env['train_graph_b8_median_ms']:.2f} ms median", ""]
    if "train_graph_best" in env:
        best = env["train_graph_best"]
        md += [f"Best training throughput (CUDA graph, batch sweep): {best['pairs_per_s']:.0f} frame pairs/s "
               f"at B={best['batch']}", ""]
    md += [markdown_table(result["rows"], COLUMNS), "", "## Per-module breakdown (eager B=1, profiler labels)", "",
           "Times per forward inside each label: `cpu_ms` host time, `kernel_ms` the GPU kernels launched "
           "inside it, `gpu_span_ms` its span on the GPU timeline (first to last kernel, idle gaps included; "
           "CUDA only). The profiler's per-op overhead inflates op-heavy modules (most on the host), so read "
           "the breakdown for proportions, the table above for latency. Where `cpu_ms` is far above "
           "`kernel_ms` the module is bound by launching its kernels, not by running them.", "",
           markdown_table(result["breakdown"], BREAKDOWN_COLUMNS)]
    write_atomic(base + ".md", "\n".join(md) + "\n")
    return base


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="all", choices=["cpu", "cuda", "all"])
    ap.add_argument("--runs", type=int, default=100, help="timed runs per row (>= 100 for reported numbers)")
    ap.add_argument("--reference-runs", type=int, default=100,
                    help="timed runs of the (slow) reference-backend rows, at most --runs")
    ap.add_argument("--backend", default=None,
                    help="comma list of op backends for the eager rows (default custom,reference; custom with "
                         "--only-train, where the reference step takes about a second and would spend the call)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "runs", "benchmarks"))
    ap.add_argument("--quick", action="store_true", help="few runs with short time budgets (smoke test)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--num-points", type=int, default=256)
    ap.add_argument("--image-size", type=int, nargs=2, default=[400, 640], metavar=("H", "W"))
    ap.add_argument("--compile-mode", default="default",
                    help="torch.compile mode (e.g. max-autotune-no-cudagraphs: slower to compile)")
    ap.add_argument("--skip-compile", action="store_true")
    ap.add_argument("--only-compile", action="store_true",
                    help="only the eager and torch.compile rows (file model-<device>-<date>-compile)")
    ap.add_argument("--graph-b64", action="store_true", help="also time CUDA-graph replay at B=64")
    ap.add_argument("--cpu-train", action="store_true", help="also time a B=8 training step on the CPU")
    ap.add_argument("--train-sweep", type=lambda t: [int(x) for x in t.split(",")], default=[8, 16, 32, 64],
                    metavar="B,B,...", help="batch sizes of the CUDA-graph training-step rows")
    ap.add_argument("--train-compile", action="store_true",
                    help="also time the training step under torch.compile (compilation takes minutes)")
    ap.add_argument("--train-compile-mode", default="reduce-overhead")
    ap.add_argument("--only-train", action="store_true",
                    help="only the training-step rows (file model-<device>-<date>-train)")
    ap.add_argument("--profile-reps", type=int, default=None,
                    help="profiled forwards per backend for the per-module breakdown (default 20; 5 with --quick)")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.runs = min(args.runs, 10)
    devices = ["cpu", "cuda"] if args.device == "all" else [args.device]
    if "cuda" in devices and not torch.cuda.is_available():
        if args.device == "cuda":
            print("no CUDA device visible", file=sys.stderr)
            return 2
        devices.remove("cuda")
    for dev in devices:
        t0 = time.perf_counter()
        result = run_device(args, dev)
        base = save(args, result)
        print(f"wrote {base}.json/.md ({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
