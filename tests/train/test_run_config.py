"""Host-only checks of the training and DAgger entry points (no run, no compile): config
parsing and its errors, the DAgger table, the expert-agreement summary of a rollout."""
import numpy as np
import pytest

from experiments import dagger_loop, pipeline, training
from experiments import train as train_entry
from navid_jax import actions

def test_dagger_table_reads_rounds_with_and_without_the_interval():
  """dagger.md of a resumed run: rounds recorded before the SR interval was kept have none."""
  old = dict(round=1, beta=0.75, samples_added=10, dataset_samples=100, train_steps=600, sr=0.0234375,
             spl=0.02, ne=9.01, os=0.03)
  new = dict(old, round=2, sr_lo=0.008, sr_hi=0.067)
  rows = dagger_loop.format_table([old, new]).splitlines()
  assert len(rows) == 4 and '| 0.023 | 0.020 |' in rows[2] and '| 0.023 [0.008, 0.067] | 0.020 |' in rows[3]


def test_expert_agreement_counts_live_queries_only():
  roll = dict(queried=np.array([[True, False, True, True], [True, False, False, False]]),
              labels=np.array([[3, 3, 5, 3], [3, 0, 0, 0]]),
              model_actions=np.array([[3, 1, 3, 3], [7, 0, 0, 0]]))
  got = pipeline.expert_agreement(roll)
  # queries: (3,3) (5,3) (3,3) (3,7): 2 of 4 agree; label 3 is 3 of 4; no stop label, no stop answer
  stops = {k: got.pop(k) for k in ('agree_stop', 'agree_false_stop', 'agree_stop_queries')}
  # by kind (indices 1-3 forward, 4-6 left, 7-9 right): fwd/fwd, left/fwd, fwd/fwd, fwd/right;
  # the one turn label (left 2) answered forward: neither side
  assert got.pop('agree_kind') == 0.5
  assert {k: got.pop(k) for k in ('agree_turn_side', 'agree_turn_other_side', 'agree_turn_queries')} == \
      dict(agree_turn_side=0.0, agree_turn_other_side=0.0, agree_turn_queries=1)
  assert got == dict(agree=0.5, agree_prior=0.75, agree_queries=4)
  sides = pipeline.expert_agreement(dict(roll, labels=np.array([[5, 0, 8, 6], [9, 0, 0, 0]]),
                                         model_actions=np.array([[4, 0, 2, 8], [-1, 0, 0, 0]])))
  # left 2 -> left 1 (same side, other count), right 2 -> forward, left 3 -> right 2, right 3 -> invalid
  assert (sides['agree_turn_queries'], sides['agree_turn_side'], sides['agree_turn_other_side']) == (4, 0.25, 0.25)
  assert sides['agree_kind'] == 0.25 and sides['agree'] == 0.0
  assert np.isnan(stops['agree_stop']) and stops['agree_false_stop'] == 0.0 and stops['agree_stop_queries'] == 0
  none = pipeline.expert_agreement(dict(roll, queried=np.zeros((2, 4), bool)))
  assert none['agree_queries'] == 0 and np.isnan(none['agree'])
  assert none['agree_stop_queries'] == 0 and np.isnan(none['agree_stop']) and np.isnan(none['agree_false_stop'])
  # the previous executed primitive at each query: (-1, 1, 2) in row 0, -1 in row 1
  prims = np.array([[1, 1, 2, 0], [2, 0, 0, 0]])
  got = pipeline.expert_agreement(dict(roll, primitives=prims))
  # prev -1 -> labels (3, 3): 2; prev 1 -> (5): 1; prev 2 -> (3): 1; 4 of 4
  assert got['agree_prev_prior'] == 1.0 and got['agree'] == 0.5
  prims = np.array([[1, 1, 1, 0], [2, 0, 0, 0]])  # prev 1 -> labels (5, 3): 1 of 2
  assert pipeline.expert_agreement(dict(roll, primitives=prims))['agree_prev_prior'] == 0.75
  assert np.isnan(pipeline.expert_agreement(dict(roll, primitives=prims, queried=np.zeros((2, 4), bool)))
                  ['agree_prev_prior'])


