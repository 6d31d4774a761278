#!/usr/bin/env bash
# GPU checks on the device machine, in stages with hard time limits so they fit in one call:
# build for sm_90, the CUDA test suite, compute-sanitizer memcheck + racecheck over the CUDA op
# tests, the op benchmark and the model benchmark. Logs go to $OUT (few files: the device tool
# returns at most 8).
#   tools/gpu_check.sh                                   # every stage
#   STAGES="build test" tools/gpu_check.sh               # a subset
#   SAN_TESTS="tests/test_fps.py tests/test_knn.py" STAGES="memcheck racecheck" tools/gpu_check.sh
# Stages: build test memcheck racecheck bench model. memcheck and racecheck run side by side.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-gpu-logs}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=16
STAGES=${STAGES:-build test memcheck racecheck bench model}
T_TEST=${T_TEST:-150} T_SAN=${T_SAN:-200} T_BENCH=${T_BENCH:-150} T_MODEL=${T_MODEL:-150}
# Sanitizer runs skip torch.compile tests (inductor compiles for minutes under instrumentation).
SAN_SELECT=${SAN_SELECT:-not compile}
t0=$(date +%s)
stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }
has() { [[ " $STAGES " == *" $1 "* ]]; }

OPS_TESTS=$(ls tests/test_{fps,knn,gather,weighted_gather_sum,composites,deform_sample,cost_volume}.py 2>/dev/null | tr '\n' ' ')
MODEL_TESTS=$(ls tests/test_model*.py tests/test_fold.py tests/test_demo.py tests/test_eval_checkpoint.py 2>/dev/null | tr '\n' ' ')
SAN_TESTS=${SAN_TESTS:-$OPS_TESTS}

if has build; then
  { nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
    python -c "import torch; print(torch.__version__, torch.version.cuda)"; } > "$OUT/build.log" 2>&1
  cat "$OUT/build.log"
  timeout 300 python setup.py build_ext --inplace >> "$OUT/build.log" 2>&1 || { tail -40 "$OUT/build.log"; exit 1; }
  stamp "built: $(python -c 'import fourdrvo_ops; print(fourdrvo_ops.build_info())')"
fi

if has test; then
  timeout $T_TEST python -m pytest -q -p no:cacheprovider -m cuda $OPS_TESTS $MODEL_TESTS --maxfail=30 \
    > "$OUT/pytest.log" 2>&1
  stamp "pytest -m cuda exit=$? (124 = time limit): $(tail -1 "$OUT/pytest.log")"
  grep -E "^(FAILED|ERROR)" "$OUT/pytest.log" | head -30
fi

# One sanitizer process per tool, or with SAN_SPLIT=1 one per tool and test file (they run side by
# side: the instrumented runs are CPU-bound, the GPU has room).
san_groups=("$SAN_TESTS")
[ "${SAN_SPLIT:-0}" = 1 ] && read -ra san_groups <<< "$SAN_TESTS"
san_pids=()
for tool in memcheck racecheck; do
  has $tool || continue
  for files in "${san_groups[@]}"; do
    log="$OUT/sanitizer-$tool.log"
    [ "${SAN_SPLIT:-0}" = 1 ] && log="$OUT/sanitizer-$tool-$(basename "$files" .py).log"
    ( timeout $T_SAN compute-sanitizer --tool $tool --error-exitcode 9 --print-limit 20 \
        python -m pytest -q -p no:cacheprovider -m cuda $files -k "$SAN_SELECT" -rA > "$log" 2>&1
      rc=$?
      stamp "compute-sanitizer $tool $files exit=$rc (9 = errors found, 124 = time limit):" \
        "$(grep -E 'ERROR SUMMARY|RACECHECK SUMMARY' "$log" | tail -1)" \
        "$(grep -E '[0-9]+ (passed|failed)' "$log" | tail -1)" ) &
    san_pids+=($!)
  done
done
for p in "${san_pids[@]}"; do wait "$p"; done

if has bench; then
  timeout $T_BENCH python benchmarks/bench_ops.py --device cuda ${BENCH_ARGS:-} > "$OUT/bench_ops.log" 2>&1
  stamp "bench_ops exit=$?"
  tail -5 "$OUT/bench_ops.log"
fi
if has model; then
  timeout $T_MODEL python benchmarks/bench_model.py --device cuda ${MODEL_ARGS:-} > "$OUT/bench_model.log" 2>&1
  stamp "bench_model exit=$?"
  tail -30 "$OUT/bench_model.log"
fi
if has bench || has model; then
  tar czf "$OUT/results.tgz" benchmarks/results 2>/dev/null
fi
stamp total
