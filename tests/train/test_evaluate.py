"""The evaluator (`experiments/evaluation.py`, `python -m experiments.evaluate`): metrics of
a scripted policy equal `sim.metrics` on its trajectories, the expert's SR, the outputs,
determinism, clear errors for missing or corrupt run directories (the agent's own run:
tests/train/test_pipeline_e2e.py, on a trained run directory, sharing training's compile).

All on the tiny sim preset with a 60-step cap; the forward run's rollout is compiled once
(same batch size and recorded-frame count) and shared by the tests that use it."""
import importlib.util
import json
import os
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import evaluate, evaluation, run_dirs
from navid_jax import train_state as ts
from navid_jax.config import get_config
from sim import geodesic, metrics
from sim.config import FORWARD, STOP, get_sim_config

_spec = importlib.util.spec_from_file_location('helpers', pathlib.Path(__file__).parents[1] / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)

T = 60
SCFG = get_sim_config('tiny', max_steps=T)
N = 3


def _numbers(results: dict) -> dict:
  """results.json without the timing fields (the only ones allowed to differ between runs)."""
  drop = {'compile_s', 'rollout_s', 'sec_per_batched_step', 'sec_per_episode_step'}
  return {s: {k: v for k, v in summ.items() if k not in drop} for s, summ in results['splits'].items()}


@pytest.fixture(scope='module')
def forward_run(tmp_path_factory):
  out = str(tmp_path_factory.mktemp('eval_forward'))
  res = evaluation.run_evaluation(evaluation.baseline_policy('forward'), SCFG, out, ['val_seen', 'val_unseen'],
                                  episodes=N, seed=0, videos=1, log=lambda s: None)
  return out, res


def test_forward_metrics_equal_sim_metrics(forward_run):
  """The evaluator's per-episode and aggregated metrics equal sim.metrics recomputed from
  the forward policy's own trajectories (forward until the cap, forced stop at step T-1)."""
  out, results = forward_run
  policy = evaluation.baseline_policy('forward')
  res = evaluation.evaluate_split(policy, 'val_seen', N, SCFG, seed=0, videos=1)  # the fixture's compile
  (idx, w, roll, keep), = res['outs']
  assert keep == N and not roll['error'].any()
  want_prims = np.array([FORWARD] * (T - 1) + [STOP])
  np.testing.assert_array_equal(roll['primitives'], np.broadcast_to(want_prims, (N, T)))
  assert roll['stopped'].all() and (roll['track_len'] == T + 1).all()
  occ = jax.vmap(lambda s: geodesic.occupancy_grid(s, SCFG))(w.scenes)
  fields = jax.vmap(lambda o, g: geodesic.distance_field(o, g, SCFG))(occ, w.episodes.goal)
  ep = w.episodes
  f = jax.jit(jax.vmap(lambda r, *a: metrics.trajectory_metrics(*a, SCFG, success_radius=r),
                       in_axes=(None,) + (0,) * 8))   # the radius traced: one compile for both
  for r in evaluation.RADII:
    ref = jax.device_get(f(r, fields, roll['track'], roll['track_len'], roll['stopped'], ep.start[:, :2],
                           ep.waypoints, ep.n_waypoints, ep.geodesic))
    got = res['metrics'][evaluation.rkey(r)]
    for k in metrics.NAMES:
      np.testing.assert_allclose(got[k], ref[k], rtol=1e-6, atol=1e-6, err_msg=f'{k} at r={r}')
    agg = metrics.aggregate(ref)
    for k, v in results['splits']['val_seen']['radius'][evaluation.rkey(r)].items():
      assert v == pytest.approx(agg[k], rel=1e-6, abs=1e-9), (k, r)
  np.testing.assert_allclose(res['metrics']['1.0']['tl'], roll['path_length'], rtol=1e-5)
  assert results['splits']['val_seen']['valid_action_share'] == 1.0


