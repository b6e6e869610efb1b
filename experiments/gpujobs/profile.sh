#!/usr/bin/env bash
# Issues 5 and 6: where the time goes, on one GPU, in one call (~6 minutes on a warm H100).
#  1. bench agent, navid_7b shapes, candidate scoring at 100 frames (issue 5's (b), goal 15 ms),
#     with each part's kernel table (--parts --profile), medians of 30 iterations;
#  2. bench train, `base` packed, pallas:32 (issue 6's MFU row, goal 40%), with its kernel table
#     (every device event summed by kind, not only the 12 largest).
# Each stage has its own timeout and log under $OUT; the JSON is rewritten after every row.
# AGENT_PRESET, TRAIN_PRESET, ATTENTION, ITERS override for a smoke test on the CPU.
source "$(dirname "$0")/env.sh" || exit 1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
PY=${PY:-python3}
ITERS=${ITERS:-30}
timeout 240 $PY -m experiments.bench agent --preset "${AGENT_PRESET:-navid_7b}" --batches \
  --suffix-instruction-len -1 --iters "$ITERS" --hist 100 --parts --profile --modes candidates \
  --out "$OUT/agent_profile.json" > "$OUT/agent.log" 2>&1
echo "bench agent: rc=$?"; tail -25 "$OUT/agent.log"
timeout 300 $PY -m experiments.bench train --presets "${TRAIN_PRESET:-base}" --batch 4 --no-per-sample \
  --iters 5 --attention "${ATTENTION:-pallas:32}" --profile \
  --out "$OUT/train_profile.json" > "$OUT/train.log" 2>&1
echo "bench train: rc=$?"; tail -30 "$OUT/train.log"
