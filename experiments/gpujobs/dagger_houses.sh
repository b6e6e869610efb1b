#!/usr/bin/env bash
# Issue 8: DAgger in houses the oracle data never used (see README.md here). From the committed
# h8k checkpoint (experiments/checkpoints/h8k_step8000.tgz; 8,192 oracle episodes in 8,192 houses),
# DAgger rounds with the train scene pool raised to 65,536: the oracle episodes 0..8,191 keep their
# houses (a scene depends on its index only, sim/episodes.py split_keys), round r's episodes
# (8,192 + ...) are drawn in houses 8,192 and up, never seen. Then both splits, 500 episodes each.
# The rounds must finish in one call: $OUT/dagger_houses.tgz holds the checkpoints, not the DAgger
# rounds' data shards (hundreds of MB), so a call that finds a carried run stopped mid-DAgger refuses
# to go on without them; one that finds the rounds done (carry the tgz in .gpujobs/carry/) evaluates.
source "$(dirname "$0")/env.sh" || exit 1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
PY=${PY:-python3}
SRC_TGZ=${SRC_TGZ:-experiments/checkpoints/h8k_step8000.tgz}; SRC=${SRC:-h8k}  # the run it starts from
NAME=${NAME:-h8kd}; POOL=${POOL:-65536}
source experiments/gpujobs/recipe.sh   # RECIPE and the source run's EPISODES, STEPS (WARMUP, EXTRA)
ROUNDS=${ROUNDS:-4}; PER_ROUND=${PER_ROUND:-512}; ROUND_STEPS=${ROUND_STEPS:-500}
LIMIT_S=${LIMIT_S:-440}; EVAL_EPISODES=${EVAL_EPISODES:-500}
if [ ! -d runs/$NAME ]; then
  tmp=$(mktemp -d) && tar -xzf "$SRC_TGZ" -C "$tmp" && chmod -R u+w "$tmp" && mv "$tmp/$SRC" runs/$NAME || exit 1
  echo "runs/$NAME: $SRC_TGZ's $SRC"
fi
rounds_done() {  # rounds recorded in dagger.json
  $PY -c "import json,sys; print(len(json.load(open(sys.argv[1]))['rounds']))" runs/$NAME/dagger.json 2>/dev/null || echo 0
}
if [ "$(rounds_done)" -lt $ROUNDS ] && [ "$(last_step runs/$NAME)" -gt $STEPS ] && [ ! -e runs/$NAME/data/index.json ]; then
  echo "runs/$NAME is at step $(last_step runs/$NAME), past the source's $STEPS, without its DAgger data (a carried" \
       "checkpoint): going on would train without the earlier rounds' shards. Start over (remove" \
       ".gpujobs/carry/dagger_houses.tgz) with a larger LIMIT_S, or fewer ROUNDS / PER_ROUND." >&2
  exit 1
fi
if [ "$(rounds_done)" -lt $ROUNDS ]; then
  echo "dagger $NAME (sim.num_train_scenes=$POOL) from round $(($(rounds_done) + 1)) of $ROUNDS"
  timeout $((LIMIT_S + 100)) $PY -m experiments.dagger --preset tiny --run-dir runs/$NAME --rounds $ROUNDS \
    --episodes-per-round $PER_ROUND --steps-per-round $ROUND_STEPS --set $RECIPE sim.num_train_scenes=$POOL run.time_limit_s=$LIMIT_S \
    > "$OUT/dagger_$NAME.log" 2>&1
  echo "dagger rc=$?"; tail -8 "$OUT/dagger_$NAME.log"
  cp runs/$NAME/log.jsonl "$OUT/log_$NAME.jsonl" 2>/dev/null; cp runs/$NAME/dagger.json "$OUT/" 2>/dev/null
  (cd runs && tar -czf "$OUT/dagger_houses.tgz" --exclude=data $NAME) && ls -la "$OUT/dagger_houses.tgz"
fi
if [ "$(rounds_done)" -ge $ROUNDS ]; then
  timeout 270 $PY -m experiments.evaluate --run-dir runs/$NAME --checkpoint latest \
    --splits val_unseen val_seen --episodes $EVAL_EPISODES --videos 0 --out "$OUT/eval_$NAME" > "$OUT/eval_$NAME.log" 2>&1
  echo "evaluate rc=$?"; tail -6 "$OUT/eval_$NAME.log"
fi
