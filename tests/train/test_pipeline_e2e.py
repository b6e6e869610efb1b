"""End to end on the tiny preset: collection, training, checkpoint, resume, evaluation, DAgger."""
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import batches, dagger_loop, pipeline, training
from experiments import fork as fork_entry
from navid_jax import actions, data, model, sequence, tblog, train_state
from sim import instructions

# The runs train the frame head too (model.frame_aux_weight, as the recipes of RESULTS.md do):
# one compiled train step serves test_frame_aux_weight_labels_the_query_frames_and_trains.
OVR = dict(sim=dict(max_steps=40), model=dict(frame_aux_weight=0.5),
           # constant lr after its 1 warm-up step: test_loss_falls_on_collected_data reuses this
           # config's compiled train step (no compile of its own) for 12 steps
           train=dict(total_steps=4, warmup_steps=1, end_lr_frac=1.0, eval_every=4, save_every=2, batch_size=2,
                      lr=2e-3),
           run=dict(train_episodes=2, collect_batch=2, eval_episodes=2, log_every=1, pack_len=1536,
                    reasoning_ratio=0.0, qa_ratio=0.0))


def _job(path, run=None, **train):
  ovr = dict(OVR, train=dict(OVR['train'], **train), run=dict(OVR['run'], **(run or {})))
  return training.make_job('tiny', str(path), **ovr)


def _losses(run_dir):
  with open(os.path.join(run_dir, 'log.jsonl')) as f:
    return {r['step']: r['loss'] for r in map(json.loads, f) if 'loss' in r}


def _copy_run_inputs(src, dst):
  """The runs' oracle data and tokenizer, so a new run directory trains without collecting."""
  import shutil
  os.makedirs(dst, exist_ok=True)
  shutil.copytree(os.path.join(src, 'data'), os.path.join(dst, 'data'))
  shutil.copy(os.path.join(src, 'tokenizer.json'), os.path.join(dst, 'tokenizer.json'))


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
  """Run A: stopped by its time limit after its first step, then resumed to 4 (same
  directory). Run B: 4 steps straight."""
  a, b = tmp_path_factory.mktemp('run_a'), tmp_path_factory.mktemp('run_b')
  logs = []
  stopped = training.run(_job(a, run=dict(time_limit_s=1e-6)), logs.append)
  assert stopped == dict(stopped_at_step=1, total_steps=4)
  res_a = training.run(_job(a), logs.append)
  res_b = training.run(_job(b, run=dict(agree_train_episodes=2)), logs.append)  # + agree_train
  return a, b, res_a, res_b, logs


def test_collection_training_and_evaluation(runs):
  a, b, res_a, res_b, logs = runs
  ds = data.Dataset(os.path.join(a, 'data'))
  assert ds.num_trajectories == 2 and ds.num_samples > 0
  assert any('expert SR 1.00' in s for s in logs)
  from sim.metrics import wilson_interval
  for r in (res_a, res_b):
    assert r['episodes'] == 2 and 0 <= r['sr'] <= 1 and np.isfinite(r['ne'])
    assert (r['sr_lo'], r['sr_hi']) == wilson_interval(round(2 * r['sr']), 2) and r['sr_lo'] <= r['sr'] <= r['sr_hi']
  assert train_state.all_steps(a)[-1] == 4
  assert any('time limit: stopped' in s and 'at step 1 of 4' in s for s in logs)
  assert any('resumed from step 1' in s for s in logs)
  # TensorBoard events beside log.jsonl (one file per run: A ran twice), same numbers.
  sc = tblog.read_scalars(str(b))
  assert [s for s, _ in sc['train/loss']] == [1, 2, 3, 4]
  np.testing.assert_allclose([v for _, v in sc['train/loss']], [_losses(b)[k] for k in (1, 2, 3, 4)], rtol=1e-6)
  assert {'train/answer_acc', 'train/lr', 'train/tok_per_s', 'train/host_ms', 'train/wait_ms', 'eval/sr', 'eval/spl',
          'eval/ne', 'eval/os'} <= set(sc)
  # the host's share of each step (the next batch's build: steps 1-3 build one, step 4 none) and the wait on the device
  host = [v for _, v in sc['train/host_ms']]
  assert min(host[:3]) > 0.1 > host[3] and all(v >= 0 for _, v in sc['train/wait_ms'])
  assert sc['eval/sr'] == [(4, pytest.approx(res_b['sr']))]
  # agreement along the expert's path (a second rollout, the expert driving)
  for r in (res_a, res_b):
    assert r['agree_queries'] > 0 and 0 <= r['agree'] <= 1 and 0 < r['agree_prior'] <= 1
  assert sc['eval/agree'] == [(4, pytest.approx(res_b['agree']))]
  # and along the expert's path on training episodes (fit, apart from generalisation)
  assert res_b['agree_train_queries'] > 0 and 0 <= res_b['agree_train'] <= 1 and 0 < res_b['agree_train_prior'] <= 1
  assert 'agree_train' not in res_a and sc['eval/agree_train'] == [(4, pytest.approx(res_b['agree_train']))]
  assert len([f for f in os.listdir(a) if f.startswith('events.out.tfevents.')]) == 2


