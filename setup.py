"""Build of the fourdrvo_ops extension (fourdrvo_ops._C) with torch.utils.cpp_extension.

* CPU+CUDA when the installed torch is a CUDA build and nvcc is found, CPU-only otherwise.
* FORCE_CUDA=1 forces the CUDA build (e.g. building a wheel on a machine without a GPU);
  FOURDRVO_CPU_ONLY=1 forces CPU-only. TORCH_CUDA_ARCH_LIST is honoured (default "9.0" when no GPU
  is visible); MAX_JOBS is honoured by torch's ninja build. DEBUG=1 builds with -O0 -g.
* Build with ``pip install --no-build-isolation .`` so the extension is compiled against the torch
  that is installed (torch is not a build requirement on purpose).
* The compiled ops load only into the torch minor they were built against, so the package's
  metadata says so: the dependencies pin ``torch>=X.Y.Z,<X.(Y+1)`` of the building torch and the
  version carries a local segment naming torch and CUDA (``0.1.0+pt213cpu``, ``0.1.0+pt211cu130``),
  as torch_cluster's and pytorch3d's per-build wheels do. FOURDRVO_NO_LOCAL_VERSION=1 gives the
  plain version (an index that refuses local versions); the torch pin stays.
* Release builds (no DEBUG) strip the compiled library: the debug info is most of its size.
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


def torch_pin(version: str) -> str:
    """``torch>=X.Y.Z,<X.(Y+1)`` for the building torch ``version`` (local part dropped): the minor
    whose C++ ABI the compiled ops need, the same rule as fourdrvo_ops._loader's import check."""
    major, minor, patch = _release(version)
    return f"torch>={major}.{minor}.{patch},<{major}.{minor + 1}"


def local_tag(version: str, cuda) -> str:
    """``pt213cpu`` / ``pt211cu130``: torch major+minor and the CUDA the kernels were compiled for
    (``cuda`` as torch.version.cuda, e.g. "13.0", or None for a CPU-only build)."""
    major, minor, _ = _release(version)
    return f"pt{major}{minor}" + (("cu" + cuda.replace(".", "")) if cuda else "cpu")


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


def main() -> None:
    debug = _flag("DEBUG")
    use_cuda = _want_cuda()
    sources = sorted(glob.glob(os.path.join("csrc", "*.cpp")) + glob.glob(os.path.join("csrc", "cpu", "*.cpp")))
    cxx = ["-O0", "-g"] if debug else ["-O3"]
    # No FMA contraction: CPU and CUDA must compute bit-identical distances so that FPS/KNN indices agree.
    cxx += ["-std=c++20", "-ffp-contract=off", "-fvisibility=hidden"]
    # at::parallel_for is an inline `#pragma omp parallel` (ATen/ParallelOpenMP.h): without -fopenmp
    # the pragma is ignored and every CPU kernel runs on one thread whatever torch.set_num_threads
    # says. Linking with -fopenmp resolves libgomp.so.1 to the copy torch has already loaded (same
    # soname), so the kernels share torch's OpenMP thread pool.
    openmp = [] if sys.platform == "darwin" else ["-fopenmp"]
    cxx += openmp
    # The linker drops the debug info and local symbols (the library's own exports stay): without it
    # the CPU library is mostly DWARF. macOS's ld has no -s; DEBUG=1 keeps everything.
    link = openmp + ([] if debug or sys.platform == "darwin" else ["-s"])
    define_macros = [("TORCH_VERSION_BUILT", f'"{torch.__version__}"')]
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
        define_macros += [("FOURDRVO_WITH_CUDA", None),
                          ("FOURDRVO_CUDA_ARCHS", f'"{os.environ.get("TORCH_CUDA_ARCH_LIST", "")}"')]
        ext = CUDAExtension(
            "fourdrvo_ops._C", sources,
            include_dirs=[os.path.join(ROOT, "csrc")],
            define_macros=define_macros,
            extra_compile_args={"cxx": cxx, "nvcc": nvcc},
            extra_link_args=link,
        )
    else:
        ext = CppExtension(
            "fourdrvo_ops._C", sources,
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
        version += "+" + local_tag(torch.__version__, torch.version.cuda if use_cuda else None)
    setup(
        version=version,
        install_requires=[torch_pin(torch.__version__)] + reqs["runtime"],
        extras_require={"test": reqs["test"]},
        ext_modules=[ext],
        cmdclass={"build_ext": BuildExtension.with_options(use_ninja=True)},
    )


if __name__ == "__main__":
    main()