def test_sampler_failures_left_out(forward_run):
  """An episode the sampler could not build (error) is recorded but left out of the means;
  pipeline.worlds skips invalid samples, so a real run has none."""
  out, results = forward_run
  assert all(summ['sampler_failures'] == 0 for summ in results['splits'].values())
  rec = lambda e, q, i: dict(error=e, queries=q, invalid_actions=i, steps=T, geodesic=5.0,
                            metrics={'1.0': {'success': 1.0}})
  m = dict(success=np.array([1.0, 0.0]), oracle_success=np.array([1.0, 0.0]), spl=np.array([0.5, 0.0]),
           ne=np.array([0.5, np.inf]), tl=np.array([3.0, 0.0]), ndtw=np.array([0.8, 0.1]),
           sdtw=np.array([0.8, 0.0]), valid=np.array([True, True]))
  res = dict(records=[rec(False, 4, 1), rec(True, 0, 0)], metrics={'1.0': m}, timing={})
  summ = evaluation.summarize(evaluation.Policy('a', 'agent'), res)
  assert summ['sampler_failures'] == 1 and summ['radius']['1.0']['episodes'] == 1
  assert summ['radius']['1.0']['ne'] == 0.5 and summ['radius']['1.0']['success'] == 1.0
  assert summ['valid_action_share'] == 0.75
  bins = summ['by_length']['1.0']
  assert [b['episodes'] for b in bins] == [0, 1, 0, 0, 0] and bins[1]['success'] == 1.0  # the failure left out
  res['records'][0]['one_pass_queries'] = 3  # greedy: 3 of the 4 answers were in the candidate tree
  assert evaluation.summarize(evaluation.Policy('a', 'agent'), res)['one_pass_share'] == 0.75
  assert summ['primitive_shares'] == {} and summ['repeat_share'] is None  # records without them
  res['records'][0].update(primitives=[1, 1, 2, 0], repeat_queries=3, query_repeats=1)
  summ = evaluation.summarize(evaluation.Policy('a', 'agent'), res)
  assert summ['primitive_shares'] == {'stop': 0.25, 'forward': 0.5, 'turn left': 0.25, 'turn right': 0.0}
  assert summ['repeat_share'] == pytest.approx(1 / 3)


def test_query_repeats_count_answers_that_copy_the_last_primitive():
  """At each query after the first step: did the answer's first primitive equal the one
  executed just before? Steps past the episode (valid False) are not counted."""
  out = dict(primitives=np.array([[1, 1, 1, 2, 2, 0]]), valid=np.array([[1, 1, 1, 1, 1, 0]], bool),
             queried=np.array([[1, 0, 1, 1, 1, 1]], bool))
  # queries at t = 2 (1 after 1: repeat), 3 (2 after 1), 4 (2 after 2: repeat); t = 0 and 5 left out
  assert evaluation._repeats(out, 0) == dict(repeat_queries=3, query_repeats=2)


def test_instruction_ablation_texts(capsys):
  agent = evaluation.Policy('navid@0', 'agent')
  assert evaluation.with_instruction(agent, 'own') is agent
  other = evaluation.with_instruction(agent, 'other')
  assert other.source == {'instruction': 'other'} and other.name == 'navid@0-instr-other'
  assert evaluation.read_texts(other, ['a', 'b', 'c']) == ['b', 'c', 'a']
  assert evaluation.read_texts(agent, ['a']) == ['a']
  with pytest.raises(ValueError, match="'other' needs batches of at least 2 episodes, got 1"):
    evaluation.read_texts(other, ['a'])
  for bad in ('mine', 'none'):   # no empty-instruction mode: nothing the model could read
    with pytest.raises(ValueError, match=f"instruction mode '{bad}' unknown"):
      evaluation.with_instruction(agent, bad)
  with pytest.raises(ValueError, match="not the 'forward' baseline, which reads no instruction"):
    evaluation.with_instruction(evaluation.baseline_policy('forward'), 'other')
  assert evaluate.main(['--baseline', 'forward', '--instruction', 'other', '--episodes', '2']) == 2
  assert 'reads no instruction' in capsys.readouterr().err
  assert evaluate.main(['--run-dir', 'nowhere', '--instruction', 'other', '--episodes', '1']) == 2
  assert 'needs batches of at least 2 episodes' in capsys.readouterr().err


