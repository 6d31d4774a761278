"""Loading of the compiled extension, with one clear sentence when it cannot work here.

The op library is built on the LibTorch stable ABI for a target release (``build_info()["abi"]``,
e.g. "2.11"): one build loads into that torch and every later one, CPU or CUDA kind alike for its
CPU ops. What can still go wrong is a torch older than the target, or a CUDA build of the library
beside a torch without CUDA (its CUDA runtime libraries are missing).
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Dict, Optional

import torch


class BuildMismatchError(ImportError):
    """The compiled fourdrvo_ops._C does not fit the installed torch (too old, or another kind)."""


_REBUILD = "rebuild it against this torch: pip install --no-build-isolation --force-reinstall --no-deps ."
_SOURCE_TREE = Path(__file__).resolve().parent.parent / "setup.py"


def _release(version: str) -> tuple:
    """(major, minor) of a torch version: "2.13.0+cpu" -> (2, 13), "2.14.0rc1" -> (2, 14)."""
    parts = version.split("+")[0].split(".")
    return int(parts[0]), int("".join(ch for ch in parts[1] if ch.isdigit()) or 0)


def _minor(version: str) -> str:
    """"2.13" of "2.13.0+cpu"."""
    return "%d.%d" % _release(version)


def mismatch_message(abi: str, installed: str, from_source_tree: bool) -> Optional[str]:
    """One sentence saying what to install or rebuild when ops built on the stable ABI of torch
    ``abi`` (e.g. "2.11") meet torch ``installed``; None when they fit (``installed`` is that release
    or a later one: the stable ABI only grows).

    ``from_source_tree``: the package runs from a checkout (in-place or editable build), so the
    remedy names the checkout; otherwise it is a wheel, and the remedy is a newer torch.
    """
    if abi == "unknown":
        return (f"fourdrvo_ops' compiled ops do not name the torch they target (an older build); "
                + (_REBUILD if from_source_tree else "reinstall the fourdrvo wheel"))
    if _release(installed) >= _release(abi):
        return None
    head = f"fourdrvo_ops needs torch >= {abi} (the LibTorch stable ABI it is built on); this is torch {installed}"
    if from_source_tree:
        return f"{head}: pip install 'torch>={abi}' (from the source tree {_SOURCE_TREE.parent})"
    return f"{head}: pip install 'torch>={abi}', or install the fourdrvo wheel's own torch requirement"


def _wheel_torch_requirement() -> str:
    """The torch requirement of the installed fourdrvo distribution ("torch<2.15,>=2.11"), "" when none."""
    try:
        from importlib.metadata import PackageNotFoundError, requires
        reqs = requires("fourdrvo") or []
    except PackageNotFoundError:
        return ""
    return next((r for r in reqs if r.replace(" ", "").startswith("torch") and
                 not r.replace(" ", "").startswith("torchvision")), "")


def stale_libraries(folder: Path) -> list:
    """Compiled libraries in ``folder`` other than the abi3 one (``_C.cpython-311-x86_64-linux-gnu.so``
    of a build before the stable-ABI port): Python's import prefers such a name over ``_C.abi3.so``."""
    return sorted(p.name for p in folder.glob("_C*.so") if p.name != "_C.abi3.so")


def load_extension() -> None:
    from_source = _SOURCE_TREE.is_file()
    stale = stale_libraries(Path(__file__).resolve().parent)
    if stale and (Path(__file__).resolve().parent / "_C.abi3.so").is_file():
        raise BuildMismatchError(f"fourdrvo_ops holds an old compiled library beside _C.abi3.so, which import "
                                 f"would load instead: delete {', '.join(stale)} from {Path(__file__).resolve().parent}")
    try:
        from . import _C  # noqa: F401  (runs the STABLE_TORCH_LIBRARY registrations)
    except (ImportError, OSError) as exc:
        msg = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        head = f"fourdrvo_ops' compiled ops could not be loaded into torch {torch.__version__}"
        if from_source:
            sentence = f"{head}: {_REBUILD} (from the source tree {_SOURCE_TREE.parent})"
        else:
            req = _wheel_torch_requirement()
            sentence = (f"{head}: the fourdrvo wheel needs {req or 'a newer torch'} of its own kind (a CUDA "
                        "build of fourdrvo needs a CUDA build of torch); reinstall the wheel that matches")
        raise BuildMismatchError(f"{sentence} (loader said: {msg})") from exc
    global _HAS_CUDA_KERNELS
    _HAS_CUDA_KERNELS = bool(build_info()["cuda"])
    sentence = mismatch_message(build_info()["abi"], torch.__version__, from_source)
    if sentence is not None:
        raise BuildMismatchError(sentence)


@functools.lru_cache(maxsize=None)
def build_info() -> Dict[str, object]:
    """What the binary was compiled with: torch version, stable ABI target, CUDA kernels and their archs.

    Returns a dict with ``torch_built`` (str: the torch whose headers compiled it), ``abi`` (str, e.g.
    "2.11": the stable ABI release targeted, the oldest torch it loads into), ``cuda`` (bool: CUDA
    kernels compiled in), ``cuda_archs`` (str, e.g. "9.0"; empty without CUDA), ``torch_installed`` (str).
    """
    fields = dict(kv.split("=", 1) for kv in torch.ops.fourdrvo._build_info().split(";"))
    return {
        "torch_built": fields.get("torch", "unknown"),
        "abi": fields.get("abi", "unknown"),
        "cuda": fields.get("cuda") == "1",
        "cuda_archs": fields.get("archs", ""),
        "torch_installed": torch.__version__,
    }


_HAS_CUDA_KERNELS = False  # set once by load_extension; a plain bool so torch.compile treats it as a constant


def require_kernels(t: torch.Tensor, op: str) -> None:
    """Raise a clear error before the dispatcher's cryptic one for a CUDA tensor on a CPU-only build."""
    if t.is_cuda and not _HAS_CUDA_KERNELS:
        raise RuntimeError(
            f"fourdrvo_ops.{op}: got a CUDA tensor but this build of fourdrvo_ops has no CUDA kernels "
            f"(built against torch {build_info()['torch_built']} without CUDA). Install a CUDA build of torch "
            f"and nvcc, then {_REBUILD}")
