"""Timing and reporting shared by the benchmarks.

CUDA timings use CUDA events around each call (after warm-up), CPU timings time.perf_counter;
both report the median and p90 over >= 100 timed runs. Results carry the device, torch, CUDA and
git commit so a number can be traced to what produced it.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import statistics
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional

import torch

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Runs land in an untracked folder; the reviewed numbers are curated by hand into one page per
# device under docs/benchmarks/ (never written by a run).
RESULTS_DIR = os.path.join(REPO_ROOT, "runs", "benchmarks")


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_fn(fn: Callable[[], object], device: str, runs: int = 100, warmup: int = 10,
            min_runs: int = 100, budget_s: Optional[float] = None) -> Dict[str, float]:
    """Median / p90 / mean in milliseconds of ``fn()`` over ``runs`` timed calls."""
    for _ in range(warmup):
        fn()
    sync(device)
    times: List[float] = []
    t_start = time.perf_counter()
    n = max(runs, min_runs)
    for i in range(n):
        if device.startswith("cuda"):
            a = torch.cuda.Event(enable_timing=True)
            b = torch.cuda.Event(enable_timing=True)
            a.record()
            fn()
            b.record()
            b.synchronize()
            times.append(a.elapsed_time(b))
        else:
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
        if budget_s is not None and time.perf_counter() - t_start > budget_s and i + 1 >= 10:
            break
    times.sort()
    return {
        "median_ms": statistics.median(times),
        "p90_ms": times[min(len(times) - 1, int(0.9 * len(times)))],
        "mean_ms": statistics.fmean(times),
        "runs": len(times),
    }


def count_kernel_launches(fn: Callable[[], object]) -> int:
    """Number of CUDA kernels one call of ``fn`` launches (torch profiler)."""
    from torch.profiler import ProfilerActivity, profile

    fn()
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        fn()
        torch.cuda.synchronize()
    return sum(1 for e in prof.events() if e.device_type == torch.autograd.DeviceType.CUDA
               and not e.name.startswith(("Memcpy", "Memset", "cudaMemcpy")))


def _cpu_model() -> str:
    """``model name`` of /proc/cpuinfo with the core count, or "" where there is none."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return f"{line.split(':', 1)[1].strip()}, {os.cpu_count()} cores"
    except OSError:
        pass
    return ""


def _git_commit() -> str:
    """Short HEAD of the repository, "+dirty" when tracked files differ from it."""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=REPO_ROOT).stdout.strip() or "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=REPO_ROOT).stdout.strip()
        if dirty:
            commit += "+dirty"
    except OSError:
        commit = "unknown"
    return commit


def environment(device: str) -> Dict[str, object]:
    """Device, torch, CUDA, commit, host CPU and date of a benchmark run. ``FOURDRVO_COMMIT``
    overrides the commit: a copied checkout (e.g. on a GPU machine) can carry the working tree with
    an older ``.git``, so there HEAD names an older commit (pass the real one in)."""
    commit = os.environ.get("FOURDRVO_COMMIT") or _git_commit()
    env = {
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "commit": commit,
        # the model name, not just the architecture: the eager GPU rows are bound by the host CPU,
        # so the same GPU gives different eager times on different hosts
        "cpu": _cpu_model() or platform.processor() or platform.machine(),
        "cpu_threads": torch.get_num_threads(),
    }
    if device.startswith("cuda"):
        env["device"] = torch.cuda.get_device_name(0)
        env["sm_count"] = torch.cuda.get_device_properties(0).multi_processor_count
    else:
        env["device"] = f"CPU ({os.cpu_count()} cores, {torch.get_num_threads()} torch threads)"
    return env


def device_slug(env: Dict[str, object]) -> str:
    name = str(env["device"]).split("(")[0].strip().lower()
    return "".join(c if c.isalnum() else "-" for c in name).strip("-")


def write_atomic(path: str, text: str) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=".tmp-")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def markdown_table(rows: List[Dict[str, object]], columns: List[str]) -> str:
    out = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        out.append("| " + " | ".join(_fmt(r.get(c, "")) for c in columns) + " |")
    return "\n".join(out)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def save_results(name: str, env: Dict[str, object], rows: List[Dict[str, object]], columns: List[str],
                 notes: str = "", out_dir: Optional[str] = None) -> str:
    """Write ``<out_dir>/<name>-<device>-<date>.{json,md}`` (default ``RESULTS_DIR``), each file
    atomically (a temporary file renamed into place); returns the path without the suffix."""
    stem = f"{name}-{device_slug(env)}-{env['date'][:10]}"
    base = os.path.join(out_dir or RESULTS_DIR, stem)
    write_atomic(base + ".json", json.dumps({"env": env, "rows": rows}, indent=1))
    md = [f"# {name} on {env['device']}", "",
          f"torch {env['torch']}, CUDA {env['cuda']}, commit {env['commit']}, {env['date']}", ""]
    if notes:
        md += [notes, ""]
    md.append(markdown_table(rows, columns))
    write_atomic(base + ".md", "\n".join(md) + "\n")
    return base