def test_sr_by_length_bins():
  """Bins are [lo, hi) on the start -> goal geodesic; each carries its SR and Wilson interval."""
  rec = lambda g, ok, err=False: dict(error=err, geodesic=g, metrics={'1.0': {'success': float(ok)}})
  recs = [rec(3.9, 1), rec(4.0, 0), rec(5.9, 1), rec(12.0, 0), rec(12.5, 1), rec(7.0, 1, err=True)]
  bins = evaluation.by_length(recs, '1.0')
  assert [(b['lo'], b['episodes']) for b in bins] == [(0.0, 1), (4.0, 2), (6.0, 0), (8.0, 0), (10.0, 2)]
  assert bins[1]['success'] == 0.5 and bins[4]['success'] == 0.5 and bins[2]['success'] is None
  assert bins[1]['success_ci95'] == pytest.approx(list(metrics.wilson_interval(1, 2)))
  assert bins[-1]['hi'] is None and json.loads(json.dumps(bins)) == bins  # open last bin, valid JSON
  with pytest.raises(ValueError, match='increasing'):
    evaluation.by_length(recs, '1.0', edges=(0.0, 5.0, 5.0))


def test_outputs_written(forward_run):
  from PIL import Image
  out, results = forward_run
  on_disk = json.load(open(os.path.join(out, 'results.json')))
  assert on_disk['splits'].keys() == {'val_seen', 'val_unseen'} and on_disk['summaries'] == {}
  md = open(os.path.join(out, 'results.md')).read()
  for s in ('val_seen', 'val_unseen'):
    for r in ('1.0', '3.0'):
      assert f'| {s} | {r} |' in md
  assert all(c in md for c in ('TL', 'NE', 'OS', 'SR', 'SPL', 'nDTW', 'SDTW', 'SR 95% CI'))
  assert 'SR (%) by start-goal geodesic' in md and '| val_unseen | ' in md.split('by start-goal geodesic')[1]
  assert '- val_unseen: executed stop ' in md and 'forward 100.0%' not in md  # it stops at the cap
  assert on_disk['splits']['val_unseen']['repeat_share'] is None     # a baseline is never queried
  for summ in results['splits'].values():  # every episode in exactly one length bin
    assert sum(b['episodes'] for b in summ['by_length']['1.0']) == summ['radius']['1.0']['episodes']
  recs = [json.loads(l) for l in open(os.path.join(out, 'episodes.jsonl'))]
  assert len(recs) == 2 * N
  r0 = recs[0]
  assert {'split', 'index', 'instruction', 'metrics', 'path_length', 'steps'} <= r0.keys()
  assert set(r0['metrics']) == {'1.0', '3.0'} and r0['steps'] == T and len(r0['track']) == T + 1
  html = open(os.path.join(out, 'report.html')).read()
  for s in ('val_seen', 'val_unseen'):
    gif, png = f'media/{s}_00000.gif', f'media/{s}_00000_map.png'
    assert f'src="{gif}"' in html and f'src="{png}"' in html
    im = Image.open(os.path.join(out, gif))
    assert im.n_frames == T and im.size[0] >= 256
    assert Image.open(os.path.join(out, png)).size == (320, 320)
  assert not os.path.exists(os.path.join(out, 'media', 'val_seen_00001.gif'))   # videos=1


def test_deterministic(forward_run, tmp_path):
  out, results = forward_run
  again = evaluation.run_evaluation(evaluation.baseline_policy('forward'), SCFG, str(tmp_path),
                                    ['val_seen', 'val_unseen'], episodes=N, seed=0, videos=1, log=lambda s: None)
  assert _numbers(again) == _numbers(results)
  assert open(tmp_path / 'episodes.jsonl').read() == open(os.path.join(out, 'episodes.jsonl')).read()


