"""Optimiser schedule and freezing, the train step, and kill-safe resumable checkpoints."""
import dataclasses
import importlib.util
import pathlib
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navid_jax import actions, model, optim, sequence
from navid_jax import train_state as ts
from navid_jax.config import NaVidConfig, get_config
from navid_jax.data import Dataset

_spec = importlib.util.spec_from_file_location('helpers', pathlib.Path(__file__).parents[1] / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)

F = 4  # frames per test trajectory
MCFG = get_config('tiny')
# One train config for every step test: one compile. Vision frozen, to test freezing.
TCFG = ts.get_train_config('tiny', lr=3e-3, warmup_steps=2, total_steps=40, train_vision=False,
                           batch_size=2, keep=2)
STEP = ts.jit_train_step(MCFG, TCFG)


@pytest.fixture(scope='module')
def pool():
  """4 packed trajectories of F frames, two query branches each, one padded length."""
  tok = helpers.tokenizer()
  tp = sequence.Template.build(tok, MCFG)
  acts = [actions.Action(actions.FORWARD, 3), actions.Action(actions.LEFT, 2),
          actions.Action(actions.RIGHT, 1), actions.STOP_ACTION]
  instr, branches = [], []
  for i in range(4):
    ins = tok.encode_instruction(helpers.TEXTS[i % 3], MCFG.max_instruction_len)[: 12 + i]
    instr.append(ins)
    branches.append([(t, tp.nav_prompt(ins), actions.answer_ids(tok, acts[(i + t) % 4]))
                     for t in (0, F - 1)])
  length = max(len(sequence.pack_trajectory(tp, b).ids) for b in branches)
  metas = [sequence.pack_trajectory(tp, b, length) for b in branches]
  frames = np.asarray(jax.random.randint(jax.random.key(1), (4, F, 32, 32, 3), 0, 256), np.uint8)
  ids, msk = helpers.instruction_arrays(MCFG, instr)
  return metas, frames, ids, msk


def make_batch(pool, idx):
  metas, frames, ids, msk = pool
  meta = jax.tree.map(jnp.asarray, sequence.stack([metas[i] for i in idx]))
  return model.Batch(meta, jnp.asarray(frames[idx]), jnp.asarray(ids[idx]), jnp.asarray(msk[idx]))


def fresh_state():
  # Committed to the device like restored arrays, so both hit one compiled step.
  return jax.device_put(ts.init_train_state(jax.random.key(0), MCFG, TCFG), jax.devices()[0])


def test_schedule_values():
  c = ts.TrainConfig(lr=1.0, warmup_steps=10, total_steps=110, end_lr_frac=0.1)
  s = optim.lr_schedule(c)
  np.testing.assert_allclose([s(0), s(5), s(10), s(60), s(110), s(500)],
                             [0.0, 0.5, 1.0, 0.1 + 0.9 * 0.5, 0.1, 0.1], atol=1e-6)


def test_optimizer_decay_mask_freeze_and_clip():
  params = {'vision': {'w': jnp.ones((3, 3))}, 'llm': {'w': jnp.ones((2, 2)), 'norm': jnp.ones(2)}}
  grads = jax.tree.map(jnp.zeros_like, params)
  c = ts.TrainConfig(lr=1.0, warmup_steps=0, total_steps=10, end_lr_frac=1.0, weight_decay=0.5)
  upd, _ = optim.make_optimizer(c, params).update(grads, optim.make_optimizer(c, params).init(params), params)
  # zero grads: only decoupled weight decay moves >= 2-D leaves; 1-D leaves untouched
  np.testing.assert_allclose(upd['llm']['w'], -0.5 * np.ones((2, 2)))
  np.testing.assert_allclose(upd['llm']['norm'], 0.0)
  np.testing.assert_allclose(upd['vision']['w'], -0.5 * np.ones((3, 3)))
  frozen = dataclasses.replace(c, train_vision=False)
  tx = optim.make_optimizer(frozen, params)
  upd, _ = tx.update(jax.tree.map(lambda x: 1e3 * jnp.ones_like(x), params), tx.init(params), params)
  np.testing.assert_array_equal(upd['vision']['w'], 0.0)
  # clipping: a huge gradient gives an Adam step of ~lr, not more
  assert float(jnp.abs(upd['llm']['w']).max()) < 1.6
  with pytest.raises(ValueError, match='warmup_steps=20'):
    ts.TrainConfig(warmup_steps=20, total_steps=10)


