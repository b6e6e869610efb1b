"""The RGB-Seq2Seq baseline (`navid_jax.seq2seq`, `experiments.train_seq2seq`): the per-step
agent equals the teacher-forced trajectory forward, the inflection-weighted loss, training
on a stored dataset, resume, and evaluation through the evaluator's rollout."""
import importlib.util
import json
import os
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import evaluate, evaluation, run_dirs, train_seq2seq
from navid_jax import data, train_state
from navid_jax import seq2seq as s2s

_spec = importlib.util.spec_from_file_location('helpers', pathlib.Path(__file__).parents[1] / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)

CFG = s2s.get_config('tiny')
B, T = 3, 6
APPLY = jax.jit(s2s.apply, static_argnums=1)
LOSS = jax.jit(s2s.loss_fn, static_argnums=1)


@pytest.fixture(scope='module')
def params():
  return s2s.init_params(jax.random.key(0), CFG)


def _inputs(seed=1, lens=(5, 9, 3)):
  frames = jax.random.randint(jax.random.key(seed), (B, T, 32, 32, 3), 0, 256).astype(jnp.uint8)
  ids, msk = np.zeros((B, CFG.max_instruction_len), np.int32), np.zeros((B, CFG.max_instruction_len), bool)
  for b, n in enumerate(lens):
    ids[b, :n], msk[b, :n] = np.arange(1, n + 1) * (b + 2) % 400, True
  return frames, ids, msk


def test_agent_equals_teacher_forced_forward(params):
  """act() step by step, feeding back its own actions == apply() on those actions; the
  instruction's padding and the other rows of the batch change nothing."""
  frames, ids, msk = _inputs()
  ag = s2s.Seq2SeqAgent(CFG)
  st = ag.reset(params, [list(ids[b, :msk[b].sum()]) for b in range(B)])
  act = jax.jit(ag.act_fn)
  logits, prims = [], []
  for t in range(T):
    st, p, lg = act(params, st, frames[:, t])
    logits.append(lg)
    prims.append(p)
  logits, prims = jnp.stack(logits, 1), jnp.stack(prims, 1)
  np.testing.assert_array_equal(prims, jnp.argmax(logits, -1))
  full = APPLY(params, CFG, frames, ids, msk, prims)
  np.testing.assert_allclose(full, logits, atol=1e-5)
  garbage = np.where(msk, ids, 7)
  np.testing.assert_allclose(APPLY(params, CFG, frames, garbage, msk, prims), full, atol=1e-6)
  one = s2s.apply(params, CFG, frames[1:2], ids[1:2], msk[1:2], prims[1:2])   # another batch size
  np.testing.assert_allclose(one, full[1:2], atol=1e-5)
  # Causal in time: changing frame 4 leaves steps 0..3 alone.
  f2 = frames.at[:, 4].set(0)
  out2 = APPLY(params, CFG, f2, ids, msk, prims)
  np.testing.assert_allclose(out2[:, :4], full[:, :4], atol=1e-6)
  assert not np.allclose(out2[:, 4], full[:, 4])


def test_inflection_weighted_loss(params):
  frames, ids, msk = _inputs()
  acts = np.array([[1, 1, 2, 2, 1, 0], [3, 3, 3, 0, 0, 0], [1, 2, 2, 2, 2, 0]], np.int32)
  valid = np.array([[1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 0, 0], [0, 0, 0, 0, 0, 0]], bool)   # row 2: no steps
  infl = s2s.inflections(acts, valid)
  np.testing.assert_array_equal(infl, [[1, 0, 1, 0, 1, 1], [1, 0, 0, 1, 0, 0], [0] * 6])
  assert s2s.inflection_coef(acts, valid) == pytest.approx(10 / 6)
  batch = s2s.Batch(frames, ids, msk, acts, valid)
  logp = np.asarray(jax.nn.log_softmax(APPLY(params, CFG, frames, ids, msk, acts), -1))
  ce = -np.take_along_axis(logp, acts[..., None], -1)[..., 0]
  for coef in (1.0, 3.2):
    w = np.where(infl, coef, 1.0) * valid
    want = np.mean([(w[b] * ce[b]).sum() / w[b].sum() for b in (0, 1)])   # episodes with steps only
    loss, m = LOSS(params, CFG, batch, coef)
    assert float(loss) == pytest.approx(want, rel=1e-5)
  assert int(m['steps']) == 10
  with pytest.raises(ValueError, match='at least one valid step'):
    s2s.inflection_coef(acts, np.zeros_like(valid))


