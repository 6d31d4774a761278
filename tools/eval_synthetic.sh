#!/usr/bin/env bash
# The result table: each training run's best-on-validation checkpoint and every classical baseline
# on the same held-out synthetic test set (configs/synthetic_testset.json: 12 clips, seeds no
# training or validation clip can use), combined into one table with plots. The first run is also
# evaluated with --refine both (the network's poses refined against KISS-ICP's local map, shown
# as NAME+map).
#   tools/eval_synthetic.sh                       # every run under runs/gpu-train -> runs/testset-eval/table
#   RUNS="4drvo-net=runs/gpu-train/4drvo-net runs/gpu-train/radar-only" tools/eval_synthetic.sh
#                                                 # RUNS entries: DIR (named after it) or NAME=DIR
# BASELINES=DIR with an earlier `fourdrvo baselines` run on the same test set (DIR/latest/trajectories)
# skips re-running them (they are deterministic: same clips, same code, same trajectories).
# DEVICE=cuda runs the networks on the GPU; SEQS=a,b limits the clips.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-$(ls -d runs/gpu-train/*/ | tr '\n' ' ')}
TESTSET=${TESTSET:-data/testset}
OUT=${OUT:-runs/testset-eval}
DEVICE=${DEVICE:-cpu}
PY=${PYTHON:-python}
seqs=(); [ -n "${SEQS:-}" ] && seqs=(--sequences "$SEQS")
if [ ! -f "$TESTSET/clips/split.json" ]; then
  $PY -m fourdrvo synth --testset configs/synthetic_testset.json --out "$TESTSET" --image-size 640 400 \
    --lidar-points 0 --no-progress
fi
preds=()
first=1
for entry in $RUNS; do
  if [[ $entry == *=* ]]; then name=${entry%%=*}; run=${entry#*=}; else run=${entry%/}; name=$(basename "$run"); fi
  ckpt=$($PY -c "import sys; from fourdrvo.train.state import find_checkpoint; print(find_checkpoint(sys.argv[1]))" \
    "$run/checkpoints/best.json")
  refine=none; [ $first = 1 ] && refine=both
  $PY -m fourdrvo eval --data "vod:$TESTSET" "${seqs[@]}" --checkpoint "$ckpt.safetensors" --device "$DEVICE" \
    --refine $refine --out "$OUT/models/$name" --no-plots --no-progress > /dev/null
  preds+=(--pred "$name=$OUT/models/$name/latest#4drvo-net")
  [ $refine = both ] && preds+=(--pred "$name+map=$OUT/models/$name/latest#4drvo-net+map")
  echo "evaluated $name ($(basename "$ckpt"), refine $refine)"
  first=0
done
BASE=${BASELINES:-$OUT/baselines}
if [ -z "${BASELINES:-}" ]; then
  $PY -m fourdrvo baselines --data "vod:$TESTSET" "${seqs[@]}" --out "$BASE" --no-plots --no-progress \
    --methods icp-po2po,icp-po2pl,gicp,kiss-icp,doppler,doppler-ackermann > /dev/null
elif [ ! -d "$BASE/latest/trajectories" ]; then
  echo "BASELINES=$BASE: no $BASE/latest/trajectories" >&2; exit 2
fi
# trajectories/<seq>/<method>.kitti: the methods are the file stems of one sequence folder
seq_dir=$(ls -d "$BASE"/latest/trajectories/*/ | head -n 1)
for f in "$seq_dir"*.kitti; do
  m=$(basename "$f" .kitti); [ "$m" = gt ] && continue
  preds+=(--pred "$m=$BASE/latest")
done
$PY -m fourdrvo eval --gt "$BASE/latest" "${preds[@]}" "${seqs[@]}" --format kitti --out "$OUT/table" --no-progress
