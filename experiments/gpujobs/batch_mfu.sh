#!/usr/bin/env bash
# Issue 6: the `base` MFU against rows per step. The thirty-seventh session (H100): batch 4 flat
# 90.7 ms (computed-pairs MFU 29.4%), batch 8 flat 150.1 ms (35.2%), batch 16 out of memory.
# One call: `bench train` on `base` packed (pallas:32, flat optimiser, loss_targets=512) at
# BATCHES (default 8 10 12), one process each so that every row's peak_mem_gib is its own
# (the allocator's peak: the headroom). ~7 minutes on an H100. TRAIN_PRESET, ATTENTION, ITERS,
# TARGETS, BATCHES override for a smoke test on the CPU.
source "$(dirname "$0")/env.sh" || exit 1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
PY=${PY:-python3}
for b in ${BATCHES:-8 10 12}; do
  timeout 170 $PY -m experiments.bench train --presets "${TRAIN_PRESET:-base}" --batch "$b" --no-per-sample \
    --iters "${ITERS:-5}" --attention "${ATTENTION:-pallas:32}" --train-set flat_optimizer=true \
    --set "loss_targets=${TARGETS:-512}" --out "$OUT/train_batch$b.json" > "$OUT/train_batch$b.log" 2>&1
  echo "batch $b: rc=$?"; grep -E '^row:|rror' "$OUT/train_batch$b.log" | tail -2
done
