# Sourced by houses.sh and dagger_houses.sh: the t8k / h8k training recipe (RESULTS.md, "Thirty-third
# session" and "Thirty-seventh session") as --set fields in RECIPE. EPISODES, STEPS and WARMUP
# override for a smoke test; EXTRA adds more fields (e.g. model.history_capacity=64). The train
# scene pool (sim.num_train_scenes) is each script's own.
EPISODES=${EPISODES:-8192}; STEPS=${STEPS:-8000}
RECIPE="run.train_episodes=$EPISODES train.total_steps=$STEPS train.warmup_steps=${WARMUP:-100} train.batch_size=16
  train.eval_every=100000 train.save_every=500 run.collect_batch=256 run.reasoning_ratio=0 run.qa_ratio=0
  run.agree_train_episodes=0 run.eval_episodes=32 run.max_branches=12 model.prev_action=true
  model.vision.stem=conv model.frame_aux_weight=0.25 model.frame_aux_pool=mean run.prev_dropout=0.5
  ${EXTRA:-}"
