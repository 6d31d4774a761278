"""Build of the fourdrvo_ops extension (fourdrvo_ops._C) with torch.utils.cpp_extension.

* CPU+CUDA when the installed torch is a CUDA build and nvcc is found, CPU-only otherwise.
* FORCE_CUDA=1 forces the CUDA build (e.g. building a wheel on a machine without a GPU);
  FOURDRVO_CPU_ONLY=1 forces CPU-only. TORCH_CUDA_ARCH_LIST is honoured (default "9.0" when no GPU
  is visible); MAX_JOBS is honoured by torch's ninja build. DEBUG=1 builds with -O0 -g.
* Build with ``pip install --no-build-isolation .`` so the extension is compiled against the torch
  that is installed (torch is not a build requirement on purpose).
"""
import glob
import os
import sys

from setuptools import setup

try:
    import torch
    from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CppExtension, CUDAExtension
except ImportError as exc:  # fail loudly: a wheel must never silently lack its ops
    sys.exit(
        "fourdrvo: building the ops needs torch installed first, and pip's --no-build-isolation "
        f"so the build sees it (pip install --no-build-isolation .). Import failed: {exc}"
    )

ROOT = os.path.dirname(os.path.abspath(__file__))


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
            extra_link_args=openmp,
        )
    else:
        ext = CppExtension(
            "fourdrvo_ops._C", sources,
            include_dirs=[os.path.join(ROOT, "csrc")],
            define_macros=define_macros,
            extra_compile_args={"cxx": cxx},
            extra_link_args=openmp,
        )
    print(f"fourdrvo: building fourdrvo_ops._C with {'CPU+CUDA' if use_cuda else 'CPU only'} "
          f"against torch {torch.__version__}", flush=True)
    setup(ext_modules=[ext], cmdclass={"build_ext": BuildExtension.with_options(use_ninja=True)})


main()
