#!/usr/bin/env bash
# Issue 8: more houses, not more routes (see README.md here). One call: train h1k and h8k side by
# side for ~7.5 minutes, pack their checkpoints into $OUT/houses.tgz; once both are at step
# 8,000, evaluate them on val_unseen and val_seen (500 episodes each) instead.
source "$(dirname "$0")/env.sh" || exit 1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
PY=${PY:-python3}
source experiments/gpujobs/recipe.sh   # RECIPE, EPISODES, STEPS (WARMUP, EXTRA)
LIMIT_S=${LIMIT_S:-440}; EVAL_EPISODES=${EVAL_EPISODES:-500}   # overridable for a smoke test
RUNS=${RUNS:-"h1k:1024 h8k:8192"}  # name:pool pairs; RUNS="h8k:8192" trains one alone (faster per run)
todo=0
for r in $RUNS; do [ "$(last_step runs/${r%%:*})" -ge $STEPS ] || todo=1; done
if [ $todo = 1 ]; then
  for r in $RUNS; do
    name=${r%%:*}; pool=${r##*:}
    echo "train $name (sim.num_train_scenes=$pool) from step $(last_step runs/$name)"
    timeout $((LIMIT_S + 100)) $PY -m experiments.train --preset tiny --run-dir runs/$name \
      --set $RECIPE sim.num_train_scenes=$pool run.time_limit_s=$LIMIT_S > "$OUT/train_$name.log" 2>&1 &
  done
  wait
  for r in $RUNS; do
    name=${r%%:*}; cp runs/$name/log.jsonl "$OUT/log_$name.jsonl" 2>/dev/null
    tail -2 "$OUT/train_$name.log"; echo "$name at step $(last_step runs/$name)"
  done
  names=(); for r in $RUNS; do names+=("${r%%:*}"); done
  (cd runs && tar -czf "$OUT/houses.tgz" --exclude=data "${names[@]}") && ls -la "$OUT/houses.tgz" || rm -f "$OUT/houses.tgz"
else
  for r in $RUNS; do
    name=${r%%:*}
    timeout 270 $PY -m experiments.evaluate --run-dir runs/$name --checkpoint latest \
      --splits val_unseen val_seen --episodes $EVAL_EPISODES --videos 0 \
      --out "$OUT/eval_$name" > "$OUT/eval_$name.log" 2>&1 &
  done
  wait
  for r in $RUNS; do tail -6 "$OUT/eval_${r%%:*}.log"; done
fi
