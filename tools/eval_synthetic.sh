#!/usr/bin/env bash
# The result table of the trained models: every run under RUNS (its best-on-validation checkpoint)
# and the classical baselines on the same held-out synthetic clips (a seed the training data never
# used), combined into one table with plots.
#   tools/eval_synthetic.sh                       # runs/synthetic/* -> results/synthetic/table
#   RUNS=runs/synthetic HELD=data/heldout OUT=results/synthetic tools/eval_synthetic.sh
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-runs/synthetic}
HELD=${HELD:-data/heldout}
OUT=${OUT:-results/synthetic}
SEQS=${SEQS:-synth_000,synth_001,synth_002}
PY=${PYTHON:-python}
if [ ! -f "$HELD/clips/split.json" ]; then
  $PY -m fourdrvo synth --out "$HELD" --clips 3 --frames 200 --seed 1000 --image-size 640 400 --lidar-points 0 \
    --workers 2 --no-progress
fi
preds=()
for run in "$RUNS"/*/; do
  name=$(basename "$run")
  stem=$($PY -c "import json,sys; print(json.load(open(sys.argv[1]))['checkpoint'])" "$run/checkpoints/best.json")
  $PY -m fourdrvo eval --data "vod:$HELD" --sequences "$SEQS" --checkpoint "$run/checkpoints/$stem.safetensors" \
    --out "$OUT/models/$name" --no-plots --no-progress > /dev/null
  preds+=(--pred "$name=$OUT/models/$name/latest/trajectories/4drvo-net")
  echo "evaluated $name ($stem)"
done
$PY -m fourdrvo baselines --data "vod:$HELD" --sequences "$SEQS" --out "$OUT/baselines" --no-plots --no-progress > /dev/null
for m in "$OUT"/baselines/latest/trajectories/*/; do
  m=$(basename "$m"); [ "$m" = gt ] && continue
  preds+=(--pred "$m=$OUT/baselines/latest/trajectories/$m")
done
$PY -m fourdrvo eval --gt "$OUT/baselines/latest/trajectories/gt" "${preds[@]}" --format kitti --out "$OUT/table" --no-progress
