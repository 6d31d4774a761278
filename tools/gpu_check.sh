#!/usr/bin/env bash
# One full GPU session on the device machine, in stages with hard time limits so the whole fits in
# one call: build for sm_90, the CUDA test suite, compute-sanitizer memcheck + racecheck over the
# CUDA op tests, the op benchmark and the model benchmark. Logs go to $OUT (at most 8 files).
#   tools/gpu_check.sh
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-gpu-logs}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=16
T_TEST=${T_TEST:-100} T_MEM=${T_MEM:-45} T_RACE=${T_RACE:-35} T_BENCH=${T_BENCH:-90} T_MODEL=${T_MODEL:-45}
t0=$(date +%s)
stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv; python -c "import torch; print(torch.__version__, torch.version.cuda)"; } > "$OUT/build.log" 2>&1
cat "$OUT/build.log"
timeout 200 python setup.py build_ext --inplace >> "$OUT/build.log" 2>&1 || { tail -40 "$OUT/build.log"; exit 1; }
stamp "built: $(python -c 'import fourdrvo_ops; print(fourdrvo_ops.build_info())')"
OPS_TESTS=$(ls tests/test_{fps,knn,gather,weighted_gather_sum,composites,deform_sample,cost_volume}.py 2>/dev/null | tr '\n' ' ')
MODEL_TESTS=$(ls tests/test_model*.py 2>/dev/null | tr '\n' ' ')
timeout $T_TEST python -m pytest -q -p no:cacheprovider -m cuda $OPS_TESTS $MODEL_TESTS -x --maxfail=20 > "$OUT/pytest.log" 2>&1
stamp "pytest (cuda) exit=$?: $(tail -1 "$OUT/pytest.log")"
grep -E "^(FAILED|ERROR)" "$OUT/pytest.log" | head -20
SEL="not compile and not 70000 and not 20000 and not 16384 and not large and not 1025"
for tool in memcheck racecheck; do
  if [ $tool = memcheck ]; then T_SAN=$T_MEM; else T_SAN=$T_RACE; SEL="$SEL and (graph or bitwise or equals_cpu or cluster)"; fi
  timeout $T_SAN compute-sanitizer --tool $tool --error-exitcode 9 --print-limit 10 \
    python -m pytest -q -p no:cacheprovider -m cuda $OPS_TESTS -k "$SEL" > "$OUT/sanitizer-$tool.log" 2>&1
  stamp "compute-sanitizer $tool exit=$? (124 = stopped at the time limit): $(grep -E 'ERROR SUMMARY' "$OUT/sanitizer-$tool.log" | tail -1) $(grep -E 'passed|failed' "$OUT/sanitizer-$tool.log" | tail -1)"
done
timeout $T_BENCH python benchmarks/bench_ops.py --device cuda --quick > "$OUT/bench_ops.log" 2>&1
stamp "bench_ops exit=$?"
if [ -f benchmarks/bench_model.py ]; then
  timeout $T_MODEL python benchmarks/bench_model.py --device cuda ${MODEL_ARGS:---quick --skip-compile} > "$OUT/bench_model.log" 2>&1
  stamp "bench_model exit=$?"
fi
tar czf "$OUT/results.tgz" benchmarks/results 2>/dev/null
tail -45 "$OUT/bench_ops.log"; tail -25 "$OUT/bench_model.log" 2>/dev/null
stamp total
