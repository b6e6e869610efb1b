#!/usr/bin/env bash
# Issue 6: the optimiser over two flat vectors (train.flat_optimizer) against leaf by leaf, on
# the same card in one call: `bench train` on `base` packed (pallas:32, the MFU row), as it is,
# then --train-set flat_optimizer=true, then that with --set loss_targets=$TARGETS (the
# thirty-sixth session's 89.0 -> 85.5 ms, H200). Compare step_ms. ~7 minutes on an H100.
# On the CPU (XLA's CPU fusions, `base`, the update alone): 1,503 fusions leaf by leaf against
# 269 flat. TRAIN_PRESET, ATTENTION, ITERS, TARGETS override for a smoke test on the CPU.
source "$(dirname "$0")/env.sh" || exit 1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
PY=${PY:-python3}
for v in tree flat flat_targets; do
  extra=()
  [ $v != tree ] && extra+=(--train-set flat_optimizer=true)
  [ $v = flat_targets ] && extra+=(--set "loss_targets=${TARGETS:-512}")
  timeout 180 $PY -m experiments.bench train --presets "${TRAIN_PRESET:-base}" --batch 4 --no-per-sample \
    --iters "${ITERS:-5}" --attention "${ATTENTION:-pallas:32}" "${extra[@]}" \
    --out "$OUT/train_opt_$v.json" > "$OUT/train_opt_$v.log" 2>&1
  echo "optimizer $v: rc=$?"; grep -E '^row:|rror' "$OUT/train_opt_$v.log" | tail -3
done