def test_resume_continues_like_an_uninterrupted_run(runs):
  a, b, *_ = runs
  la, lb = _losses(a), _losses(b)
  for step in (2, 3, 4):  # after the resume: same next losses
    np.testing.assert_allclose(la[step], lb[step], rtol=1e-5)
  tmpl = train_state.abstract_train_state(*[_job(a).model, _job(a).train])
  sa, _ = train_state.restore_latest(a, tmpl)
  sb, _ = train_state.restore_latest(b, tmpl)
  for x, y in zip(jax.tree_util.tree_leaves(sa.params), jax.tree_util.tree_leaves(sb.params)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)


def test_loss_falls_on_collected_data(runs):
  a, *_ = runs
  job = _job(a)
  tok = train_state.load_tokenizer(a)
  from navid_jax import sequence
  tp = sequence.Template.build(tok, job.model)
  ds = data.Dataset(os.path.join(a, 'data'))
  # frames padded as the runs pad them (frame_pad): the runs' compiled step serves this batch
  batch, _ = batches.build_batch(job, tok, tp, ds, [0, 1], 0, batches.frame_pad(job, ds))
  state = train_state.init_train_state(jax.random.key(0), job.model, job.train)
  step = train_state.jit_train_step(job.model, job.train)   # the runs' step: compiled already
  losses = []
  for _ in range(12):
    state, m = step(state, batch)
    losses.append(float(m['loss']))
  assert losses[-1] < 0.7 * losses[0], losses
  # On a real collected trajectory, the packed loss (one sequence, every branch) equals the
  # mean of the per-sample losses (one sequence per branch), with the trained parameters.
  traj = ds.trajectory(0)
  ins, br = batches.traj_branches(job, tok, tp, traj, np.random.default_rng(0), step=0)
  assert len(br) >= 2, br
  loss = jax.jit(lambda p, b: model.loss_fn(p, job.model, b)[0])
  def one(branches):
    b, _ = batches.rows_batch(job, tp, [(traj, ins, branches)], batch.frames.shape[1])
    return float(loss(state.params, b))
  packed = one(br)
  per_sample = [one([b]) for b in br]
  np.testing.assert_allclose(packed, np.mean(per_sample), rtol=2e-5)
  assert np.std(per_sample) > 1e-4   # the branches differ: the mean is not trivially equal
  # model.loss_targets below a row's target count: the batch builder refuses it, naming both
  tight = dataclasses.replace(job, model=dataclasses.replace(job.model, loss_targets=1))
  with pytest.raises(ValueError, match=r'model.loss_targets=1: a packed row has \d+ target tokens'):
    batches.rows_batch(tight, tp, [(traj, ins, br)], batch.frames.shape[1])


def test_prev_action_batches_carry_the_executed_primitives(runs):
  """model.prev_action: each batch row carries, per frame, the primitive executed before it
  (-1 at frame 0 and on padding), and the loss reads it."""
  from navid_jax import sequence
  a, *_ = runs
  job = training.make_job('tiny', str(a), **dict(OVR, model=dict(OVR['model'], prev_action=True)))
  tok = train_state.load_tokenizer(a)
  ds = data.Dataset(os.path.join(a, 'data'))
  batch, _ = batches.build_batch(job, tok, sequence.Template.build(tok, job.model), ds, [0, 1], 0, 16)
  plain, _ = batches.build_batch(_job(a), tok, sequence.Template.build(tok, job.model), ds, [0, 1], 0, 16)
  assert plain.prev is None and batch.prev.shape == (2, 16)
  for r in range(2):
    t = ds.trajectory(r)
    n = min(len(t['frames']), 16)
    assert batch.prev[r, 0] == -1 and (batch.prev[r, n:] == -1).all()
    np.testing.assert_array_equal(batch.prev[r, 1:n], t['primitives'][:n - 1])
  # the runs' trained parameters plus a drawn prev-action table (an init of its own would
  # compile the whole model's initialisers again)
  st, _ = train_state.restore_latest(a, train_state.abstract_train_state(_job(a).model, _job(a).train))
  table = np.random.default_rng(0).normal(0, 0.02, (model.PREV_ROWS, job.model.llm.width)).astype(np.float32)
  params = dict(st.params, prev_action={'embedding': table})
  want = jax.eval_shape(lambda k: model.init_params(k, job.model), jax.random.key(0))   # traced, not compiled
  assert jax.tree.map(np.shape, params) == jax.tree.map(lambda x: x.shape, want)
  loss = jax.jit(lambda p, b: model.loss_fn(p, job.model, b)[0])
  with_prev = float(loss(params, jax.tree.map(jnp.asarray, batch)))
  without = float(loss(params, jax.tree.map(jnp.asarray, batch._replace(prev=np.full_like(batch.prev, -1)))))
  assert np.isfinite(with_prev) and abs(with_prev - without) > 1e-5
  # run.prev_dropout: a share of the frames blanked, the rest unchanged, the same at the same step
  drop = training.make_job('tiny', str(a), **dict(OVR, model=dict(OVR['model'], prev_action=True),
                                                  run=dict(OVR['run'], prev_dropout=0.5)))
  tp = sequence.Template.build(tok, drop.model)
  got = [batches.build_batch(drop, tok, tp, ds, [0, 1], 0, 16)[0].prev for _ in range(2)]
  np.testing.assert_array_equal(got[0], got[1])
  kept = got[0] != -1
  np.testing.assert_array_equal(got[0][kept], batch.prev[kept])
  live = batch.prev != -1
  assert 0 < (live & ~kept).sum() < live.sum()   # some blanked, not all
  with pytest.raises(ValueError, match='prev_dropout=1'):
    training.RunConfig(prev_dropout=1)


