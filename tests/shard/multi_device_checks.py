"""Run on 8 CPU devices by test_sharding.py in a subprocess (the device count must be set
before jax starts): `XLA_FLAGS=--xla_force_host_platform_device_count=8 python
multi_device_checks.py OUT_JSON TMP_DIR [train] [collect] [plan]`.

Writes measured differences and facts as JSON; the test asserts on them.
"""
import dataclasses
import importlib.util
import json
import os
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
jax.config.update('jax_compilation_cache_dir', os.environ.get('NAVID_JAX_CACHE', str(ROOT / '.jax_cache')))
jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.5)

from navid_jax import actions, bench_memory, model, sequence, sharding  # noqa: E402
from navid_jax import train_state as ts  # noqa: E402
from navid_jax.config import get_config  # noqa: E402

_spec = importlib.util.spec_from_file_location('helpers', ROOT / 'tests' / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)
if os.environ.get('NAVID_COMPILE_LOG'):
  _spec = importlib.util.spec_from_file_location('compile_census', ROOT / 'tests' / 'compile_census.py')
  _census = importlib.util.module_from_spec(_spec)
  _spec.loader.exec_module(_census)
  _census.log_compiles(os.environ['NAVID_COMPILE_LOG'], 'tests/shard/multi_device_checks.py')

F = 4
_T = get_config('tiny')  # one block each, no Q-Former: a short compile on 8 CPU devices
MCFG = get_config('tiny', use_context_token=False, vision=dataclasses.replace(_T.vision, depth=1),
                  llm=dataclasses.replace(_T.llm, depth=1))
TCFG = ts.get_train_config('tiny', lr=3e-3, warmup_steps=0, total_steps=10, batch_size=8)
RULES = sharding.ShardingRules(min_elems=256)  # tiny matrices are sharded too


def max_diff(a, b) -> float:
  d = jax.tree.map(lambda x, y: float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
                   if np.size(x) else 0.0, jax.device_get(a), jax.device_get(b))
  return max(jax.tree.leaves(d))


def tiny_batch() -> model.Batch:
  tok = helpers.tokenizer()
  tp = sequence.Template.build(tok, MCFG)
  instr, branches = [], []
  for i in range(8):
    ins = tok.encode_instruction(helpers.TEXTS[i % 3], MCFG.max_instruction_len)[: 10 + i]
    instr.append(ins)
    branches.append([(t, tp.nav_prompt(ins), actions.answer_ids(tok, actions.action_from_index((3 * i + t) % 10)))
                     for t in (0, F - 1)])
  length = max(len(sequence.pack_trajectory(tp, b).ids) for b in branches)
  meta = sequence.stack([sequence.pack_trajectory(tp, b, length) for b in branches])
  frames = np.asarray(jax.random.randint(jax.random.key(1), (8, F, 32, 32, 3), 0, 256), np.uint8)
  ids, msk = helpers.instruction_arrays(MCFG, instr)
  return model.Batch(meta, frames, ids, msk)


def check_train(tmp: str) -> dict:
  """2 steps on a 4x2 mesh and on one device from the same state; a checkpoint of the
  4x2 state restored onto 8x1, 2x4 and one device."""
  out = {}
  batch = tiny_batch()
  mesh = sharding.make_mesh('data=4,fsdp=2')
  st = ts.init_train_state_sharded(jax.random.key(0), MCFG, TCFG, mesh, RULES)
  # The one-device run starts from the same values (a second init compile costs more than
  # it tests: random init under out_shardings is sharding-invariant by construction).
  one = jax.device_put(jax.device_get(st), jax.devices()[0])
  step1 = ts.jit_train_step(MCFG, TCFG)
  losses1 = []
  for _ in range(2):
    one, m = step1(one, jax.tree.map(jnp.asarray, batch))
    losses1.append(float(m['loss']))
  names = jax.tree_util.tree_flatten_with_path(st.params)[0]
  out['sharded_leaves'] = sum(1 for _, x in names if 'fsdp' in jax.tree.leaves(tuple(x.sharding.spec)))
  out['param_leaves'] = len(names)
  big = st.params['llm']['layers_0']['mlp']['up_proj']['kernel']
  out['big_leaf'] = dict(shape=list(big.shape), shard=list(big.addressable_shards[0].data.shape),
                         devices=len(big.sharding.device_set))
  step_m = ts.jit_train_step(MCFG, TCFG, mesh, RULES)
  losses_m, first = [], st
  for _ in range(2):
    st, m = step_m(st, sharding.shard_batch(batch, mesh))
    losses_m.append(float(m['loss']))
  out['donated'] = bool(first.params['llm']['lm_head']['kernel'].is_deleted())
  out['losses_one'], out['losses_mesh'] = losses1, losses_m
  out['param_diff'] = max_diff(st.params, one.params)
  out['opt_diff'] = max_diff(st.opt_state, one.opt_state)
  out['step'] = int(st.step)
  out['params'] = jax.device_get(st.params)
  out['out_sharding_kept'] = str(st.params['llm']['layers_0']['mlp']['up_proj']['kernel'].sharding.spec)

  # Checkpoint saved from the 4x2 mesh, restored on 8x1 and on one device.
  run_dir = os.path.join(tmp, 'run')
  ck = ts.open_checkpoints(run_dir, MCFG, TCFG)
  ts.save(ck, st, {'data_position': 7})
  ck.close()
  saved = jax.device_get(st)
  for name, spec, devs in (('8x1', 'data=8,fsdp=1', None), ('1', 'data=1', jax.devices()[:1]),
                           ('2x4', 'data=2,fsdp=4', None)):
    tm = sharding.make_mesh(spec, devs)
    tmpl = ts.abstract_sharded_train_state(MCFG, TCFG, tm, RULES)
    got, extra = ts.restore(run_dir, 2, tmpl)
    want_sh = jax.tree.leaves(tmpl)
    out[f'restore_{name}'] = dict(
        diff=max_diff(got, saved), extra=extra,
        shardings_match=all(g.sharding.is_equivalent_to(w.sharding, g.ndim)
                            for g, w in zip(jax.tree.leaves(got), want_sh)),
        devices=len(got.params['llm']['lm_head']['kernel'].sharding.device_set),
        fsdp_shard=list(got.params['llm']['layers_0']['mlp']['up_proj']['kernel'].addressable_shards[0].data.shape))
  return out


