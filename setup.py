"""Build of the fourdrvo_ops extension (fourdrvo_ops._C) with torch.utils.cpp_extension.

* CPU+CUDA when the installed torch is a CUDA build and nvcc is found, CPU-only otherwise.
* FORCE_CUDA=1 forces the CUDA build (e.g. building a wheel on a machine without a GPU);
  FOURDRVO_CPU_ONLY=1 forces CPU-only. TORCH_CUDA_ARCH_LIST is honoured (default "9.0" when no GPU
  is visible); MAX_JOBS is honoured by torch's ninja build. DEBUG=1 builds with -O0 -g.
* Build with ``pip install --no-build-isolation .`` so the extension is compiled against the torch
  that is installed (torch is not a build requirement on purpose).
* The compiled ops use only the LibTorch stable ABI of torch STABLE_ABI_MIN (TORCH_TARGET_VERSION)
  and the limited Python C API (an abi3 module), so one build loads into that torch and every later
  one, on every CPython from 3.10. The metadata allows exactly the torch range the wheel was tested
  with (tools/cross_torch_check.sh): ``torch>=STABLE_ABI_MIN,<TESTED_MAX+1``, whatever torch (at
  least STABLE_ABI_MIN) builds it. The version carries a local segment naming the kind of build,
  ``0.1.0+cpu`` or ``0.1.0+cu130`` (the CUDA the kernels were compiled for: a CUDA build needs a
  CUDA torch of that CUDA major). FOURDRVO_NO_LOCAL_VERSION=1 gives the plain version (an index that
  refuses local versions); the torch pin stays.
* Release builds (no DEBUG) strip the compiled library: the debug info is most of its size.
* FOURDRVO_PACK_PREBUILT=1 packs a library already in setuptools' build folder when it is newer
  than every source file instead of compiling again (tools/test_wheel.sh seeds it with a current
  in-place build); without it torch's ninja build always runs (it decides from object files).
"""
import glob
import os
import re
import sys

import setuptools
from setuptools import setup

# pip does not install build-system.requires under --no-build-isolation, and an older setuptools
# (a fresh venv of Python 3.11 carries 65.x) fails on pyproject's SPDX license string with a schema
# error that does not say what to do.
if int(setuptools.__version__.split(".")[0]) < 77:
    sys.exit(f"fourdrvo: building needs setuptools >= 77 (this is {setuptools.__version__}): "
             "pip install -c constraints.txt setuptools")

try:
    import torch
    from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CppExtension, CUDAExtension
except ImportError as exc:  # fail loudly: a wheel must never silently lack its ops
    sys.exit(
        "fourdrvo: building the ops needs torch installed first, and pip's --no-build-isolation "
        f"so the build sees it (pip install --no-build-isolation .). Import failed: {exc}"
    )

ROOT = os.path.dirname(os.path.abspath(__file__))
BASE_VERSION = "0.1.0"
# The oldest torch the compiled ops load into: the LibTorch stable ABI version they target
# (TORCH_TARGET_VERSION, torch/csrc/stable/version.h: major << 56 | minor << 48).
STABLE_ABI_MIN = (2, 11)
STABLE_ABI_TARGET = f"0x{(STABLE_ABI_MIN[0] << 56) | (STABLE_ABI_MIN[1] << 48):016x}"
# The newest torch minor the wheel was tested with (tools/cross_torch_check.sh): the pin's upper bound.
TESTED_MAX = (2, 14)
# CPython 3.10 (pyproject's requires-python), as Py_LIMITED_API spells it.
PY_LIMITED_API = "0x030A0000"


