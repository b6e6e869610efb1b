#!/usr/bin/env bash
# Issue 6: the LM head on the answer tokens only (model.loss_targets), against the head over
# every token, on the same card in one call: `bench train` on `base` packed (pallas:32, the
# MFU row), first as it is, then with --set loss_targets=$TARGETS (at least the most answer
# tokens of a row: 25 queries of <= 16 tokens here; a smaller bound is refused by name).
# Compare step_ms (MFU counts the head's FLOPs only where it runs). ~5 minutes on an H100.
# TRAIN_PRESET, ATTENTION, ITERS, TARGETS, EXTRA override for a smoke test on the CPU.
source "$(dirname "$0")/env.sh" || exit 1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
PY=${PY:-python3}
for v in all targets; do
  set_args=(); [ $v = targets ] && set_args=(--set "loss_targets=${TARGETS:-512}")
  timeout 270 $PY -m experiments.bench train --presets "${TRAIN_PRESET:-base}" --batch 4 --no-per-sample \
    --iters "${ITERS:-5}" --attention "${ATTENTION:-pallas:32}" "${set_args[@]}" ${EXTRA:-} \
    --out "$OUT/train_head_$v.json" > "$OUT/train_head_$v.log" 2>&1
  echo "head over $v tokens: rc=$?"; grep -E '^row:|error' "$OUT/train_head_$v.log" | tail -3
done
