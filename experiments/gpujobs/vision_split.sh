#!/usr/bin/env bash
# Issue 5 (b): the agent's candidate step at 100 frames, navid_7b shapes, one card, one call
# (~6 minutes on a warm H100): the vision blocks' weights stacked (sliced out of the stack,
# a copy each, on every frame) against split per block (model.inference_params), then split
# with every attention on XLA instead of cuDNN ($NAVID_ATTENTION=xla). --parts gives each
# part's time; medians of $ITERS iterations. Run on an H200, 2026-12-25: no wall-time gain
# (BENCHMARKS.md, thirty-sixth session).
# AGENT_PRESET, ITERS override for a smoke test on the CPU.
source "$(dirname "$0")/env.sh" || exit 1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
PY=${PY:-python3}
run() {  # name, env, --vision-layers
  env $2 timeout 170 $PY -m experiments.bench agent --preset "${AGENT_PRESET:-navid_7b}" --batches \
    --suffix-instruction-len -1 --iters "${ITERS:-30}" --hist 100 --parts --modes candidates \
    --vision-layers "$3" --out "$OUT/agent_$1.json" > "$OUT/agent_$1.log" 2>&1
  echo "$1: rc=$?"; grep -E '^latency' "$OUT/agent_$1.log" | tail -4
}
run stacked NAVID_ATTENTION=auto stacked
run split NAVID_ATTENTION=auto split
run split_xla NAVID_ATTENTION=xla split