def _requirements() -> dict:
    """requirements.txt by section (``# [runtime]``, ``# [build]``, ``# [test]`` marker lines): the one
    list of dependencies, so the wheel's metadata and ``pip install -r requirements.txt`` cannot
    disagree. Returns {section: [requirement, ...]}."""
    sections: dict = {}
    current = None
    with open(os.path.join(ROOT, "requirements.txt")) as f:
        for raw in f:
            line = raw.strip()
            if line.startswith("# [") and line.endswith("]"):
                current = sections.setdefault(line[3:-1], [])
            elif line and not line.startswith("#"):
                if current is None:
                    sys.exit(f"fourdrvo: requirements.txt: {line!r} comes before any '# [section]' line")
                current.append(line.split("#", 1)[0].strip())
    for name in ("runtime", "test"):
        if name not in sections:
            sys.exit(f"fourdrvo: requirements.txt has no '# [{name}]' section")
    return sections


def _release(version: str) -> tuple:
    """(major, minor, patch) of a torch version: "2.13.0+cpu" -> (2, 13, 0), "2.10.0a0+git12" -> (2, 10, 0)."""
    m = re.match(r"(\d+)\.(\d+)(?:\.(\d+))?", version)
    if m is None:
        sys.exit(f"fourdrvo: cannot read the torch version {version!r}")
    return int(m.group(1)), int(m.group(2)), int(m.group(3) or 0)


def torch_pin() -> str:
    """``torch>=2.11,<2.15``: from the stable ABI release the ops target (the oldest torch they load
    into, the lower bound of fourdrvo_ops._loader's import check) to the newest minor they were
    tested with."""
    return (f"torch>={STABLE_ABI_MIN[0]}.{STABLE_ABI_MIN[1]},"
            f"<{TESTED_MAX[0]}.{TESTED_MAX[1] + 1}")


def local_tag(cuda) -> str:
    """``cpu`` / ``cu130``: the kind of build, named by the CUDA the kernels were compiled for
    (``cuda`` as torch.version.cuda, e.g. "13.0", or None for a CPU-only build)."""
    return ("cu" + cuda.replace(".", "")) if cuda else "cpu"


def _check_building_torch(version: str) -> None:
    """The stable ABI headers of an older torch lack the release the sources target."""
    if _release(version)[:2] < STABLE_ABI_MIN:
        sys.exit(f"fourdrvo: building needs torch >= {STABLE_ABI_MIN[0]}.{STABLE_ABI_MIN[1]} (the LibTorch "
                 f"stable ABI the ops target); this is torch {version}")


def _flag(name: str) -> bool:
    return os.environ.get(name, "0").lower() in ("1", "true", "yes", "on")


def _want_cuda() -> bool:
    if _flag("FOURDRVO_CPU_ONLY"):
        return False
    if _flag("FORCE_CUDA"):
        if CUDA_HOME is None:
            sys.exit("fourdrvo: FORCE_CUDA=1 but no CUDA toolkit (nvcc) was found; set CUDA_HOME")
        if torch.version.cuda is None:
            sys.exit("fourdrvo: FORCE_CUDA=1 but the installed torch is a CPU-only build")
        return True
    return torch.version.cuda is not None and CUDA_HOME is not None


class _BuildExt(BuildExtension):
    """torch's BuildExtension, which forces setuptools to build every extension when ninja is used
    (ninja then skips up-to-date object files). A library built elsewhere has no object files here,
    so FOURDRVO_PACK_PREBUILT=1 restores setuptools' own rule: skip an extension whose library is
    newer than its sources."""

    def finalize_options(self) -> None:
        super().finalize_options()
        if _flag("FOURDRVO_PACK_PREBUILT"):
            self.force = False


