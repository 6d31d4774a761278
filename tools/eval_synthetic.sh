#!/usr/bin/env bash
# The result table of the trained models: each run's best-on-validation checkpoint and the classical
# baselines on the same held-out synthetic clips (a seed the training data never used), combined
# into one table with plots.
#   tools/eval_synthetic.sh                       # every run under runs/synthetic -> runs/synthetic-eval/table
#   RUNS="4drvo-net=runs/cpu-ft/4drvo-net 4drvo-net-gpu-only=runs/synthetic/4drvo-net runs/synthetic/radar-only" \
#     tools/eval_synthetic.sh                     # RUNS entries: DIR (named after it) or NAME=DIR
# BASELINES=DIR with an earlier run's baseline output (DIR/latest/trajectories) skips re-running them
# (they are deterministic: same clips, same code, same trajectories).
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-$(ls -d runs/synthetic/*/ | tr '\n' ' ')}
HELD=${HELD:-data/heldout}
OUT=${OUT:-runs/synthetic-eval}
SEQS=${SEQS:-synth_000,synth_001,synth_002}
PY=${PYTHON:-python}
if [ ! -f "$HELD/clips/split.json" ]; then
  $PY -m fourdrvo synth --out "$HELD" --clips 3 --frames 200 --seed 1000 --image-size 640 400 --lidar-points 0 \
    --workers 2 --no-progress
fi
preds=()
for entry in $RUNS; do
  if [[ $entry == *=* ]]; then name=${entry%%=*}; run=${entry#*=}; else run=$entry; name=$(basename "$run"); fi
  ckpt=$($PY -c "import sys; from fourdrvo.train.state import find_checkpoint; print(find_checkpoint(sys.argv[1]))" \
    "$run/checkpoints/best.json")
  stem=$(basename "$ckpt")
  $PY -m fourdrvo eval --data "vod:$HELD" --sequences "$SEQS" --checkpoint "$ckpt.safetensors" \
    --out "$OUT/models/$name" --no-plots --no-progress > /dev/null
  preds+=(--pred "$name=$OUT/models/$name/latest")   # the run's one method (4drvo-net), named $name
  echo "evaluated $name ($stem)"
done
BASE=${BASELINES:-$OUT/baselines}
if [ -z "${BASELINES:-}" ]; then
  $PY -m fourdrvo baselines --data "vod:$HELD" --sequences "$SEQS" --out "$BASE" --no-plots --no-progress > /dev/null
elif [ ! -d "$BASE/latest/trajectories" ]; then
  echo "BASELINES=$BASE: no $BASE/latest/trajectories" >&2; exit 2
fi
# trajectories/<seq>/<method>.kitti: the methods are the file stems of one sequence folder
seq_dir=$(ls -d "$BASE"/latest/trajectories/*/ | head -n 1)
for f in "$seq_dir"*.kitti; do
  m=$(basename "$f" .kitti); [ "$m" = gt ] && continue
  preds+=(--pred "$m=$BASE/latest")
done
$PY -m fourdrvo eval --gt "$BASE/latest" "${preds[@]}" --format kitti --out "$OUT/table" --no-progress
