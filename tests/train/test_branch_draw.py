"""Which queries of a stored trajectory a training pack holds (run.branch_draw), the stop
answer's loss weight (run.stop_weight), and which pack a row keeps when its branches need
several. Host-side only: no model, no compile."""
import importlib.util
import pathlib

import numpy as np
import pytest

from experiments import batches, training
from navid_jax import actions, sequence

_spec = importlib.util.spec_from_file_location('helpers', pathlib.Path(__file__).parents[1] / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)

N_Q = 20  # query steps of the synthetic trajectory; the last one's label is stop


def _traj(n_q=N_Q, frames_per_query=2):
  """A stored trajectory as `data.Dataset.trajectory` gives it: a query every
  `frames_per_query` frames, forward labels, stop at the last query."""
  length = n_q * frames_per_query - 1
  query = np.zeros(length, bool)
  query[::frames_per_query] = True
  action = np.full(length, 1, np.int32)       # label 1: forward 25 cm
  action[np.nonzero(query)[0][-1]] = actions.STOP_INDEX
  return dict(instruction=helpers.TEXTS[0], length=length, query=query, action=action,
              frames=np.zeros((length, 32, 32, 3), np.uint8), primitives=np.ones(length, np.int32))


def _setup(**run):
  job = training.make_job('tiny', 'unused', run=dict(reasoning_ratio=0.0, qa_ratio=0.0, **run))
  tok = helpers.tokenizer()
  return job, tok, sequence.Template.build(tok, job.model)


def _coverage(draw, n=2000, max_branches=4):
  job, tok, tp = _setup(branch_draw=draw, max_branches=max_branches)
  answers = batches.answer_table(tok, job.model.actions)
  traj = _traj()
  qs = np.nonzero(traj['query'])[0]
  hits = np.zeros(len(qs))
  for s in range(n):
    _, br = batches.traj_branches(job, tok, tp, traj, np.random.default_rng(s), answers=answers)
    ts = [b[0] for b in br]
    assert len(ts) == max_branches and ts == sorted(ts) and len(set(ts)) == len(ts)
    hits += np.isin(qs, ts)
  return hits / n


def test_subset_draw_covers_every_query_alike():
  cov = _coverage('subset')
  # each query, the final stop included, is in a pack with chance max_branches / n = 0.2
  np.testing.assert_allclose(cov, 4 / N_Q, atol=0.04)   # 2000 draws: sd 0.009


def test_window_draw_keeps_its_old_bias_against_the_ends():
  cov = _coverage('window')
  # a start drawn from n - max_branches + 1 = 17: the last query is in 1 of them
  np.testing.assert_allclose(cov[-1], 1 / 17, atol=0.02)
  assert cov[N_Q // 2] > 3 * cov[-1]


def test_short_trajectories_give_every_query():
  job, tok, tp = _setup(max_branches=24)
  traj = _traj(n_q=5)
  _, br = batches.traj_branches(job, tok, tp, traj, np.random.default_rng(0))
  assert [b[0] for b in br] == list(np.nonzero(traj['query'])[0])


@pytest.mark.parametrize('w', [1.0, 5.0])
def test_stop_weight_scales_the_stop_branch_in_the_loss(w):
  job, tok, tp = _setup(max_branches=24, stop_weight=w)
  traj = _traj(n_q=5)
  _, br = batches.traj_branches(job, tok, tp, traj, np.random.default_rng(0))
  assert [b[-1] for b in br] == [1.0] * 4 + [w]
  meta = sequence.pack_trajectory(tp, br)
  sums = [meta.loss_w[(meta.branch == q) & (meta.target >= 0)].sum() for q in range(len(br))]
  np.testing.assert_allclose(sums, [1.0] * 4 + [w], rtol=1e-6)


def test_a_row_keeps_a_random_one_of_its_packs():
  """Branches that need several packs: with the row's generator any pack is kept (no branch
  likelier than another); without one, the first."""
  job, tok, tp = _setup(max_branches=24, pack_len=640)
  traj = _traj(n_q=12)
  ins, br = batches.traj_branches(job, tok, tp, traj, np.random.default_rng(0))
  from experiments import pipeline
  packs = pipeline.make_packs(br, tp, job.run.pack_len, job.run.max_branches, job.model.max_answer_len * 4)
  assert len(packs) >= 2
  first = lambda b: int(b.meta.frame[0][b.meta.branch[0] == 0].max())   # branch 0's frame
  plain, _ = batches.rows_batch(job, tp, [(traj, ins, br)], 24)
  assert first(plain) == br[0][0]
  kept = {first(batches.rows_batch(job, tp, [(traj, ins, br)], 24, [np.random.default_rng(s)])[0])
          for s in range(64)}
  assert len(kept) == len(packs), kept
  # the window draw keeps its first pack, as before the subset draw
  wjob, _, _ = _setup(max_branches=24, pack_len=640, branch_draw='window')
  assert first(batches.rows_batch(wjob, tp, [(traj, ins, br)], 24, [np.random.default_rng(1)])[0]) == br[0][0]


def test_bad_draw_or_weight_is_refused_by_name():
  with pytest.raises(ValueError, match="branch_draw='sliding'"):
    training.RunConfig(branch_draw='sliding')
  with pytest.raises(ValueError, match='stop_weight=0'):
    training.RunConfig(stop_weight=0.0)
  job, tok, tp = _setup()
  t, p, a = 3, tp.nav_prompt([5, 6]), [7, 8, 2]
  with pytest.raises(ValueError, match='scale must be > 0'):
    sequence.pack_trajectory(tp, [(t, p, a, None, -1.0)], 1024)
  with pytest.raises(ValueError, match='6 fields'):
    sequence.pack_trajectory(tp, [(t, p, a, None, 1.0, 'x')], 1024)


def test_branch_stats_counts_what_the_loss_sees(tmp_path):
  """`experiments.branch_stats`: on trajectories whose branches need several packs, the
  window draw keeps no final stop, the subset draw about as many as are labelled."""
  from experiments import branch_stats
  trajs = [_traj(n_q=12) for _ in range(6)]
  got = {}
  for draw in ('window', 'subset'):
    job, tok, _ = _setup(max_branches=24, pack_len=640, branch_draw=draw)
    got[draw] = branch_stats.branch_shares(job, tok, trajs, draws=8)
  labels = got['subset']['labels']
  assert labels['stop'] == pytest.approx(1 / 12) and labels['forward'] == pytest.approx(11 / 12)
  assert got['window']['kept']['stop'] == 0.0 and got['window']['drawn']['stop'] == pytest.approx(1 / 12)
  assert 0.03 < got['subset']['kept']['stop'] < 0.2
  assert got['subset']['drawn_per_row'] == 12 and got['subset']['kept_per_row'] < 12
  with pytest.raises(SystemExit, match='has no data'):
    branch_stats.main(['--run-dir', str(tmp_path)])
  with pytest.raises(ValueError, match='draws must be >= 1'):
    branch_stats.branch_shares(job, tok, trajs, draws=0)