def test_expert_agreement_of_the_stop():
  S = actions.STOP_INDEX
  # six live queries: labels stop, stop, stop, 3, 3, 5; answers stop, 3, stop, stop, 3, 5
  roll = dict(queried=np.array([[True, True, True, False], [True, True, True, False]]),
              labels=np.array([[S, 3, S, S], [S, 3, 5, S]]),
              model_actions=np.array([[S, S, 3, S], [S, 3, 5, S]]))
  got = pipeline.expert_agreement(roll)
  # stop labels answered: (S,S) (S,3) (S,S): 2 of 3; other labels answered stop: (3,S): 1 of 3
  assert got['agree_stop_queries'] == 3
  assert got['agree_stop'] == pytest.approx(2 / 3) and got['agree_false_stop'] == pytest.approx(1 / 3)
  assert got['agree'] == pytest.approx(4 / 6)
  # column 3 of row 0 (a stop label answered stop) counts once it is a live query
  got = pipeline.expert_agreement(dict(roll, queried=roll['queried'] | np.array([[0, 0, 0, 1], [0, 0, 0, 0]], bool)))
  assert got['agree_stop_queries'] == 4 and got['agree_stop'] == pytest.approx(3 / 4)


def test_bad_config_fails_at_start_naming_the_field():
  with pytest.raises(SystemExit):
    train_entry.parse(['--preset', 'nope'])
  with pytest.raises(ValueError, match='batch_size'):
    train_entry.parse(['--set', 'train.batch_size=-1'])
  with pytest.raises(ValueError, match='history_grid'):
    train_entry.parse(['--set', 'model.history_grid=3'])
  with pytest.raises(ValueError, match='no field'):
    train_entry.parse(['--set', 'train.nonsense=1'])
  with pytest.raises(ValueError, match=r'mirror_prob=1.5 must lie in \[0, 1\]'):
    train_entry.parse(['--set', 'run.mirror_prob=1.5'])


def test_overrides_of_one_section_are_checked_together():
  # warmup 100 > total 2 only if total_steps were applied alone first
  job = train_entry.parse(['--preset', 'small', '--set', 'train.total_steps=2', 'train.warmup_steps=1',
                           'model.llm.depth=2', 'model.llm.width=64'])
  assert (job.train.total_steps, job.train.warmup_steps, job.model.llm.depth, job.model.llm.width) == (2, 1, 2, 64)
  with pytest.raises(ValueError, match='warmup_steps'):
    train_entry.parse(['--preset', 'small', '--set', 'train.total_steps=2'])
  with pytest.raises(ValueError, match="field 'train' is not a scalar"):
    train_entry.parse(['--set', 'train=1'])
  with pytest.raises(ValueError, match="field 'lr' of TrainConfig is not a section"):
    train_entry.parse(['--set', 'train.lr.x=1'])
  # make_job's dicts: a dict for a section replaces within it, checked the same way
  job = training.make_job('tiny', 'x', model=dict(prev_action=True, llm=dict(max_len=4096, depth=1)))
  assert (job.model.prev_action, job.model.llm.max_len, job.model.llm.depth) == (True, 4096, 1)
  assert job.model.llm.width == training.make_job('tiny', 'x').model.llm.width
  with pytest.raises(ValueError, match="LLMConfig has no field 'maxlen'"):
    training.make_job('tiny', 'x', model=dict(llm=dict(maxlen=4096)))
  with pytest.raises(ValueError, match="field 'lr' of TrainConfig is not a section"):
    training.make_job('tiny', 'x', train=dict(lr=dict(x=1)))


def test_time_limit_must_not_be_negative():
  with pytest.raises(ValueError, match='time_limit_s=-1'):
    training.RunConfig(time_limit_s=-1.0)