def test_random_baseline_keys():
  """Random primitives: deterministic per (seed, episode index, step), independent of the
  batch they are drawn in; stop_prob 0 never stops, 1 always does."""
  base = jax.random.key(3)
  keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(np.arange(6))
  a = np.asarray(evaluation._random_prims(keys, 5, 0.0))
  b = np.asarray(evaluation._random_prims(keys[2:4], 5, 0.0))
  np.testing.assert_array_equal(a[2:4], b)
  draws = np.stack([np.asarray(evaluation._random_prims(keys, t, 0.0)) for t in range(40)])
  assert set(np.unique(draws)) == {1, 2, 3}
  assert (np.asarray(evaluation._random_prims(keys, 0, 1.0)) == STOP).all()
  with pytest.raises(ValueError, match="'seq2seq-rgb' is a trained policy.*--run-dir"):
    evaluation.baseline_policy('seq2seq-rgb')
  with pytest.raises(ValueError, match="'walk'"):
    evaluation.baseline_policy('walk')


def test_expert_noise():
  """--expert-noise p: each primitive replaced w.p. p by a random move (deterministic per
  episode key and step, its own stream); 0 leaves the expert alone; bad values are named."""
  base = jax.random.key(5)
  keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(np.arange(400))
  prims = jnp.zeros((400,), jnp.int32)  # all STOP: a replaced one is a move (1..3)
  np.testing.assert_array_equal(np.asarray(evaluation._noisy(prims, keys, 3, 0.0)), 0)
  assert set(np.unique(np.asarray(evaluation._noisy(prims, keys, 3, 1.0)))) == {1, 2, 3}
  got = np.asarray(evaluation._noisy(prims, keys, 3, 0.3))
  assert 0.2 < (got != 0).mean() < 0.4
  np.testing.assert_array_equal(np.asarray(evaluation._noisy(prims[:7], keys[:7], 3, 0.3)), got[:7])
  assert not np.array_equal(np.asarray(evaluation._noisy(prims, keys, 4, 0.3)), got)
  fwd = np.asarray(evaluation._noisy(prims, keys, 3, 0.3, 'forward'))
  np.testing.assert_array_equal(fwd != 0, got != 0)  # the same draws, FORWARD instead
  assert set(np.unique(fwd[fwd != 0])) == {1}
  assert evaluation.baseline_policy('expert', expert_noise=0.5, expert_noise_move='forward').name == \
      'expert-noise0.5-forward'
  with pytest.raises(ValueError, match="noise move 'left' unknown"):
    evaluation.baseline_policy('expert', expert_noise=0.5, expert_noise_move='left')
  p = evaluation.baseline_policy('expert', expert_noise=0.25)
  assert (p.name, p.kind, p.expert_noise) == ('expert-noise0.25', 'expert', 0.25)
  with pytest.raises(ValueError, match='expert noise must lie in'):
    evaluation.baseline_policy('expert', expert_noise=1.5)
  with pytest.raises(ValueError, match="expert baseline only, not 'random'"):
    evaluation.baseline_policy('random', expert_noise=0.1)


def test_expert_succeeds():
  res = evaluation.evaluate_split(evaluation.baseline_policy('expert'), 'val_seen', N, SCFG, seed=0)
  summ = evaluation.summarize(evaluation.baseline_policy('expert'), res)
  assert summ['sampler_failures'] == 0
  assert summ['radius']['1.0']['success'] >= 0.99, res['metrics']['1.0']
  assert summ['radius']['1.0']['spl'] > 0.5


# ---- run directories ----------------------------------------------------------------

@pytest.fixture(scope='module')
def run_dir(tmp_path_factory):
  """A tiny run directory: a freshly initialised state saved at step 0 with metrics."""
  d = tmp_path_factory.mktemp('run')
  cfg, tcfg = get_config('tiny'), ts.get_train_config('tiny')
  state = ts.init_train_state(jax.random.key(0), cfg, tcfg)
  ck = ts.open_checkpoints(d, cfg, tcfg, helpers.tokenizer())
  ts.save(ck, state, {}, metrics={'spl': 0.0})
  ck.close()
  return d, state