def test_training_evaluation_equals_the_evaluator(runs):
  """Training evaluates with the DAgger collector's rollout (beta 0: one compile with the
  agreement rollout, beta 1); its metrics are the evaluator's (`experiments.evaluation`,
  forced stop at the cap included) on the same worlds and checkpoint."""
  from experiments import evaluation
  from navid_jax import agent as agent_lib
  _, b, _, res_b, _ = runs
  job = _job(b)
  tok = train_state.load_tokenizer(b)
  tmpl = train_state.abstract_train_state(job.model, job.train)
  state, _ = train_state.restore_latest(b, tmpl)
  w = pipeline.worlds(job.run.eval_split, list(range(job.run.eval_episodes)), job.sim, job.run.seed)
  ag = training.agent_for(job.model, tok, agent_lib.AgentConfig(max_steps=job.sim.max_steps))
  key = jax.random.key(4)
  out, _, _ = evaluation.rollout(evaluation.Policy('navid', 'agent', ag, state.params), w, job.sim, key,
                                 jax.random.split(key, len(w.texts)))
  per = out['metrics'][evaluation.rkey(job.sim.success_radius)]
  want = dict(sr='success', spl='spl', ne='ne', os='oracle_success', tl='tl', ndtw='ndtw')
  for k, m in want.items():
    np.testing.assert_allclose(res_b[k], np.mean(np.asarray(per[m], np.float64)), rtol=1e-5, atol=1e-6, err_msg=k)
  assert res_b['steps'] == np.mean(out['steps'])
  roll = pipeline.rollout_agent(ag, state.params, w, job.sim, key, keep_frames=False)   # compiled already
  np.testing.assert_array_equal(roll['steps'], out['steps'])
  np.testing.assert_array_equal(roll['primitives'], out['primitives'])


def test_evaluate_a_trained_run_directory(runs, tmp_path):
  """`experiments.evaluate` of run B's best checkpoint, end to end (candidate scoring), with
  the compiled rollout of training's own evaluation (`run_dirs.load_agent` gives training's
  Agent for the same config). Greedy decoding's host callback is covered by the share
  arithmetic of tests/train/test_evaluate.py."""
  from experiments import evaluation, run_dirs
  _, b, _, res_b, _ = runs
  job = _job(b)
  policy, scfg = run_dirs.load_agent(b, 'best', max_steps=job.sim.max_steps)
  assert scfg == job.sim and policy.agent is training.job_agent(job, train_state.load_tokenizer(b))
  res = evaluation.run_evaluation(policy, scfg, str(tmp_path), [job.run.eval_split], episodes=2, videos=0,
                                  log=lambda s: None)
  recs = [json.loads(l) for l in open(tmp_path / 'episodes.jsonl')]
  assert all(r['queries'] >= 1 and len(r['actions']) == r['queries'] for r in recs)
  assert all(r['primitives'][-1] == actions.STOP and len(r['primitives']) == r['steps'] for r in recs)
  summ = res['splits'][job.run.eval_split]
  assert summ['valid_action_share'] == 1.0 and summ['one_pass_share'] == 1.0  # candidate scoring
  assert summ['radius']['1.0']['success'] == pytest.approx(res_b['sr'])  # the training evaluation's episodes
  assert res['source']['step'] == 4 and res['kind'] == 'agent' and (tmp_path / 'report.html').exists()
  # the ablation: each episode reads the next one's instruction (the same compiled rollout)
  other = evaluation.with_instruction(policy, 'other')
  res = evaluation.run_evaluation(other, scfg, str(tmp_path / 'other'), [job.run.eval_split], episodes=2,
                                  videos=0, log=lambda s: None)
  recs2 = [json.loads(l) for l in open(tmp_path / 'other' / 'episodes.jsonl')]
  assert [r['instruction'] for r in recs2] == [r['instruction'] for r in recs]
  assert recs[0]['instruction'] != recs[1]['instruction']
  assert [r['instruction_read'] for r in recs2] == [recs[1]['instruction'], recs[0]['instruction']]
  assert res['source']['instruction'] == 'other' and res['policy'] == 'navid@4-instr-other'


