"""The CPU thread count of the commands that compute (``--threads N`` on demo, train, eval,
baselines and synth), applied once when the command starts.

Why a default of our own: torch's counts cores, not what else runs on them. We count the cores the
process may run on (its affinity mask: containers, ``taskset``) that are not busy. On a busy
machine more threads than free cores make every op wait for its slowest thread: one thread per
free core, and one at least, is faster there (measured: the README's command-line section).

The count is, in order: ``--threads N``; else ``OMP_NUM_THREADS`` when the user set it (an explicit
choice, honoured); else :func:`default_threads`. DataLoader workers run with one thread each
(:func:`fourdrvo.data.pairs.worker_init`).
"""
from __future__ import annotations

import os
from typing import Optional


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity mask), else ``os.cpu_count()``."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not on Linux
        return max(1, os.cpu_count() or 1)


def idle_cores(available: int) -> float:
    """The cores not busy over the last minute (``available`` minus the 1-minute load average);
    ``available`` where the load average cannot be read."""
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        return float(available)
    return max(0.0, available - load)


def default_threads() -> int:
    """``min(available, 1 + idle cores)``: every available core on an idle machine, one on a
    saturated one, where a second thread only waits for a core (see the module docstring)."""
    n = available_cores()
    return max(1, min(n, 1 + int(idle_cores(n))))


def resolve_threads(requested: Optional[int]) -> int:
    """The thread count to use for ``--threads requested`` (None: not given)."""
    if requested is not None:
        if requested < 1:
            raise ValueError(f"--threads: expected a positive integer, got {requested}")
        return int(requested)
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f"OMP_NUM_THREADS: expected a positive integer, got {env!r}") from None
        if n >= 1:
            return n
    return default_threads()


def apply_threads(requested: Optional[int]) -> int:
    """Set torch's intra-op (and, where still allowed, inter-op) threads and OpenCV's to the count
    of :func:`resolve_threads`; returns the count. (Worker processes set their own: one thread.)"""
    import cv2
    import torch

    n = resolve_threads(requested)
    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(n)
    except RuntimeError:  # only allowed before the first inter-op parallel work of the process
        pass
    cv2.setNumThreads(n)
    return n


def add_threads_argument(parser) -> None:
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="CPU threads (default: OMP_NUM_THREADS if set, else the available cores "
                             "that are not busy, at least 1)")