def test_flat_optimizer_same_updates_as_leaf_by_leaf():
  """flat_optimizer (two flat vectors) gives the leaf-by-leaf optimiser's updates over several
  steps: decay on >= 2-D leaves only, a frozen subtree, clipping that triggers; its state holds
  two vectors per moment; a mesh is refused."""
  rng = np.random.default_rng(0)
  params = {'vision': {'w': jnp.asarray(rng.normal(size=(3, 3)), jnp.float32)},
            'llm': {'w': jnp.asarray(rng.normal(size=(4, 2)), jnp.float32),
                    'norm': jnp.asarray(rng.normal(size=(2,)), jnp.float32),
                    'layers': {'k': jnp.asarray(rng.normal(size=(2, 3, 2)), jnp.float32),
                               'b': jnp.asarray(rng.normal(size=(5,)), jnp.float32)}}}
  for frozen in (False, True):
    c = ts.TrainConfig(lr=0.1, warmup_steps=1, total_steps=10, weight_decay=0.3, grad_clip=0.5,
                       train_vision=not frozen)
    out = {}
    for flat in (False, True):
      cf = dataclasses.replace(c, flat_optimizer=flat)
      tx = optim.make_optimizer(cf, params)
      p, st = params, tx.init(params)
      for k in range(4):
        g = jax.tree.map(lambda x, k=k: jnp.sin(x * (k + 1)) * (3.0 if k == 0 else 0.1), p)
        upd, st = jax.jit(tx.update)(g, st, p)
        p = jax.tree.map(lambda a, u: a + u, p, upd)
      out[flat] = p, st
    for a, b in zip(jax.tree.leaves(out[False][0]), jax.tree.leaves(out[True][0])):
      np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-6)
    if frozen:
      np.testing.assert_array_equal(out[True][0]['vision']['w'], params['vision']['w'])
    moments = [x for x in jax.tree.leaves(out[True][1]) if x.ndim == 1 and x.size > 1]
    n_dec = 8 + 12 + (0 if frozen else 9)
    assert sorted({x.size for x in moments}) == [7, n_dec], [x.shape for x in moments]
  flat, mesh = dataclasses.replace(TCFG, flat_optimizer=True), jax.sharding.Mesh(np.array(jax.devices()[:1]), ('data',))
  for on_mesh in (lambda: ts.jit_train_step(MCFG, flat, mesh=mesh),
                  lambda: ts.abstract_sharded_train_state(MCFG, flat, mesh)):
    with pytest.raises(ValueError, match='flat_optimizer=True runs on one device only'):
      on_mesh()


def test_config_json_round_trip():
  for cfg, cls in [(get_config('navid_7b'), NaVidConfig), (TCFG, ts.TrainConfig)]:
    assert ts.config_from_dict(cls, ts.config_to_dict(cfg)) == cfg
  d = ts.config_to_dict(MCFG)
  d['llm']['widht'] = 3
  with pytest.raises(ValueError, match=r"NaVidConfig\.llm: unknown field\(s\) \['widht'\]"):
    ts.config_from_dict(NaVidConfig, d)
  with pytest.raises(TypeError, match='train_vision: expected bool'):
    ts.config_from_dict(ts.TrainConfig, {'train_vision': 'no'})
  assert ts.config_from_dict(ts.TrainConfig, {'lr': 1}).lr == 1.0  # missing -> defaults


def test_train_step_learns_and_freezes_vision(pool):
  state = fresh_state()
  p0 = jax.device_get(state.params)
  batch = make_batch(pool, [0, 1])
  losses = []
  for _ in range(20):
    state, m = STEP(state, batch)
    assert bool(m['finite'])
    losses.append(float(m['loss']))
  assert int(state.step) == 20
  assert losses[-1] < 0.5 * losses[0], losses
  p1 = jax.device_get(state.params)
  for a, b in zip(jax.tree.leaves(p0['vision']), jax.tree.leaves(p1['vision'])):
    np.testing.assert_array_equal(a, b)
  # Everything trainable moves, except the Q-Former's last text-token FFN (its outputs
  # are unused: only the query outputs leave the Q-Former, so its gradient is zero).
  dead = "['qformer']['layer_1']['ffn']"
  for path, a in jax.tree_util.tree_flatten_with_path(p0)[0]:
    name = jax.tree_util.keystr(path)
    if not name.startswith(("['vision']", dead)):
      assert not np.array_equal(a, _get(p1, path)), name


def _get(tree, path):
  for k in path:
    tree = tree[k.key]
  return tree


