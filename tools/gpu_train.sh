#!/usr/bin/env bash
# Train 4DRVO-Net and some of its variants side by side on one GPU, on synthetic VoD-format clips
# generated here, each inside the same time budget; package the checkpoints and logs into $OUT.
# Needs the extension built (tools/gpu_check.sh with STAGES=build). A DATA folder that already holds a
# dataset (clips/split.json) is used as it is.
#   MINUTES=6 tools/gpu_train.sh
#   VARIANTS="4drvo-net: radar-only:model.fusion=none" MINUTES=6 tools/gpu_train.sh
# Each variant is NAME:OVERRIDE[,OVERRIDE...] (fourdrvo train --set syntax); EXTRA_SETS (same syntax)
# applies to every variant; DEVICE=cpu makes a smoke run possible without a GPU.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-gpu-logs}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1
MINUTES=${MINUTES:-6}
DATA=${DATA:-/tmp/fourdrvo-synth-train}
RUNS=${RUNS:-runs/synthetic}
CLIPS=${CLIPS:-32} FRAMES=${FRAMES:-150} SEED=${SEED:-1}
VARIANTS=${VARIANTS:-"4drvo-net: radar-only:model.fusion=none concat-fusion:model.fusion=concat no-confidence:model.use_confidence=false"}
t0=$(date +%s)
stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }

if [ -f "$DATA/clips/split.json" ]; then
  echo "using the dataset in $DATA (clips/split.json exists)" | tee "$OUT/train-data.log"
else
  # The model's input size: the loader then only decodes, it never resizes. Run it alone: beside
  # other CPU-heavy work it slowed down 15x on the device machine.
  timeout "${T_SYNTH:-150}" python -m fourdrvo synth --out "$DATA" --clips "$CLIPS" --frames "$FRAMES" --seed "$SEED" \
    --image-size 640 400 --lidar-points 512 --workers "$(nproc)" --no-progress > "$OUT/train-data.log" 2>&1 \
    || { echo "synthesis failed or overran ${T_SYNTH:-150} s:"; cat "$OUT/train-data.log"; exit 1; }
  stamp "$(tail -1 "$OUT/train-data.log")"
fi

pids=()
for v in $VARIANTS; do
  name=${v%%:*}; sets=${v#*:}
  args=(--config configs/train_synthetic.yaml --data "$DATA" --out "$RUNS/$name" --device "${DEVICE:-cuda}" --no-progress
        --set "time_limit_min=$MINUTES")
  IFS=',' read -ra kv <<< "$sets${EXTRA_SETS:+,$EXTRA_SETS}"
  for s in "${kv[@]}"; do [ -n "$s" ] && args+=(--set "$s"); done
  mkdir -p "$RUNS/$name"
  # A hard stop a little after the budget: the epoch-boundary stop normally comes first, and a kill
  # still leaves the last finished epoch's checkpoint (the writes are atomic).
  timeout "$(python -c "print(int($MINUTES * 60 + 45))")" python -m fourdrvo train "${args[@]}" > "$RUNS/$name/train.log" 2>&1 &
  pids+=($!)
  echo "started $name: fourdrvo train ${args[*]}"
done
for p in "${pids[@]}"; do wait "$p" || echo "a training process exited with $?"; done
stamp "training done"
for v in $VARIANTS; do
  name=${v%%:*}
  echo "== $name"; tail -3 "$RUNS/$name/train.log"
  # (no `column` on the device machine: tab-separated)
  cut -d, -f1-6,13-15 "$RUNS/$name/log.csv" 2>/dev/null | tr , "\t"
done

# Per run: log, config, the best and the last checkpoint (weights + JSON), and the optimizer state
# of the last one for runs named in KEEP_STATE (the device tool returns at most 64 MiB).
KEEP_STATE=${KEEP_STATE:-4drvo-net}
list=()
for v in $VARIANTS; do
  name=${v%%:*}; d="$RUNS/$name"; ck="$d/checkpoints"
  list+=("$d/train.log" "$d/log.csv" "$d/log.jsonl" "$d/config.json" "$ck/last.json")
  [ -f "$ck/best.json" ] && list+=("$ck/best.json")
  for ptr in last best; do
    [ -f "$ck/$ptr.json" ] || continue
    stem=$(basename "$(python -c "import sys; from fourdrvo.train.state import find_checkpoint; print(find_checkpoint(sys.argv[1]))" "$ck/$ptr.json")")
    list+=("$ck/$stem.safetensors" "$ck/$stem.json")
    if [ $ptr = last ] && [[ " $KEEP_STATE " == *" $name "* ]]; then list+=("$ck/$stem.state.pt"); fi
  done
done
printf '%s\n' "${list[@]}" | sort -u > /tmp/train-files.txt
tar cf - -T /tmp/train-files.txt | gzip -1 | split -b 15M -d - "$OUT/train-runs.tgz.part-"
ls -la "$OUT"
stamp total