def main() -> None:
    _check_building_torch(torch.__version__)
    debug = _flag("DEBUG")
    use_cuda = _want_cuda()
    sources = sorted(glob.glob(os.path.join("csrc", "*.cpp")) + glob.glob(os.path.join("csrc", "cpu", "*.cpp")))
    # the headers too: setuptools' up-to-date rule (FOURDRVO_PACK_PREBUILT) compares sources + depends
    headers = sorted(glob.glob(os.path.join("csrc", "**", "*.h"), recursive=True) +
                     glob.glob(os.path.join("csrc", "**", "*.cuh"), recursive=True))
    cxx = ["-O0", "-g"] if debug else ["-O3"]
    # No FMA contraction: CPU and CUDA must compute bit-identical distances so that FPS/KNN indices agree.
    cxx += ["-std=c++20", "-ffp-contract=off", "-fvisibility=hidden"]
    # The CPU kernels parallelise through the stable ABI's torch_parallel_for, i.e. on torch's own
    # intra-op thread pool, so the library needs no OpenMP of its own.
    # The linker drops the debug info and local symbols (the library's own exports stay): without it
    # the CPU library is mostly DWARF. macOS's ld has no -s; DEBUG=1 keeps everything.
    link = [] if debug or sys.platform == "darwin" else ["-s"]
    define_macros = [("TORCH_VERSION_BUILT", f'"{torch.__version__}"'),
                     # the stable ABI of this release and nothing newer: the oldest torch the build loads into
                     ("TORCH_TARGET_VERSION", STABLE_ABI_TARGET),
                     # the limited Python C API: one abi3 module for every CPython from PY_LIMITED_API on
                     ("Py_LIMITED_API", PY_LIMITED_API)]
    if use_cuda:
        if not os.environ.get("TORCH_CUDA_ARCH_LIST") and not torch.cuda.is_available():
            os.environ["TORCH_CUDA_ARCH_LIST"] = "9.0"
        sources += sorted(glob.glob(os.path.join("csrc", "cuda", "*.cu")))
        nvcc = ["-O0", "-g", "-G"] if debug else ["-O3"]
        nvcc += ["-std=c++20", "--expt-relaxed-constexpr", "-lineinfo"]
        cuda_major = int(torch.version.cuda.split(".")[0])
        if cuda_major >= 13:
            # CUDA 13 gives __global__ functions hidden visibility by default; torch's op
            # registration needs the templates' stubs visible across the shared object.
            nvcc += ["--device-entity-has-hidden-visibility=false", "-static-global-template-stub=false"]
        # USE_CUDA: the CUDA part of the C shim (aoti_torch_get_current_cuda_stream)
        define_macros += [("FOURDRVO_WITH_CUDA", None), ("USE_CUDA", None),
                          ("FOURDRVO_CUDA_ARCHS", f'"{os.environ.get("TORCH_CUDA_ARCH_LIST", "")}"')]
        ext = CUDAExtension(
            "fourdrvo_ops._C", sources, depends=headers, py_limited_api=True,
            include_dirs=[os.path.join(ROOT, "csrc")],
            define_macros=define_macros,
            extra_compile_args={"cxx": cxx, "nvcc": nvcc},
            extra_link_args=link,
        )
    else:
        ext = CppExtension(
            "fourdrvo_ops._C", sources, depends=headers, py_limited_api=True,
            include_dirs=[os.path.join(ROOT, "csrc")],
            define_macros=define_macros,
            extra_compile_args={"cxx": cxx},
            extra_link_args=link,
        )
    print(f"fourdrvo: building fourdrvo_ops._C with {'CPU+CUDA' if use_cuda else 'CPU only'} "
          f"against torch {torch.__version__}", flush=True)
    reqs = _requirements()
    version = BASE_VERSION
    if not _flag("FOURDRVO_NO_LOCAL_VERSION"):
        version += "+" + local_tag(torch.version.cuda if use_cuda else None)
    setup(
        version=version,
        install_requires=[torch_pin()] + reqs["runtime"],
        extras_require={"test": reqs["test"]},
        ext_modules=[ext],
        options={"bdist_wheel": {"py_limited_api": "cp" + PY_LIMITED_API[3] + str(int(PY_LIMITED_API[4:6], 16))}},
        cmdclass={"build_ext": _BuildExt.with_options(use_ninja=True)},
    )


if __name__ == "__main__":
    main()