def test_errors():
  with pytest.raises(ValueError, match='multiple of 2\\^2'):
    s2s.get_config('tiny', image_size=34)
  with pytest.raises(ValueError, match="unknown seq2seq preset 'huge'"):
    s2s.get_config('huge')
  frames, ids, msk = _inputs()
  with pytest.raises(ValueError, match=r'uint8 \[...,32,32,3\]'):
    s2s.apply({}, CFG, frames[..., :2], ids, msk, np.zeros((B, T), np.int32))
  with pytest.raises(ValueError, match='instruction 0 has 0 tokens'):
    s2s.Seq2SeqAgent(CFG).reset({}, [[]])
  with pytest.raises(ValueError, match='token ids outside 0..511'):
    s2s.Seq2SeqAgent(CFG).reset({}, [[600]])


# ---- training and evaluation on a stored dataset ------------------------------------------

SETS = ['sim.max_steps=60', 'train.warmup_steps=1', 'train.total_steps=4', 'train.eval_every=4',
        'train.save_every=2', 'train.batch_size=2', 'train.lr=3e-3', 'run.eval_episodes=2', 'run.log_every=1']


def _navid_run(path):
  """A NaVid-style run directory: tokenizer.json and data/ with one oracle shard of 4
  trajectories (random frames, turn-then-forward primitives ending in STOP) and a DAgger
  shard that seq2seq training must leave out."""
  tok = helpers.tokenizer()
  tok.save(os.path.join(path, 'tokenizer.json'))
  ds = data.Dataset(os.path.join(path, 'data'))
  rng = np.random.default_rng(0)
  n, t = 4, 12
  lengths = np.array([12, 7, 9, 5])
  prims = np.zeros((n, t), np.int32)
  for b, ln in enumerate(lengths):
    prims[b, :ln - 1] = np.where(np.arange(ln - 1) < 2, 2 + b % 2, 1)
  texts = helpers.TEXTS[:3] + ['go forward and stop']
  traj = dict(frames=rng.integers(0, 256, (n, t, 32, 32, 3), dtype=np.uint8), primitives=prims, length=lengths,
              instruction=texts, instr_ids=[tok.encode_instruction(x, 48) for x in texts], round=0)
  ds.append_shard('oracle-0000000-0000004', traj)
  ds.append_shard('dagger1-0000004-0000005', dict({k: v[:1] for k, v in traj.items() if k not in ('instruction', 'instr_ids', 'round')},
                                                 instruction=texts[:1], instr_ids=traj['instr_ids'][:1], round=1))
  return ds


@pytest.fixture(scope='module')
def trained(tmp_path_factory):
  src = tmp_path_factory.mktemp('navid_run')
  ds = _navid_run(src)
  a, b = tmp_path_factory.mktemp('s2s_a'), tmp_path_factory.mktemp('s2s_b')
  logs = []
  job = lambda d, steps, *more: train_seq2seq.parse(['--run-dir', str(d), '--data-from', str(src), '--set', *SETS,
                                                      f'train.total_steps={steps}', f'train.eval_every={steps}', *more])
  res_a2 = train_seq2seq.run(job(a, 4, 'run.time_limit_s=1e-6'), logs.append)  # stops after step 1
  res_a = train_seq2seq.run(job(a, 4), logs.append)
  res_b = train_seq2seq.run(job(b, 4), logs.append)
  return src, ds, a, b, res_a2, res_a, res_b, logs, job(b, 4)


