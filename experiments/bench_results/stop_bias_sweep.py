"""SR and stop agreement of a run's checkpoint under stop biases: `python experiments/bench_results/stop_bias_sweep.py RUN STEP B1,B2,... SETTINGS...` (tiny preset; SETTINGS are the run's --set values). Made the RESULTS table of the twentieth session."""
import json, sys
import jax
from experiments import pipeline, training
from experiments import train as tr
from navid_jax import agent as agent_lib, train_state
run_dir, step, biases, sets = sys.argv[1], int(sys.argv[2]), [float(b) for b in sys.argv[3].split(',')], sys.argv[4:]
job = tr.parse(['--preset', 'tiny', '--run-dir', run_dir, '--set', *sets])
rc = job.run
tok = train_state.load_tokenizer(run_dir)
w_eval = pipeline.worlds(rc.eval_split, list(range(rc.eval_episodes)), job.sim, rc.seed)
w_fit = pipeline.worlds('train', list(range(rc.agree_train_episodes)), job.sim, rc.seed)
state, _ = train_state.restore(run_dir, step, train_state.abstract_train_state(job.model, job.train))
for b in biases:
  acfg = agent_lib.AgentConfig(max_steps=job.sim.max_steps, stop_bias=b)
  res = training.evaluate(job, tok, state.params, w_eval, jax.random.key(step), agent_cfg=acfg, w_train=w_fit)
  print(json.dumps(dict(step=step, stop_bias=b, **res)), flush=True)
