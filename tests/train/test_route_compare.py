"""experiments.route_compare on hand-made evaluations: the first-primitive table and the
route figures are what the tracks say; bad inputs are named."""
import json

import numpy as np
import pytest

from experiments import route_compare
from navid_jax.actions import FORWARD, LEFT, RIGHT, STOP

# The expert's route: 4 m along +x from the origin, then stop.
ROUTE = [[x, 0.0, 0.0] for x in np.arange(0.0, 4.25, 0.25)]


def _rec(split, i, prims, track, success, instruction=None):
  m = dict(success=float(success), ne=0.5, spl=float(success), oracle_success=float(success), tl=4.0, ndtw=0.5,
           sdtw=0.5, valid=True)
  return dict(split=split, index=i, episode_id=f'{split}:{i}', instruction=instruction or f'go {i}',
              metrics={'1.0': m, '3.0': m}, primitives=prims, track=track)


def _write(path, recs):
  path.mkdir()
  (path / 'episodes.jsonl').write_text(''.join(json.dumps(r) + '\n' for r in recs))
  return str(path)


@pytest.fixture
def dirs(tmp_path):
  expert = [_rec('val_unseen', i, [p, FORWARD, STOP], ROUTE, True) for i, p in enumerate((LEFT, RIGHT, RIGHT, LEFT))]
  expert.append(_rec('val_seen', 0, [FORWARD, STOP], ROUTE, True))
  off = [[x, 0.0, 0.0] for x in (0.0, 0.5, 1.0, 1.5, 2.0)] + [[2.0, y, 0.0] for y in (0.5, 1.0, 1.5, 2.0)]
  agent = [
      _rec('val_unseen', 0, [LEFT, FORWARD, STOP], ROUTE, True),                         # the route, success
      _rec('val_unseen', 1, [LEFT, FORWARD, STOP], ROUTE[:5], False),                     # stops short at 1 m of 4
      _rec('val_unseen', 2, [RIGHT, FORWARD, STOP], off, False),                          # leaves it at x = 2 m
      _rec('val_unseen', 3, [FORWARD, STOP], ROUTE[:-1], False),                          # on it to 3.75 m: not short
      _rec('val_unseen', 9, [FORWARD, STOP], ROUTE, True),                                # no expert record: left out
  ]
  return _write(tmp_path / 'agent', agent), _write(tmp_path / 'expert', expert), tmp_path


def test_first_turns_and_route_figures(dirs, capsys):
  a, e, tmp = dirs
  res = route_compare.compare(a, e)
  assert list(res['splits']) == ['val_unseen']          # the agent has no val_seen episode
  v = res['splits']['val_unseen']
  assert v['episodes'] == 4 and v['sr'] == 0.25
  f = v['first']
  assert f['expert'] == dict(stop=0, forward=0, left=2, right=2) and f['agent'] == dict(stop=0, forward=1, left=2, right=1)
  assert f['same'] == 0.5                                # episodes 0 and 2
  assert f['expert_left'] == dict(stop=0, forward=1, left=1, right=0)
  assert f['expert_right'] == dict(stop=0, forward=0, left=1, right=1)
  assert v['left_route'] == 0.25 and v['failures'] == 3
  assert v['failures_on_route'] == 2 and v['stopped_short_on_route'] == 1
  # covered before leaving: 0.25 (stopped at 1 m), 0.5 (left at 2 m), 0.9375 (3.75 m)
  assert v['covered_median_failures'] == pytest.approx(0.5)
  assert v['left_at_median'] == 7 and v['left_after_window'] is None   # episode 2: (2, 1.5) is 1.5 m off
  assert route_compare.compare(a, e, window=6)['splits']['val_unseen']['left_after_window'] == 1
  assert route_compare.compare(a, e, window=7)['splits']['val_unseen']['left_after_window'] == 0
  assert route_compare.main(['--agent', a, '--expert', e, '--out', str(tmp / 'rc.json')]) == 0
  assert '| val_unseen | 4 | 25.0% | 0 / 2 / 2 | 1 / 2 / 1 | 50.0% |' in capsys.readouterr().out
  assert json.loads((tmp / 'rc.json').read_text())['splits']['val_unseen']['failures_on_route'] == 2


def test_route_progress_of_one_track():
  left, covered, end, at = route_compare.route_progress(ROUTE[:9], ROUTE, 1.0)
  assert not left and covered == pytest.approx(0.5) and end == pytest.approx(0.5) and at == -1
  left, covered, _, at = route_compare.route_progress([[0, 0, 0], [0, 2.0, 0]], ROUTE, 1.0)
  assert left and covered == 0.0 and at == 1


def test_bad_inputs_are_named(dirs, tmp_path, capsys):
  a, e, tmp = dirs
  with pytest.raises(FileNotFoundError, match='episodes.jsonl'):
    route_compare.compare(str(tmp / 'nothing'), e)
  other = _write(tmp / 'other', [_rec('val_unseen', 0, [LEFT], ROUTE, True, instruction='another text')])
  with pytest.raises(ValueError, match='different instructions'):
    route_compare.compare(other, e)
  apart = _write(tmp / 'apart', [_rec('objectnav', 0, [LEFT], ROUTE, True)])
  with pytest.raises(ValueError, match='share no episode'):
    route_compare.compare(apart, e)
  with pytest.raises(ValueError, match='--radius 2.0'):
    route_compare.compare(a, e, radius=2.0)
  with pytest.raises(ValueError, match='--window 0'):
    route_compare.compare(a, e, window=0)
  assert route_compare.main(['--agent', str(tmp / 'nothing'), '--expert', e]) == 2
  assert 'episodes.jsonl' in capsys.readouterr().err
  with pytest.raises(SystemExit):
    route_compare.main(['--agent', a, '--expert', e, '--off-route', '0'])