def test_dagger_round_adds_expert_labelled_samples(runs):
  a, *_ = runs
  job = _job(a)
  dc = dagger_loop.DaggerConfig(rounds=1, episodes_per_round=2, steps_per_round=1)
  recs = dagger_loop.run(job, dc, log=lambda s: None)
  assert recs[0]['round'] == 1 and recs[0]['samples_added'] > 0 and recs[0]['train_steps'] == 5
  assert recs[0]['sr_lo'] <= recs[0]['sr'] <= recs[0]['sr_hi']
  assert f"| {recs[0]['sr']:.3f} [{recs[0]['sr_lo']:.3f}, {recs[0]['sr_hi']:.3f}] |" in open(os.path.join(a, 'dagger.md')).read()
  sc = tblog.read_scalars(str(a))
  assert sc['dagger/sr'] == [(5, pytest.approx(recs[0]['sr']))] and sc['dagger/samples_added'][0][1] > 0
  ds = data.Dataset(os.path.join(a, 'data'))
  sh = [s for s in ds.shards if s['id'].startswith('dagger1-')]
  assert sh and sh[0]['rounds'] == [1]
  first = ds.num_trajectories - 2
  trajs = [ds.trajectory(first + i) for i in range(2)]
  w = pipeline.worlds('train', [job.run.train_episodes, job.run.train_episodes + 1], job.sim, job.run.seed)
  prims = np.zeros((2, job.sim.max_steps), np.int32)
  for i, t in enumerate(trajs):
    prims[i, :t['length']] = t['primitives'][:t['length']]
  labels = pipeline.expert_labels(w, prims, job.sim, job.model)
  for i, t in enumerate(trajs):
    q = np.nonzero(t['query'])[0]
    np.testing.assert_array_equal(t['action'][q], labels[i, q])
    # the expert's leg along the agent's path: from 0, never back (the progress pack's input)
    assert t['leg'][0] == 0 and (np.diff(t['leg']) >= 0).all()
    assert t['leg'].max() < len(t['clauses'].split('\n'))
  # Restarted, the finished round is skipped: nothing duplicated.
  n = ds.num_samples
  dagger_loop.run(job, dc, log=lambda s: None)
  ds.refresh()
  assert ds.num_samples == n


