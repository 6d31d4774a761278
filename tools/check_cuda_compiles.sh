#!/usr/bin/env bash
# Compile every CUDA source to an object file without a GPU (CI has nvcc but no device), and check
# the C++ sources as a CUDA build sees them (FOURDRVO_WITH_CUDA: code a CPU-only build skips), so
# code that does not compile for CUDA never lands. The sources use only the LibTorch stable ABI
# headers (header-only, shipped by the CPU torch wheel too), with the flags setup.py gives them.
# TORCH_INCLUDE checks them against another release's headers (tools/cross_torch_check.sh does
# that for every supported torch).
set -euo pipefail
cd "$(dirname "$0")/.."
NVCC=${NVCC:-nvcc}
# TORCH_INCLUDE: another torch's include folder (e.g. the oldest supported release's, unpacked from its wheel)
TORCH_INC=${TORCH_INCLUDE:-$(python -c "import os, torch; print(os.path.join(os.path.dirname(torch.__file__), 'include'))")}
OUT=${OUT_DIR:-build/cuda-compile-check}
# the stable ABI version setup.py targets (STABLE_ABI_TARGET), read from setup.py so the two cannot differ
TARGET=$(python tools/setup_constants.py STABLE_ABI_TARGET)
mkdir -p "$OUT"
# the C++ sources are checked with the CUDA build's macros: syntax and types, no object
PY_INC=$(python -c "import sysconfig; print(sysconfig.get_paths()['include'])")
LIMITED=$(python tools/setup_constants.py PY_LIMITED_API)
files=(csrc/cuda/*.cu)
cxx_files=(csrc/*.cpp csrc/cpu/*.cpp)

compile_cuda() {
  "$NVCC" -c -std=c++20 --expt-relaxed-constexpr -O2 \
    -gencode=arch=compute_90,code=sm_90 \
    --device-entity-has-hidden-visibility=false -static-global-template-stub=false \
    -DFOURDRVO_WITH_CUDA -DUSE_CUDA -DTORCH_TARGET_VERSION="$TARGET" -Icsrc -I"$TORCH_INC" \
    -Xcompiler -fPIC "$1" -o "$OUT/$(basename "$1" .cu).o" && echo "compiled $1"
}
check_cxx() {
  "${CXX:-g++}" -fsyntax-only -std=c++20 -fvisibility=hidden -DFOURDRVO_WITH_CUDA -DUSE_CUDA \
    -DTORCH_TARGET_VERSION="$TARGET" -DPy_LIMITED_API="$LIMITED" -DTORCH_VERSION_BUILT='"check"' \
    -DFOURDRVO_CUDA_ARCHS='"9.0"' -Icsrc -I"$TORCH_INC" -I"$PY_INC" "$1" && echo "checked $1"
}

# every job in one pool of at most ${MAX_JOBS:-2} at once
status=0
pids=()
start() {
  "$@" &
  pids+=($!)
  if (( ${#pids[@]} >= ${MAX_JOBS:-2} )); then
    wait "${pids[0]}" || status=1
    pids=("${pids[@]:1}")
  fi
}
for f in "${files[@]}"; do start compile_cuda "$f"; done
for f in "${cxx_files[@]}"; do start check_cxx "$f"; done
for p in "${pids[@]}"; do wait "$p" || status=1; done
if (( status != 0 )); then echo "CUDA compile check FAILED" >&2; exit 1; fi
echo "CUDA compile check: all ${#files[@]} CUDA files compiled, all ${#cxx_files[@]} C++ files checked (torch headers: $TORCH_INC)"