def test_non_finite_loss_flags_and_keeps_state(pool):
  state = fresh_state()
  bad = state._replace(params=jax.tree.map(lambda x: x, state.params))
  bad.params['projector'] = jax.tree.map(lambda x: x * jnp.nan, bad.params['projector'])
  keep = jax.device_get(bad)
  new, m = STEP(bad, make_batch(pool, [0, 1]))
  assert not bool(m['finite']) and int(new.step) == 0
  for a, b in zip(jax.tree.leaves(keep), jax.tree.leaves(jax.device_get(new))):
    np.testing.assert_array_equal(a, b)


def _train(state, ds, pos, n, pool):
  it = ds.batches(TCFG.seed, TCFG.batch_size, pos)
  seen = []
  for _ in range(n):
    idx, pos = next(it)
    state, _ = STEP(state, make_batch(pool, idx))
    seen.append(idx.tolist())
  return state, pos, seen


def test_save_restore_resume_identical(pool, tmp_path):
  tok = helpers.tokenizer()
  ds = Dataset(tmp_path / 'data')
  n = len(pool[0])
  ds.append_shard('oracle', dict(frames=pool[1], primitives=np.ones((n, F), np.int32),
                                 length=np.full(n, F), instruction=['x'] * n, instr_ids=[[5]] * n))
  straight, pos_a, seen_a = _train(fresh_state(), ds, None, 6, pool)

  run = tmp_path / 'run'
  ck = ts.open_checkpoints(run, MCFG, TCFG, tokenizer=tok)
  state, pos, seen_b = _train(fresh_state(), ds, None, 3, pool)
  assert ts.save(ck, state, {'data': pos}, metrics={'spl': 0.2})
  assert not ts.save(ck, state, {'data': pos})  # step 3 exists
  ck.close()
  del state
  template = fresh_state()
  restored, extra = ts.restore_latest(run, template)
  assert int(restored.step) == 3 and extra == {'data': pos}
  resumed, pos_b, seen_c = _train(restored, ds, extra['data'], 3, pool)
  assert seen_b + seen_c == seen_a and pos_b == pos_a
  for a, b in zip(jax.tree.leaves(jax.device_get(straight)), jax.tree.leaves(jax.device_get(resumed))):
    np.testing.assert_array_equal(a, b)
  # configs and tokenizer come back; numpy restore from abstract arrays (any device count)
  assert ts.load_run_config(run) == (MCFG, TCFG)
  tok2 = ts.load_tokenizer(run)
  assert tok2.encode(helpers.TEXTS[0]) == tok.encode(helpers.TEXTS[0])
  np_state, _ = ts.restore(run, 3, ts.abstract_train_state(MCFG, TCFG))
  assert all(isinstance(x, np.ndarray) for x in jax.tree.leaves(np_state))
  assert ts.restore_latest(tmp_path / 'nothing', template) is None
  # a resume that would lay the optimiser state out otherwise is refused by name
  ts.check_resume_layout(run, TCFG)
  ts.check_resume_layout(tmp_path / 'nothing', dataclasses.replace(TCFG, flat_optimizer=True))
  with pytest.raises(ValueError, match=r'saved with train\.flat_optimizer=False, this run asks for '
                                       r'train\.flat_optimizer=True'):
    ts.check_resume_layout(run, dataclasses.replace(TCFG, flat_optimizer=True))


def test_best_checkpoint_kept_beside_latest(tmp_path):
  tcfg = dataclasses.replace(TCFG, keep=2)
  ck = ts.open_checkpoints(tmp_path, MCFG, tcfg)
  state = ts.TrainState(jnp.int32(0), {'w': jnp.zeros(4)}, {'m': jnp.zeros(4)}, jnp.zeros(2, jnp.uint32))
  spl = {1: 0.1, 2: 0.7, 3: 0.3, 5: 0.2}
  for s in range(1, 5):
    st = state._replace(step=jnp.int32(s), params={'w': jnp.full(4, float(s))})
    ts.save(ck, st, {'s': s}, metrics={'spl': spl[s]} if s in spl else None)
  ck.close()
  ck = ts.open_checkpoints(tmp_path, MCFG, tcfg)  # a restarted run: metrics read from disk
  for s in range(5, 7):
    st = state._replace(step=jnp.int32(s), params={'w': jnp.full(4, float(s))})
    ts.save(ck, st, {'s': s}, metrics={'spl': spl[s]} if s in spl else None)
  assert ts.all_steps(tmp_path) == [2, 5, 6] and ts.best_step(tmp_path) == 2
  best, extra = ts.restore_best(tmp_path, state)
  assert extra == {'s': 2} and float(best.params['w'][0]) == 2.0
  # Restored on 2 devices, sharded, from a checkpoint written on one.
  out = subprocess.run([sys.executable, '-c', _SHARDED, str(tmp_path)], env=helpers.cpu_devices_env(2), capture_output=True,
                       text=True, timeout=120)
  assert out.returncode == 0, out.stderr[-2000:]
  assert out.stdout.split()[-1] == 'ok'