def test_fork_at_an_earlier_checkpoint_continues_as_the_run_did(tmp_path, runs, capsys):
  _, b, *_ = runs
  assert train_state.all_steps(b) == [2, 4]
  rec = fork_entry.fork(b, tmp_path / 'fork', step=2)
  f = str(tmp_path / 'fork')
  assert rec['step'] == 2 and train_state.all_steps(f) == [2] and json.load(open(os.path.join(f, 'fork.json')))['step'] == 2
  assert sorted(_losses(f)) == [1, 2]  # the log up to the fork's step
  assert data.Dataset(os.path.join(f, 'data')).num_trajectories == data.Dataset(os.path.join(b, 'data')).num_trajectories
  tmpl = train_state.abstract_train_state(_job(b).model, _job(b).train)
  (sf, _), (sb, _) = train_state.restore(f, 2, tmpl), train_state.restore(b, 2, tmpl)
  for x, y in zip(jax.tree_util.tree_leaves(sf), jax.tree_util.tree_leaves(sb)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  # trained on from step 2, the fork takes run B's steps 3 and 4 again; B is untouched
  training.run(_job(f, run=dict(agree_train_episodes=2)), log=lambda s: None)
  np.testing.assert_allclose([_losses(f)[k] for k in (3, 4)], [_losses(b)[k] for k in (3, 4)], rtol=1e-5)
  assert train_state.all_steps(b) == [2, 4]
  # bad requests, named; nothing is written
  with pytest.raises(FileNotFoundError, match=r'no committed checkpoint at step 3 .*have steps \[2, 4\]'):
    fork_entry.fork(b, tmp_path / 'x', step=3)
  with pytest.raises(ValueError, match="checkpoint 'first' invalid"):
    fork_entry.fork(b, tmp_path / 'x', step='first')
  with pytest.raises(FileExistsError, match='fork'):
    fork_entry.fork(b, f, step=2)
  (tmp_path / 'untrained').mkdir()
  with pytest.raises(FileNotFoundError, match='no committed checkpoint'):
    fork_entry.fork(tmp_path / 'untrained', tmp_path / 'x')
  assert not os.path.exists(tmp_path / 'x') and not [n for n in os.listdir(tmp_path) if '.fork-' in n]
  # the CLI: the message and exit status 2
  assert fork_entry.main(['--from', str(b), '--to', str(tmp_path / 'x'), '--step', '3']) == 2
  assert 'have steps [2, 4]' in capsys.readouterr().err


def test_fork_before_a_dagger_round_leaves_its_data_out(tmp_path, runs):
  a, *_ = runs
  dc = dagger_loop.DaggerConfig(rounds=1, episodes_per_round=2, steps_per_round=1)
  dagger_loop.run(_job(a), dc, log=lambda s: None)  # round 1 (trained to step 5), or skipped if done
  assert train_state.all_steps(a)[-2:] == [4, 5]
  full = data.Dataset(os.path.join(a, 'data'))
  for step, rounds in ((4, []), (5, [1])):
    rec = fork_entry.fork(a, tmp_path / f'f{step}', step=step)
    ds = data.Dataset(os.path.join(tmp_path, f'f{step}', 'data'))
    assert rec['dagger_rounds'] == rounds
    assert [s['id'] for s in ds.shards] == [s['id'] for s in full.shards if set(s['rounds']) <= {0, *rounds}]
    assert [r['round'] for r in dagger_loop.load_progress(str(tmp_path / f'f{step}'))] == rounds
  assert any(s['id'].startswith('dagger1-') for s in full.shards)


def test_non_finite_loss_stops_with_the_step(tmp_path, runs, monkeypatch):
  a, *_ = runs
  job = _job(tmp_path)  # the runs' config: their compiled step, started from NaN parameters
  _copy_run_inputs(a, tmp_path)
  real = train_state.init_train_state
  def nan_init(*args):
    st = real(*args)
    return st._replace(params=jax.tree.map(lambda x: x * jnp.nan, st.params))
  monkeypatch.setattr(train_state, 'init_train_state', nan_init)
  with pytest.raises(FloatingPointError, match='step 0'):
    training.run(job, log=lambda s: None)
  assert train_state.all_steps(tmp_path) == []


def test_failed_evaluation_keeps_the_trained_steps(tmp_path, runs, monkeypatch):
  """An evaluation that raises (or is interrupted) at the last step leaves that step saved;
  the same command then resumes there and evaluates."""
  a, *_ = runs
  _copy_run_inputs(a, tmp_path)
  job = _job(tmp_path)  # the runs' config: eval at step 4, checkpoints every 2 steps

  def boom(*args, **kw):
    raise RuntimeError('evaluation died')
  monkeypatch.setattr(training, 'evaluate', boom)
  with pytest.raises(RuntimeError, match='evaluation died'):
    training.run(job, log=lambda s: None)
  assert train_state.all_steps(tmp_path) == [2, 4]
  monkeypatch.undo()
  logs = []
  res = training.run(job, logs.append)
  assert any('resumed from step 4' in s for s in logs) and 0 <= res['sr'] <= 1


def test_an_agent_the_config_refuses_fails_before_collecting(tmp_path):
  """The step cap needs more positions than llm.max_len: the run says so before it collects."""
  job = training.make_job('tiny', str(tmp_path), **dict(OVR, model=dict(OVR['model'], llm=dict(max_len=256))))
  with pytest.raises(ValueError, match=r'max_steps=40 needs positions up to \d+, beyond llm.max_len=256'):
    training.run(job, log=lambda s: None)
  assert not os.path.exists(os.path.join(tmp_path, 'data'))


def test_cotrain_start_holds_back_reasoning_packs(runs):
  from navid_jax import actions, sequence
  from navid_jax.tokenizer import Tokenizer
  a = runs[0]
  job = training.make_job('tiny', str(a), **dict(OVR, run=dict(OVR['run'], reasoning_ratio=1.0, cotrain_start=10)))
  tok = Tokenizer.load(os.path.join(a, 'tokenizer.json'))
  tp, ds = sequence.Template.build(tok, job.model), data.Dataset(os.path.join(a, 'data'))

  def answers(step):
    b, _ = batches.build_batch(job, tok, tp, ds, [0, 1], step)
    tgt, br = np.asarray(b.meta.target), np.asarray(b.meta.branch)
    return [[tok.decode([int(x) for x in tgt[r][(tgt[r] >= 0) & (br[r] == k)]]) for k in np.unique(br[r][tgt[r] >= 0])]
            for r in range(tgt.shape[0])]

  early, late = answers(5), answers(10)
  assert all(actions.parse_index(x, job.model.actions) >= 0 for row in early for x in row)
  traj = [ds.trajectory(i)['instruction'] for i in (0, 1)]
  assert late == [[t] for t in traj]  # every pack instruction reasoning from step 10
  with pytest.raises(ValueError, match='cotrain_start'):
    training.RunConfig(cotrain_start=-1)


def test_progress_packs_answer_with_the_clause_of_the_current_leg(runs):
  """Collection stores the expert's route leg per step (from 0, never back, the last one
  the goal's at the STOP) and the instruction cut by leg; a progress pack asks at query
  steps which part is being carried out and answers with that leg's clause."""
  from navid_jax import sequence
  from navid_jax.tokenizer import Tokenizer
  a = runs[0]
  job = training.make_job('tiny', str(a), **dict(OVR, run=dict(OVR['run'], progress_ratio=1.0)))
  tok = Tokenizer.load(os.path.join(a, 'tokenizer.json'))
  tp, ds = sequence.Template.build(tok, job.model), data.Dataset(os.path.join(a, 'data'))
  w = pipeline.worlds('train', [0, 1], job.sim, job.run.seed, qa=True)
  for i in (0, 1):
    tr = ds.trajectory(i)
    clauses, leg = tr['clauses'].split('\n'), tr['leg']
    assert clauses == list(w.clauses[i]) and ' '.join(clauses) == tr['instruction']
    assert leg[0] == 0 and (np.diff(leg) >= 0).all() and leg[-1] == len(clauses) - 1
  b, _ = batches.build_batch(job, tok, tp, ds, [0, 1], 0)
  tgt, br, ids = np.asarray(b.meta.target), np.asarray(b.meta.branch), np.asarray(b.meta.ids)
  head = tok.encode(' ' + sequence.PROGRESS_PROMPT.split('{instruction}')[0])
  for r in (0, 1):
    tr = ds.trajectory(r)
    clauses, qs = tr['clauses'].split('\n'), np.nonzero(tr['query'])[0]
    got = [tok.decode([int(x) for x in tgt[r][(tgt[r] >= 0) & (br[r] == k)]]) for k in np.unique(br[r][tgt[r] >= 0])]
    assert 1 <= len(got) <= job.run.max_branches and all(g in clauses for g in got)
    want = sorted({clauses[int(tr['leg'][t])] for t in qs})
    assert set(got) <= set(want)
    row = list(ids[r])
    assert any(row[j:j + len(head)] == head for j in range(len(row)))   # the prompt is in the row
  with pytest.raises(ValueError, match='progress_ratio'):
    training.RunConfig(progress_ratio=0.95)          # with the default 0.1 + 0.1: over 1
  with pytest.raises(ValueError, match='progress_ratio=-0.1'):
    training.RunConfig(progress_ratio=-0.1)


def test_progress_eval_scores_each_clause_as_its_own_pack_would(runs):
  """`experiments.progress_eval`: a clause's score in a pack of many branches equals its
  score alone (summed answer log-probability); the pick is the best-scored clause; the
  time-only ceiling and chance are what their definitions give. The runs' model has a frame
  head, whose labels the expert's rollout here does not give: the scoring rows carry none
  (`rows_batch(..., frame_labels=False)`)."""
  from experiments import progress_eval, run_dirs
  from navid_jax import sequence
  a = runs[0]
  policy, scfg = run_dirs.load_agent(str(a), 'latest', max_steps=OVR['sim']['max_steps'])
  job = _job(a)
  w = pipeline.worlds('val_unseen', [0, 1], job.sim, job.run.seed, qa=True)
  res = progress_eval.evaluate(policy, job, w, rows_per_call=2, max_branches=8)
  d = pipeline.collect_oracle(w, job.sim)
  n_q = int(actions.merge_array(d['primitives'], d['valid'], job.model.actions)[1].sum())
  assert res['queries'] == n_q and res['episodes'] == 2
  assert 0 <= res['progress_acc'] <= 1 and 0 < res['chance'] <= 1 and 0 < res['time_only'] <= 1
  assert sum(v['queries'] for v in res['by_leg'].values()) == n_q
  # one (step, clause) branch alone, against the batched scores of the same pack rows
  tok, cfg = policy.agent.tok, policy.agent.cfg
  tp = sequence.Template.build(tok, cfg)
  fields = training.leg_fields(w, d)
  n = int(d['lengths'][0])
  _, query = actions.merge_array(d['primitives'][:1], d['valid'][:1], cfg.actions)
  traj = dict(frames=d['frames'][0, :n], primitives=d['primitives'][0, :n], query=query[0, :n],
              leg=fields['leg'][0, :n], clauses=fields['clauses'][0])
  ins = tok.encode_instruction(w.texts[0], cfg.max_instruction_len)
  branches, keys = progress_eval.candidate_branches(tok, tp, traj, ins)
  jb = dataclasses.replace(job, model=cfg, run=dataclasses.replace(job.run, max_branches=8))
  fn = progress_eval._score_fn(cfg)
  many, _ = batches.rows_batch(jb, tp, [(traj, ins, branches[:4])] * 2, frame_labels=False)
  alone, _ = batches.rows_batch(jb, tp, [(traj, ins, branches[2:3])] * 2, frame_labels=False)
  assert many.frame_kind is None and cfg.frame_aux_weight > 0
  (s_many, n_many), (s_alone, n_alone) = (tuple(np.asarray(x) for x in fn(policy.params, r, 8)) for r in (many, alone))
  np.testing.assert_allclose(s_many[0, 2], s_alone[0, 0], rtol=1e-4, atol=1e-4)
  assert s_many[0, 4:].max() == 0 and (s_many[0, :4] < 0).all()
  # the count behind the mean-per-token pick: each branch's answer tokens, nothing for empty slots
  assert n_many[0, :4].tolist() == [len(br[2]) for br in branches[:4]] and n_many[0, 4:].max() == 0
  assert n_alone[0, 0] == len(branches[2][2])
  assert 0 <= res['progress_acc_mean'] <= 1 and all('acc_mean' in v for v in res['by_leg'].values())
  assert progress_eval.time_only_ceiling(np.array([1, 1, 1, 2]), np.array([0, 0, 1, 1])) == 0.75
  with pytest.raises(ValueError, match="'own' or 'other'"):
    progress_eval.evaluate(policy, job, w, instruction='none')
  with pytest.raises(SystemExit):
    progress_eval.main(['--run-dir', str(a), '--split', 'objectnav'])


def test_decision_weight_scales_the_choice_tokens_only(runs):
  from navid_jax import sequence
  from navid_jax.tokenizer import Tokenizer
  a = runs[0]
  tok = Tokenizer.load(os.path.join(a, 'tokenizer.json'))
  ds = data.Dataset(os.path.join(a, 'data'))

  def batch(wd):
    job = training.make_job('tiny', str(a), **dict(OVR, run=dict(OVR['run'], decision_weight=wd)))
    tp = sequence.Template.build(tok, job.model)
    return batches.build_batch(job, tok, tp, ds, [0, 1], 3)[0].meta, job

  plain, job = batch(1.0)
  heavy, _ = batch(4.0)
  np.testing.assert_array_equal(plain.target, heavy.target)  # same samples, same targets
  choice_words = {' stop', ' move', ' turn', ' left', ' right'} | {f' {k * 25}' for k in (1, 2, 3)} | {
      f' {k * 15}' for k in (1, 2, 3)}
  for r in range(2):
    for k in np.unique(heavy.branch[r][heavy.target[r] >= 0]):
      sel = (heavy.branch[r] == k) & (heavy.target[r] >= 0)
      w = heavy.loss_w[r][sel]
      np.testing.assert_allclose(w.sum(), 1.0, rtol=1e-6)
      np.testing.assert_allclose(plain.loss_w[r][sel], 1.0 / sel.sum(), rtol=1e-6)
      is_choice = np.array([tok.decode([int(x)]) in choice_words for x in heavy.target[r][sel]])
      assert 1 <= is_choice.sum() <= 3
      np.testing.assert_allclose(w[is_choice], 4.0 * w[~is_choice][0], rtol=1e-6)
      np.testing.assert_allclose(w[~is_choice], w[~is_choice][0], rtol=1e-6)
  with pytest.raises(ValueError, match='decision_weight'):
    training.RunConfig(decision_weight=0.0)


def test_kind_table_of_a_trained_run(runs, tmp_path, capsys):
  """`python -m experiments.kind_table` on run B: both rollouts' tables, their rows adding up
  to the summary's queries and their diagonals to its agree_kind; a missing run is named."""
  from experiments import kind_table
  _, b, _, _, _ = runs
  out = tmp_path / 'kinds.json'
  # the runs' step cap: training's evaluation's compiled rollout serves both tables
  cap = str(OVR['sim']['max_steps'])
  assert kind_table.main(['--run-dir', str(b), '--checkpoint', '4', '--episodes', '2', '--max-steps', cap,
                          '--out', str(out)]) == 0
  res = json.loads(out.read_text())
  assert res['source']['step'] == 4 and 'the expert driving' in capsys.readouterr().out
  assert res['max_steps'] == OVR['sim']['max_steps']
  for who in ('expert', 'agent'):
    table, summ = res[who]['table'], res[who]['summary']
    n = sum(row['queries'] for row in table.values())
    assert n == summ['agree_queries'] > 0
    diag = sum(row[k] * row['queries'] for k, row in table.items() if row['queries'])
    assert diag / n == pytest.approx(summ['agree_kind'])
  with pytest.raises(SystemExit, match='error: .*'):
    kind_table.main(['--run-dir', str(tmp_path / 'nothing'), '--episodes', '2'])
  with pytest.raises(SystemExit):
    kind_table.main(['--run-dir', str(b), '--episodes', '0'])
  with pytest.raises(SystemExit):
    kind_table.main(['--run-dir', str(b), '--max-steps', '0'])


def test_row_loss_of_a_trained_run(runs, tmp_path, capsys):
  """`python -m experiments.row_loss` on run B: the same stored rows as they are and mirrored
  (the same answer tokens in both), finite losses, the side tokens named by the answers
  'turn left' / 'turn right'; bad arguments are named."""
  from experiments import row_loss
  _, b, _, _, _ = runs
  out = tmp_path / 'rows.json'
  assert row_loss.main(['--run-dir', str(b), '--checkpoint', '4', '--rows', '2', '--batch', '1', '--out', str(out)]) == 0
  res = json.loads(out.read_text())
  assert 'mirrored: answer tokens CE' in capsys.readouterr().out
  real, mir = res['real'], res['mirrored']
  assert real['answer_tokens'] == mir['answer_tokens'] > 0 and real['side_tokens'] == mir['side_tokens']
  assert all(res[v]['answer_tokens'] == real['answer_tokens'] for v in ('frames', 'text', 'prev'))
  assert all(np.isfinite(r['answer_ce']) and 0 <= r['answer_acc'] <= 1 for r in (real, mir))
  tok = train_state.load_tokenizer(b, 4)
  assert [tok.decode([t]).strip() for t in res['side_tokens']] == ['left', 'right']
  with pytest.raises(ValueError, match='--rows 99'):
    row_loss.main(['--run-dir', str(b), '--checkpoint', '4', '--rows', '99'])
  with pytest.raises(SystemExit):
    row_loss.main(['--run-dir', str(b), '--rows', '0'])
  with pytest.raises(SystemExit, match='error: .*'):
    row_loss.main(['--run-dir', str(tmp_path / 'nothing')])


def test_mirror_prob_mirrors_the_rows_of_a_batch(runs):
  """run.mirror_prob=1: every row of a batch is its trajectory mirrored (frames flipped, the
  answers of the swapped labels); 0 (the default) draws nothing, so earlier runs replay."""
  _, b, _, _, _ = runs
  job0, job1 = _job(b), _job(b, run=dict(mirror_prob=1.0))
  tok = train_state.load_tokenizer(b)
  tp = sequence.Template.build(tok, job0.model)
  ds = data.Dataset(os.path.join(b, 'data'), job0.model.actions)
  (b0, _), (b1, _) = (batches.build_batch(j, tok, tp, ds, [0, 1], step=3) for j in (job0, job1))
  np.testing.assert_array_equal(b1.frames, b0.frames[:, :, :, ::-1])
  for j in (0, 1):  # the Q-Former reads the mirrored instruction
    text = ds.trajectory(j)['instruction']
    ids = tok.encode_instruction(instructions.mirror_text(text), job1.model.max_instruction_len)
    assert list(np.asarray(b1.instr_ids[j])[np.asarray(b1.instr_mask[j])]) == list(ids)
  assert any(instructions.mirror_text(ds.trajectory(j)['instruction']) != ds.trajectory(j)['instruction']
             for j in (0, 1))  # the check above sees a change


def test_side_probe_reads_a_checkpoints_frame_tokens(runs):
  """side_probe --features: the checkpoint's current-frame grid tokens (the frame head's input:
  no instruction-queried token, no previous-primitive embedding), for any instruction, side by
  side or their mean."""
  from experiments import side_probe
  _, b, _, _, _ = runs
  cfg = training.make_job('tiny', str(b)).model
  fr = data.Dataset(os.path.join(b, 'data')).trajectory(0)['frames'][:5]
  feat = side_probe.checkpoint_features(str(b), 4, fr, batch=4)  # two chunks, the last padded
  from experiments import run_dirs
  pol, _ = run_dirs.load_agent(str(b), 4)
  L = pol.agent.cfg.max_instruction_len
  ids = np.tile(np.arange(L, dtype=np.int32) + 7, (5, 1))  # another instruction: no effect
  _, cur, grid = model.encode_frames(pol.params, pol.agent.cfg, fr, ids, np.ones((5, L), bool), np.full(5, 2),
                                     with_grid=True)  # another previous primitive: no effect
  skip = int(pol.agent.cfg.use_context_token)
  assert feat.shape == (5, (cur.shape[1] - skip) * cur.shape[2]) and cfg.current_grid ** 2 == cur.shape[1] - skip
  np.testing.assert_allclose(feat, np.asarray(grid, np.float32).reshape(5, -1), rtol=1e-5, atol=1e-5)
  mean = side_probe.checkpoint_features(str(b), 4, fr, batch=8, pool='mean')
  np.testing.assert_allclose(mean, np.asarray(grid, np.float32).mean(1), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match='do not fit'):
    side_probe.checkpoint_features(str(b), 4, np.zeros((2, 8, 8, 3), np.uint8))


def test_frame_aux_weight_labels_the_query_frames_and_trains(runs):
  """model.frame_aux_weight > 0 (the runs' config): each row's frame labels are the expert's
  action kind at its query frames and -1 elsewhere (mirrored rows too); at 0 there are none.
  The runs trained with it and logged the frame head's loss beside the answer loss."""
  _, b, _, _, _ = runs
  job = _job(b)
  assert job.model.frame_aux_weight == 0.5
  tok = train_state.load_tokenizer(b)
  tp = sequence.Template.build(tok, job.model)
  ds = data.Dataset(os.path.join(b, 'data'), job.model.actions)
  for jb in (job, dataclasses.replace(job, run=dataclasses.replace(job.run, mirror_prob=1.0))):
    bt, _ = batches.build_batch(jb, tok, tp, ds, [0, 1], step=3)
    for j in (0, 1):
      tr = ds.trajectory(j)
      tr = batches.mirror_trajectory(tr, job.model.actions) if jb.run.mirror_prob else tr
      want = np.full(bt.frame_kind.shape[1], -1)
      q = np.nonzero(tr['query'])[0]
      want[q] = actions.kinds_of(tr['action'][q])
      np.testing.assert_array_equal(bt.frame_kind[j], want)
  plain = dataclasses.replace(job, model=dataclasses.replace(job.model, frame_aux_weight=0.0))
  assert batches.build_batch(plain, tok, tp, ds, [0], step=3)[0].frame_kind is None
  for run_dir in runs[:2]:
    recs = [json.loads(l) for l in open(os.path.join(run_dir, 'log.jsonl')) if '"loss"' in l]
    assert {1, 2, 3, 4} <= {r['step'] for r in recs}   # run A: also the DAgger round's step 5
    assert all(np.isfinite(r['frame_loss']) and 0 <= r['frame_acc'] <= 1 and r['loss'] > r['answer_loss']
               for r in recs)
  assert [s for s, _ in tblog.read_scalars(str(b))['train/frame_loss']] == [1, 2, 3, 4]
