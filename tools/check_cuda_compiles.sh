#!/usr/bin/env bash
# Compile every CUDA source to an object file without a GPU (CI has nvcc but no device), so CUDA
# code that does not compile never lands. The kernels use only the LibTorch stable ABI headers
# (header-only, shipped by the CPU torch wheel too), with the flags setup.py gives them.
set -euo pipefail
cd "$(dirname "$0")/.."
NVCC=${NVCC:-nvcc}
TORCH_INC=$(python -c "import os, torch; print(os.path.join(os.path.dirname(torch.__file__), 'include'))")
OUT=${OUT_DIR:-build/cuda-compile-check}
# the stable ABI version setup.py targets (STABLE_ABI_TARGET), read from setup.py so the two cannot differ
TARGET=$(python -c "import importlib.util as u; s = u.spec_from_file_location('s', 'setup.py'); m = u.module_from_spec(s); s.loader.exec_module(m); print(m.STABLE_ABI_TARGET)")
mkdir -p "$OUT"
status=0
pids=()
files=(csrc/cuda/*.cu)
for f in "${files[@]}"; do
  (
    "$NVCC" -c -std=c++20 --expt-relaxed-constexpr -O2 \
      -gencode=arch=compute_90,code=sm_90 \
      --device-entity-has-hidden-visibility=false -static-global-template-stub=false \
      -DFOURDRVO_WITH_CUDA -DUSE_CUDA -DTORCH_TARGET_VERSION="$TARGET" -Icsrc -I"$TORCH_INC" \
      -Xcompiler -fPIC "$f" -o "$OUT/$(basename "$f" .cu).o" \
      && echo "compiled $f"
  ) &
  pids+=($!)
  # at most ${MAX_JOBS:-2} compilations at once
  if (( ${#pids[@]} >= ${MAX_JOBS:-2} )); then
    wait "${pids[0]}" || status=1
    pids=("${pids[@]:1}")
  fi
done
for p in "${pids[@]}"; do wait "$p" || status=1; done
if (( status != 0 )); then echo "CUDA compile check FAILED" >&2; exit 1; fi
echo "CUDA compile check: all ${#files[@]} files compiled"