def check_collect(params) -> dict:
  """DAgger rollouts (beta 0.5: expert and model actions mixed) of 6 worlds: as they are on
  one device, and padded to 8 and split over the 8 devices."""
  from experiments import pipeline
  from navid_jax import agent as agent_lib
  from sim.config import get_sim_config
  # Episodes sampled for the e2e tests' cap of 40 steps (valid ones); rolled out for the
  # first 16 (then a forced stop): the comparison needs steps, not finished episodes.
  w = pipeline.worlds('train', list(range(6)), get_sim_config('tiny', max_steps=40), 0)
  scfg = get_sim_config('tiny', max_steps=16)
  ag = agent_lib.Agent(MCFG, helpers.tokenizer(), agent_lib.AgentConfig(max_steps=scfg.max_steps))
  key = jax.random.key(3)
  plain = pipeline.rollout_agent(ag, params, w, scfg, key, beta=0.5)
  mesh = sharding.make_mesh('data=8')
  sharded = pipeline.rollout_agent(ag, params, w, scfg, key, beta=0.5, mesh=mesh)
  out = dict(keys=sorted(plain) == sorted(sharded), worlds=int(len(sharded['valid'])))
  for k in plain:
    same_shape = jax.tree.map(lambda x, y: np.shape(x) == np.shape(y), plain[k], sharded[k])
    out[f'diff_{k}'] = max_diff(plain[k], sharded[k]) if all(jax.tree.leaves(same_shape)) else float('inf')
  out['mean_vs_host'] = max_diff(sharded['metrics_mean'],
                                 {k: np.mean(np.asarray(v, np.float64)) for k, v in plain['metrics'].items()})
  q = sharded['queried']
  out['queries'] = int(q.sum())
  out['model_chosen'] = int(np.sum((sharded['model_actions'] >= 0) & q))
  return out


def check_plan() -> dict:
  cfg = get_config('navid_7b')
  tcfg = ts.get_train_config('navid_7b')
  mesh = sharding.make_mesh('data=1,fsdp=8')
  rules = sharding.ShardingRules()
  sh = ts.state_shardings(cfg, tcfg, mesh, rules)
  init = lambda k: ts._init_train_state(k, cfg, tcfg)
  abstract = jax.eval_shape(jax.jit(init, out_shardings=sh), jax.random.key(0))  # as init would make it
  per_dev = lambda tree: int(sum(np.prod(x.sharding.shard_shape(x.shape)) * np.dtype(x.dtype).itemsize
                                 for x in jax.tree.leaves(tree)))
  big_unsharded = []
  for path, x in jax.tree_util.tree_flatten_with_path(abstract.params)[0]:
    if x.ndim >= 2 and np.prod(x.shape) >= rules.min_elems and x.sharding.shard_shape(x.shape) == x.shape:
      big_unsharded.append(sharding.leaf_name(path))
  p = bench_memory.plan(cfg, tcfg, 8, 32, 4096, 400, activations=False)
  return dict(params_dev=per_dev(abstract.params), opt_dev=per_dev(abstract.opt_state),
              params_total=int(sum(np.prod(x.shape) * 4 for x in jax.tree.leaves(abstract.params))),
              plan_params=p['params'], plan_opt=p['opt_state'], plan_grads=p['grads'],
              big_unsharded=big_unsharded, large_leaves=sum(
                  1 for x in jax.tree.leaves(abstract.params) if x.ndim >= 2 and np.prod(x.shape) >= rules.min_elems))


def main(argv):
  out_path, tmp, parts = argv[0], argv[1], set(argv[2:]) or {'train', 'collect', 'plan'}
  res = dict(devices=len(jax.devices()), platform=jax.devices()[0].platform)
  params = lambda: jax.device_get(ts.init_train_state(jax.random.key(0), MCFG, TCFG).params)
  for name, fn in (('train', lambda: check_train(tmp)), ('collect', lambda: check_collect(params())),
                   ('plan', check_plan)):
    if name in parts:
      t0 = time.time()
      res[name] = fn()
      res[name]['seconds'] = round(time.time() - t0, 1)
      if name == 'train':  # the collection runs the trained tiny model
        params = lambda r=res['train'].pop('params'): r
  with open(out_path + '.tmp', 'w') as f:
    json.dump(res, f, indent=1)
  os.replace(out_path + '.tmp', out_path)


if __name__ == '__main__':
  main(sys.argv[1:])
