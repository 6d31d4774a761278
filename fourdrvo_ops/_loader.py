"""Loading of the compiled extension, with one clear sentence when it cannot work here."""
from __future__ import annotations

import functools
from typing import Dict

import torch


class BuildMismatchError(ImportError):
    """The compiled fourdrvo_ops._C does not fit the installed torch (rebuild it)."""


_REBUILD = "rebuild it against this torch: pip install --no-build-isolation --force-reinstall --no-deps ."


def load_extension() -> None:
    try:
        from . import _C  # noqa: F401  (runs the TORCH_LIBRARY registrations)
    except (ImportError, OSError) as exc:
        msg = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        raise BuildMismatchError(
            f"fourdrvo_ops: the compiled ops (fourdrvo_ops._C) could not be loaded with the installed "
            f"torch {torch.__version__}; they were built for another torch or not built at all; {_REBUILD} "
            f"(loader said: {msg})") from exc
    global _HAS_CUDA_KERNELS
    _HAS_CUDA_KERNELS = bool(build_info()["cuda"])
    built = build_info()["torch_built"]
    if built != torch.__version__:
        raise BuildMismatchError(
            f"fourdrvo_ops: the compiled ops were built for torch {built} but torch {torch.__version__} "
            f"is installed; {_REBUILD}")


@functools.lru_cache(maxsize=None)
def build_info() -> Dict[str, object]:
    """What the binary was compiled with: torch version, CUDA kernels and their archs.

    Returns a dict with ``torch_built`` (str), ``cuda`` (bool: CUDA kernels compiled in),
    ``cuda_archs`` (str, e.g. "9.0"; empty without CUDA), ``openmp`` (bool: the CPU kernels run
    on torch's thread pool; False means one thread), ``torch_installed`` (str).
    """
    fields = dict(kv.split("=", 1) for kv in torch.ops.fourdrvo._build_info().split(";"))
    return {
        "torch_built": fields.get("torch", "unknown"),
        "cuda": fields.get("cuda") == "1",
        "cuda_archs": fields.get("archs", ""),
        "openmp": fields.get("openmp") == "1",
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