def test_load_agent(run_dir):
  d, state = run_dir
  policy, scfg = run_dirs.load_agent(d, 'best', max_steps=T)
  assert policy.kind == 'agent' and policy.source['step'] == 0 and scfg.image_size == 32
  assert scfg.max_steps == T and policy.agent.acfg.max_steps == T
  for a, b in zip(jax.tree.leaves(policy.params), jax.tree.leaves(state.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert 'temperature' not in policy.source and 'stop_bias' not in policy.source  # the defaults
  sampled = run_dirs.load_agent(d, 'latest', max_steps=T, temperature=0.5)[0]
  assert sampled.source['step'] == 0 and sampled.source['temperature'] == 0.5
  assert sampled.agent.acfg.temperature == 0.5


def test_bad_run_dirs(run_dir, tmp_path, capsys):
  d, state = run_dir
  missing = tmp_path / 'nope'
  with pytest.raises(FileNotFoundError, match=f'{missing}.*does not exist'):
    run_dirs.load_agent(missing)
  (tmp_path / 'empty').mkdir()
  with pytest.raises(FileNotFoundError, match='no committed checkpoint'):
    run_dirs.load_agent(tmp_path / 'empty')
  with pytest.raises(FileNotFoundError, match=r'step 7 .*have steps \[0\]'):
    run_dirs.load_agent(d, 7)
  with pytest.raises(ValueError, match="'final'"):
    run_dirs.load_agent(d, 'final')
  with pytest.raises(ValueError, match='renders 64 px.*expects 32 px'):
    run_dirs.load_agent(d, preset='small')
  # No metrics saved: no best checkpoint.
  nm = tmp_path / 'no_metrics'
  ck = ts.open_checkpoints(nm, get_config('tiny'), ts.get_train_config('tiny'), helpers.tokenizer())
  ts.save(ck, state, {})
  ck.close()
  with pytest.raises(FileNotFoundError, match='--checkpoint latest'):
    run_dirs.load_agent(nm, 'best')
  # Corrupt state files: a ValueError naming the checkpoint, not orbax's traceback.
  bad = tmp_path / 'corrupt'
  shutil.copytree(d, bad)
  for p in (bad / 'checkpoints' / '0' / 'state').rglob('*'):
    if p.is_file():
      p.write_bytes(b'garbage')
  with pytest.raises(ValueError, match=f'checkpoint step 0 in .*{bad.name}.*could not be restored'):
    run_dirs.load_agent(bad, 'latest')
  cfg_bad = tmp_path / 'corrupt_config'
  shutil.copytree(d, cfg_bad)
  for p in (cfg_bad / 'checkpoints' / '0' / 'config').rglob('*'):
    if p.is_file():
      p.write_text('{not json')
  with pytest.raises((ValueError, FileNotFoundError), match=f'{cfg_bad.name}'):
    run_dirs.load_agent(cfg_bad, 'latest')
  # The CLI: the message, exit status 2.
  assert evaluate.main(['--run-dir', str(missing), '--episodes', '1']) == 2
  assert str(missing) in capsys.readouterr().err
  assert evaluate.main(['--baseline', 'forward', '--stop-bias', '-1', '--episodes', '1']) == 2
  assert '--stop-bias -1.0: expected 0 unless a NaVid --run-dir' in capsys.readouterr().err
  # a bias with greedy decoding: the agent config refuses it, named, before anything runs
  assert evaluate.main(['--run-dir', str(d), '--decode', 'greedy', '--stop-bias', '-1', '--episodes', '1']) == 2
  assert "stop_bias=-1.0 needs decode='candidates'" in capsys.readouterr().err
  # sampling: only for a NaVid run, and a temperature the agent config takes
  assert evaluate.main(['--baseline', 'forward', '--temperature', '1', '--episodes', '1']) == 2
  assert '--temperature 1.0: expected 0 unless a NaVid --run-dir' in capsys.readouterr().err
  assert evaluate.main(['--run-dir', str(d), '--temperature', '-1', '--episodes', '1']) == 2
  assert 'temperature must be a finite number >= 0, got -1.0' in capsys.readouterr().err