def test_training_uses_oracle_data_and_resumes(trained):
  src, ds, a, b, res_a2, res_a, res_b, logs, job = trained
  idx, longest = train_seq2seq.oracle_indices(ds)
  np.testing.assert_array_equal(idx, [0, 1, 2, 3])
  assert longest == 12
  meta = json.load(open(os.path.join(b, s2s.RUN_FILE)))
  assert meta['trajectories'] == 4 and meta['kind'] == 'seq2seq-rgb'
  # 36 steps, inflections: the first step, the turn -> forward change, forward -> STOP (3 each).
  assert meta['inflection_coef'] == pytest.approx(33 / 12)
  assert res_a2 == dict(stopped_at_step=1, total_steps=4)
  assert any('time limit: stopped' in s and 'at step 1 of 4' in s for s in logs)
  assert any('resumed from step 1' in s for s in logs)
  assert train_state.all_steps(a)[-1] == 4 and train_state.all_steps(b)[-1] == 4
  tmpl = s2s.abstract_train_state(job.seq2seq, job.train)
  (sa, ea), (sb, eb) = train_state.restore_latest(a, tmpl), train_state.restore_latest(b, tmpl)
  assert ea == eb == {'data_position': {'epoch': 1, 'offset': 4}}   # 4 trajectories, 2 a batch
  for x, y in zip(jax.tree.leaves(sa.params), jax.tree.leaves(sb.params)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)
  losses = [json.loads(l)['loss'] for l in open(os.path.join(b, 'log.jsonl')) if '"loss"' in l]
  assert len(losses) == 4 and losses[-1] < losses[0], losses
  assert res_a == pytest.approx(res_b)


def test_evaluated_by_the_evaluator(trained, tmp_path, capsys):
  """The checkpoint through load_seq2seq and the evaluator's rollout: on training's
  evaluation episodes the numbers equal training's own evaluation (one rollout path)."""
  src, ds, a, b, res_a2, res_a, res_b, logs, job = trained
  policy, scfg = run_dirs.load_seq2seq(b, 'best', max_steps=60)
  assert policy.kind == 'seq2seq' and policy.source['step'] == 4 and scfg.image_size == 32
  res = evaluation.run_evaluation(policy, scfg, str(tmp_path), ['val_unseen'], episodes=2, videos=0, batch_size=2,
                                  log=lambda s: None)
  a1 = res['splits']['val_unseen']['radius']['1.0']
  assert a1['success'] == pytest.approx(res_b['sr']) and a1['spl'] == pytest.approx(res_b['spl'])
  assert a1['tl'] == pytest.approx(res_b['tl'], rel=1e-6)
  recs = [json.loads(l) for l in open(tmp_path / 'episodes.jsonl')]
  assert all(r['primitives'][-1] == 0 and r['queries'] == r['steps'] for r in recs)
  # Errors: a NaVid run dir or a missing one, named; the CLI needs --run-dir for this baseline.
  with pytest.raises(FileNotFoundError, match='not a seq2seq-rgb run directory'):
    run_dirs.load_seq2seq(src)
  with pytest.raises(ValueError, match='is a seq2seq-rgb run directory'):
    run_dirs.load_agent(b)
  assert evaluate.main(['--baseline', 'seq2seq-rgb', '--episodes', '1']) == 2
  assert 'needs --run-dir' in capsys.readouterr().err
  assert evaluate.main(['--baseline', 'forward', '--run-dir', str(b)]) == 2
  other = tmp_path / 'other'   # checkpoints but no seq2seq.json: another model's run
  shutil.copytree(b, other)
  os.remove(other / s2s.RUN_FILE)
  with pytest.raises(ValueError, match='holds checkpoints of another model'):
    train_seq2seq.run(train_seq2seq.parse(['--run-dir', str(other), '--data-from', str(src)]))
