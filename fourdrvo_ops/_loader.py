"""Loading of the compiled extension, with one clear sentence when it cannot work here."""
from __future__ import annotations

import functools
import re
from pathlib import Path
from typing import Dict, Optional

import torch


class BuildMismatchError(ImportError):
    """The compiled fourdrvo_ops._C does not fit the installed torch (another wheel, torch or a rebuild)."""


_REBUILD = "rebuild it against this torch: pip install --no-build-isolation --force-reinstall --no-deps ."
_SOURCE_TREE = Path(__file__).resolve().parent.parent / "setup.py"


def _minor(version: str) -> str:
    """"2.13" of "2.13.0+cpu"."""
    return ".".join(version.split("+")[0].split(".")[:2])


def _variant(version: str) -> str:
    """"CPU" / "CUDA 13.0" from a torch version's local part ("+cpu", "+cu130"); "" when it has none."""
    local = version.partition("+")[2]
    if local == "cpu":
        return "CPU"
    if local.startswith("cu") and local[2:].isdigit() and len(local) >= 4:
        return f"CUDA {local[2:-1]}.{local[-1]}"
    return ""


def built_for_from_package_version(version: str) -> Optional[str]:
    """The torch a wheel was built for, from its local version (``0.1.0+pt213cpu`` -> ``"2.13+cpu"``,
    ``0.1.0+pt211cu130`` -> ``"2.11+cu130"``), or None for a version without that segment."""
    m = re.fullmatch(r"[^+]+\+pt(\d)(\d+)(cpu|cu\d+)", version)
    return f"{m.group(1)}.{m.group(2)}+{m.group(3)}" if m else None


def mismatch_message(built: str, installed: str, from_source_tree: bool) -> Optional[str]:
    """One sentence saying what to install or rebuild when ops built for torch ``built`` (e.g.
    "2.13.0+cpu"; "unknown" when not even that can be read) meet torch ``installed``; None when
    they fit (same major.minor: the C++ ABI the ops are compiled against).

    ``from_source_tree``: the package runs from a checkout (in-place or editable build), so the
    remedy is a rebuild; otherwise it is a wheel, and the remedy is the matching torch or wheel.
    """
    if built != "unknown" and _minor(built) == _minor(installed):
        return None
    what = f"torch {_minor(built)}" + (f" ({_variant(built)})" if _variant(built) else "")
    head = (f"fourdrvo_ops was built for {what}; this is torch {installed}" if built != "unknown" else
            f"fourdrvo_ops' compiled ops could not be loaded into torch {installed}")
    if from_source_tree:
        return f"{head}: {_REBUILD} (from the source tree {_SOURCE_TREE.parent})"
    fix = f"pip install torch=={_minor(built)}.* or " if built != "unknown" else ""
    return (f"{head}: {fix}install the fourdrvo wheel built for torch {_minor(installed)} "
            f"(version ending +pt{_minor(installed).replace('.', '')}cpu or +pt{_minor(installed).replace('.', '')}cu<CUDA>), "
            f"or build one from source with pip install --no-build-isolation <fourdrvo source>")


def _installed_build() -> str:
    """The torch the installed wheel names in its version, "unknown" where there is none."""
    try:
        from importlib.metadata import PackageNotFoundError, version
        return built_for_from_package_version(version("fourdrvo")) or "unknown"
    except PackageNotFoundError:
        return "unknown"


def load_extension() -> None:
    from_source = _SOURCE_TREE.is_file()
    try:
        from . import _C  # noqa: F401  (runs the TORCH_LIBRARY registrations)
    except (ImportError, OSError) as exc:
        msg = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        built = "unknown" if from_source else _installed_build()
        sentence = (mismatch_message(built, torch.__version__, from_source) or
                    f"fourdrvo_ops' compiled ops could not be loaded into torch {torch.__version__}; "
                    + (_REBUILD if from_source else "reinstall the fourdrvo wheel"))
        raise BuildMismatchError(f"{sentence} (loader said: {msg})") from exc
    global _HAS_CUDA_KERNELS
    _HAS_CUDA_KERNELS = bool(build_info()["cuda"])
    sentence = mismatch_message(build_info()["torch_built"], torch.__version__, from_source)
    if sentence is not None:
        raise BuildMismatchError(sentence)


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
