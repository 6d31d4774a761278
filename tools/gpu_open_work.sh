#!/usr/bin/env bash
# The GPU work still open after session 3, as one device call sized for a small budget (~330 s of
# command time after the start): build; the model / BN-fold / demo CUDA tests beside
# compute-sanitizer memcheck and racecheck of the rewritten cost-volume and deform_sample kernels
# (issue #3; four sanitizer processes, one per tool and file); then, on the quiet GPU, the model
# benchmark (issue #5: eager, BN-folded eager, CUDA graphs, B=64, training step) and the op
# benchmark of the rewritten ops. Everything lands in $OUT (logs.tgz, results.tgz).
# Time limits per phase: TA (tests + sanitizers), TM (bench_model), TB (bench_ops), in seconds.
#   bash tools/gpu_open_work.sh
set -u
export PYTHONUNBUFFERED=1
t0=$(date +%s); stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }
STAGES=build tools/gpu_check.sh > $OUT/build.out 2>&1; tail -2 $OUT/build.out
SEL="cuda_kernel_paths or large_and_small or cuda_equals_cpu or graph or deterministic or inconsistent or out_of_range"
( timeout ${TA:-60} python -m pytest -q -p no:cacheprovider -m cuda tests/test_model*.py tests/test_fold.py tests/test_graphed.py tests/test_demo.py \
    tests/test_eval_checkpoint.py > $OUT/pytest.log 2>&1; echo "pytest model exit=$?" ) &
tests_pid=$!
SAN_SPLIT=1 SAN_TESTS="tests/test_cost_volume.py tests/test_deform_sample.py" SAN_SELECT="$SEL" T_SAN=${TA:-60} \
  STAGES="memcheck racecheck" tools/gpu_check.sh
wait $tests_pid
stamp "tests + sanitizers done"; tail -1 $OUT/pytest.log; grep -E "^(FAILED|ERROR)" $OUT/pytest.log | head
timeout ${TM:-60} python benchmarks/bench_model.py --device cuda --skip-compile --reference-runs 5 > $OUT/bench_model.log 2>&1; stamp "bench_model exit=$?"
timeout ${TB:-40} python benchmarks/bench_ops.py --device cuda --quick --only cost_volume,softmax,deform > $OUT/bench_ops.log 2>&1; stamp "bench_ops exit=$?"
grep -E '^\{"row"' $OUT/bench_model.log | cut -c1-220
tar czf $OUT/results.tgz benchmarks/results
cd $OUT && tar czf logs.tgz *.log *.out && rm -f *.log *.out
