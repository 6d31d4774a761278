#!/usr/bin/env bash
# One full GPU session (for the device machine): build for sm_90, run the given CUDA tests, the
# sanitizers over them, and the benchmarks; every log goes to $OUT (or ./gpu-logs).
#   tools/gpu_check.sh "tests/test_fps.py tests/test_knn.py" "fps,knn" [model]
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-gpu-logs}
mkdir -p "$OUT"
TESTS=${1:-tests}
ONLY=${2:-}
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=16
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/build.log"
python -c "import torch; print(torch.__version__, torch.version.cuda)" | tee -a "$OUT/build.log"
t0=$(date +%s)
python setup.py build_ext --inplace >> "$OUT/build.log" 2>&1 || { tail -50 "$OUT/build.log"; exit 1; }
echo "build: $(( $(date +%s) - t0 )) s"; python -c "import fourdrvo_ops; print(fourdrvo_ops.build_info())"
python -m pytest -q -p no:cacheprovider $TESTS 2>&1 | tee "$OUT/pytest.log" | tail -15
# Sanitizers over the CUDA tests (compile tests excluded: inductor's own kernels are not ours).
SAN_K="cuda and not compile"
for tool in memcheck racecheck; do
  timeout 900 compute-sanitizer --tool $tool --error-exitcode 9 --print-limit 20 \
    python -m pytest -q -x -p no:cacheprovider $TESTS -m "$SAN_K" -k "${SAN_KSEL:-not 70000 and not 20000 and not 16384}" > "$OUT/sanitizer-$tool.log" 2>&1
  echo "compute-sanitizer $tool exit=$? ; $(grep -E 'ERROR SUMMARY|passed|failed' "$OUT/sanitizer-$tool.log" | tail -3 | tr '\n' ' ')"
done
if [ -n "$ONLY" ]; then
  python benchmarks/bench_ops.py --device cuda --only "$ONLY" 2>&1 | tee "$OUT/bench.log" | tail -40
  cp benchmarks/results/*.md benchmarks/results/*.json "$OUT/" 2>/dev/null
fi
echo "total $(( $(date +%s) - t0 )) s"
