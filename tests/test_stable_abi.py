"""The compiled op library is built on the LibTorch stable ABI and the limited Python C API only:
what it needs from libtorch are the C shim functions (aoti_torch_* / torch_*), never a C++ symbol of
at::, c10:: or torch::, so it loads into later torch releases; it is an abi3 module; and its CPU
kernels run on torch's thread pool through torch_parallel_for (no OpenMP of its own)."""
import re
import shutil
import subprocess
from pathlib import Path

import pytest

import fourdrvo_ops

LIB = Path(fourdrvo_ops.__file__).parent
needs_nm = pytest.mark.skipif(shutil.which("nm") is None or shutil.which("readelf") is None,
                              reason="needs binutils (nm, readelf)")


def _library() -> Path:
    (lib,) = sorted(LIB.glob("_C*.so"))
    return lib


def _undefined(lib: Path):
    """(demangled name, raw line) of every undefined dynamic symbol of lib."""
    out = subprocess.run(["nm", "-D", "--undefined-only", "--demangle", str(lib)], check=True,
                         capture_output=True, text=True).stdout
    return [line.split(None, 1)[1].split("@")[0].strip() for line in out.splitlines() if line.strip()]


def test_library_is_an_abi3_module():
    assert _library().name == "_C.abi3.so", _library().name


@needs_nm
def test_library_needs_no_cxx_symbol_of_libtorch():
    symbols = _undefined(_library())
    assert symbols, "nm found no undefined symbols at all: not the library we mean"
    # C++ names of torch's own namespaces (libtorch's unstable C++ API); std:: and the C++ runtime are fine
    foreign = [s for s in symbols if re.search(r"\b(at|c10|torch|caffe2|pybind11)::", s)]
    assert not foreign, f"non-stable libtorch symbols: {foreign[:10]}"
    # every libtorch function it calls is a C shim function
    torch_c = [s for s in symbols if "torch" in s]
    assert torch_c and all(re.fullmatch(r"(aoti_torch|torch)_\w+", s) for s in torch_c), torch_c


@needs_nm
def test_library_links_no_torch_python_and_no_openmp():
    out = subprocess.run(["readelf", "-d", str(_library())], check=True, capture_output=True, text=True).stdout
    needed = re.findall(r"\(NEEDED\)\s+Shared library: \[([^\]]+)\]", out)
    assert needed and not [n for n in needed if "torch_python" in n or "gomp" in n or "python3" in n], needed


@needs_nm
def test_cpu_kernels_run_on_torchs_thread_pool():
    # the CPU kernels parallelise through the stable ABI's torch_parallel_for; a kernel that did its
    # own threading (or none) would not import it
    assert "torch_parallel_for" in _undefined(_library())


def test_build_info_names_the_stable_abi_target():
    info = fourdrvo_ops.build_info()
    assert re.fullmatch(r"\d+\.\d+", info["abi"]), info
