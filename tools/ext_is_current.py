"""Exit 0 when this checkout's compiled ops are current, so `make build` can skip the compile.

Current means: the package is installed from this checkout (editable or in place), the compiled
library fourdrvo_ops/_C*.so is newer than setup.py and every file under csrc/, and it loads into
the installed torch (at least its stable-ABI target and of its CPU/CUDA kind: fourdrvo_ops.build_info()).
Anything else (no torch yet, another checkout installed, a stale or foreign library) exits 1 and
`make build` compiles, as a fresh checkout always does.

    python tools/ext_is_current.py [-v]
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def reason_stale() -> str:
    """Why the library must be (re)built, or "" when it is current."""
    libs = sorted((ROOT / "fourdrvo_ops").glob("_C*.so"))
    if not libs:
        return "no compiled library in fourdrvo_ops/"
    newest_source = max(p.stat().st_mtime for p in [ROOT / "setup.py", *(ROOT / "csrc").rglob("*")] if p.is_file())
    if min(p.stat().st_mtime for p in libs) < newest_source:
        return "a source under csrc/ or setup.py is newer than the compiled library"
    for name in ("fourdrvo", "fourdrvo_ops"):
        spec = importlib.util.find_spec(name)
        if spec is None or spec.origin is None or Path(spec.origin).resolve().parent.parent != ROOT:
            return f"{name} is not installed from this checkout"
    try:
        import fourdrvo_ops
        import torch

        info = fourdrvo_ops.build_info()
    except Exception as e:  # BuildMismatchError, a missing torch, a broken library: rebuild
        return f"the compiled library does not load: {str(e).splitlines()[0] if str(e) else type(e).__name__}"
    return kind_mismatch(info, torch.version.cuda)


def kind_mismatch(info: dict, torch_cuda) -> str:
    """"" when a library of ``build_info()`` ``info`` suits a torch whose ``torch.version.cuda`` is
    ``torch_cuda``: a CUDA torch needs a library with CUDA kernels."""
    if torch_cuda and not info.get("cuda"):
        return "torch is a CUDA build but the library was built for the CPU only"
    return ""


def main() -> int:
    why = reason_stale()
    if "-v" in sys.argv[1:]:
        print(f"fourdrvo_ops: {'compiled library is current' if not why else 'rebuild: ' + why}")
    return 1 if why else 0


if __name__ == "__main__":
    sys.exit(main())