_SHARDED = """
import sys, jax, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from navid_jax import train_state as ts
mesh = Mesh(np.array(jax.devices()), ('x',))
sds = lambda shape, dt, *spec: jax.ShapeDtypeStruct(shape, dt, sharding=NamedSharding(mesh, P(*spec)))
t = ts.TrainState(sds((), np.int32), {'w': sds((4,), np.float32, 'x')}, {'m': sds((4,), np.float32)},
                  sds((2,), np.uint32))
st, extra = ts.restore_best(sys.argv[1], t)
w = st.params['w']
assert len(jax.devices()) == 2 and w.sharding == t.params['w'].sharding, w.sharding
assert [s.data.shape for s in w.addressable_shards] == [(2,), (2,)]
assert w.tolist() == [2.0] * 4 and int(st.step) == 2 and extra == {'s': 2}
print('ok')
"""


_CHILD = """
import sys, jax.numpy as jnp, numpy as np
from navid_jax import train_state as ts
from navid_jax.config import get_config
run = sys.argv[1]
ck = ts.open_checkpoints(run, get_config('tiny'), ts.get_train_config('tiny', keep=2))
W = (1024, 2048)
tmpl = ts.TrainState(np.int32(0), {'w': np.zeros(W, np.float32)}, {'m': np.zeros(5, np.float32)},
                     np.zeros(2, np.uint32))
last = ts.restore_latest(run, tmpl)
s = 0 if last is None else int(last[0].step)
while True:
  s += 1
  st = ts.TrainState(jnp.int32(s), {'w': jnp.full(W, s, jnp.float32)},
                     {'m': jnp.full(5, -s, jnp.float32)}, jnp.array([s, 7], jnp.uint32))
  print('saving', s, flush=True)
  ts.save(ck, st, {'data': {'epoch': s, 'offset': 3 * s}})
"""


def test_sigkill_mid_save_never_picked_up(tmp_path):
  """A child saves 8 MB states in a loop (about 50 ms a save) and is killed a random
  moment into a save; a second child resumes from the first's latest and is killed
  the same way. The parent restores the newest committed step, with correct values."""
  rng = np.random.default_rng()
  mid_save = 0
  for attempt in range(4):  # twice at least; more only if no kill landed inside a save
    if attempt >= 2 and mid_save:
      break
    err = open(tmp_path / f'child{attempt}.err', 'w+')  # a file: a full pipe would block the child
    p = subprocess.Popen([sys.executable, '-c', _CHILD, str(tmp_path / 'run')],
                         stdout=subprocess.PIPE, stderr=err, text=True)
    try:
      lines = [p.stdout.readline() for _ in range(3)]  # two saves complete, a third begun
      if not all(line.startswith('saving') for line in lines):
        err.seek(0)
        raise AssertionError(f'child failed: {lines} {err.read()[-2000:]}')
      time.sleep(rng.uniform(0.0, 0.02))
    finally:
      p.send_signal(signal.SIGKILL)
      p.wait()
    s_kill = int(lines[-1].split()[1])
    err.close()
    steps = ts.all_steps(tmp_path / 'run')
    mid_save += s_kill not in steps
    assert steps and steps[-1] in (s_kill - 1, s_kill)
  tmpl = ts.TrainState(np.int32(0), {'w': np.zeros((1024, 2048), np.float32)},
                       {'m': np.zeros(5, np.float32)}, np.zeros(2, np.uint32))
  state, extra = ts.restore_latest(tmp_path / 'run', tmpl)
  s = int(state.step)
  assert s == ts.all_steps(tmp_path / 'run')[-1]
  assert (state.params['w'] == s).all() and (state.opt_state['m'] == -s).all()
  assert state.rng.tolist() == [s, 7] and extra == {'data': {'epoch': s, 'offset': 3 * s}}
  assert mid_save >= 1, 'no kill landed inside a save; the test proved nothing'


def test_non_finite_error_names_the_step_and_a_target_overflow():
  m = dict(finite=np.bool_(False), loss=np.float32(np.nan), grad_norm=np.float32(1.0))
  with pytest.raises(FloatingPointError, match=r'at step 7; the state was not updated'):
    ts.raise_if_non_finite(m, 7)
  with pytest.raises(FloatingPointError, match=r'at step 7 \(a packed row had 3 target tokens past model.loss_targets'):
    ts.raise_if_non_finite(dict(m, targets_over=np.int32(3)), 7)
  ts.raise_if_non_finite(dict(m, finite=np.bool_(True)), 7)
