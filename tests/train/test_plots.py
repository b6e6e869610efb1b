"""`python -m experiments.plots`: SR-by-length bars, SR against steps and tokens per frame."""
import json

import numpy as np
import pytest
from PIL import Image

from experiments import evaluation, plots
from sim import metrics

EDGES = evaluation.LENGTH_BINS_M


def _results(path, geodesic, success, split='val_unseen', edges=EDGES):
  bins = metrics.success_by_bins(geodesic, success, edges)
  path.write_text(json.dumps({'splits': {split: {'by_length': {'1.0': bins}}}}))
  return str(path)


def test_bars_follow_the_bins(tmp_path):
  # policy a: succeeds in every episode; b: never; no episode in the 8-10 m bin
  geo = [1.0, 5.0, 7.0, 12.0]
  a = _results(tmp_path / 'a.json', geo, [1, 1, 1, 1])
  b = _results(tmp_path / 'b.json', geo, [0, 0, 0, 0])
  out = tmp_path / 'fig.png'
  assert plots.main(['by-length', '--out', str(out), f'all={a}', f'none={b}']) == 0
  img = np.asarray(Image.open(out).convert('RGB'))
  assert img.shape == (420, 900, 3)
  left, right, top, bottom = 50, 20, 30, 90
  group = (900 - left - right) / 5
  bar = group * 0.8 / 2
  mid_y = int((top + 420 - bottom) / 2)  # the 50% line
  for i, want in ((0, True), (1, True), (2, True), (3, False), (4, True)):
    xa = int(left + i * group + group * 0.1 + bar / 4)  # inside policy a's bar, off its whisker
    assert (tuple(img[mid_y, xa]) == plots.COLOURS[0]) == want, i
    assert tuple(img[mid_y, int(xa + bar)]) != plots.COLOURS[1]  # b: SR 0, no bar up there
  assert not list(tmp_path.glob('*.tmp.png'))


def test_errors_name_what_is_wrong(tmp_path, capsys):
  a = _results(tmp_path / 'a.json', [1.0, 5.0], [1, 0])
  other = _results(tmp_path / 'o.json', [1.0, 5.0], [1, 0], edges=(0, 5, np.inf))
  seen = _results(tmp_path / 's.json', [1.0], [1], split='val_seen')
  (tmp_path / 'old.json').write_text(json.dumps({'splits': {'val_unseen': {'radius': {}}}}))
  out = str(tmp_path / 'f.png')
  for args, msg in (([a, f'x={a}'], 'must look like LABEL='),
                    ([f'a={a}', f'o={other}'], "policy 'o' has length bins"),
                    ([f's={seen}'], "no split 'val_unseen'"),
                    ([f'old={tmp_path / "old.json"}'], 'has no by_length'),
                    ([f'gone={tmp_path / "gone.json"}'], 'gone.json')):
    assert plots.main(['by-length', '--out', out] + args) == 2
    assert msg in capsys.readouterr().err
  with pytest.raises(ValueError, match='radius 3.0'):
    plots.load_bins(a, 'val_unseen', 3.0)


def test_bin_labels_and_training_curves(tmp_path):
  from experiments.eval_report import length_bin_label
  assert length_bin_label(dict(lo=4.0, hi=6.0)) == '4-6 m'
  assert length_bin_label(dict(lo=10.0, hi=None)) == length_bin_label(dict(lo=10.0, hi=1e9)) == '>= 10 m'
  log = tmp_path / 'log.jsonl'
  log.write_text(json.dumps(dict(step=1, loss=6.0, answer_acc=0.0)) + '\n')
  png = tmp_path / 'curves.png'
  plots.training_curves(str(log), str(png))
  assert not png.exists()  # one progress record: no curve
  with open(log, 'a') as f:
    f.write(json.dumps(dict(step=5, eval=dict(sr=0.0))) + '\n')
    f.write(json.dumps(dict(step=10, loss=1.0, answer_acc=0.8)) + '\n')
  plots.training_curves(str(log), str(png))
  img = np.asarray(Image.open(png).convert('RGB'))
  assert img.shape == (360, 640, 3) and (img == plots.COLOURS[0]).all(-1).any() and (img == plots.COLOURS[1]).all(-1).any()
  assert not list(tmp_path.glob('*.tmp.png'))


def _log(path, evals):
  with open(path, 'w') as f:
    f.write(json.dumps(dict(step=1, loss=5.0)) + '\n')
    for step, ev in evals:
      f.write(json.dumps(dict(step=step, eval=ev)) + '\n')
  return str(path)


def _evaluated(path, sr, n, step=None, split='val_unseen'):
  path.write_text(json.dumps({'policy': 'p', 'source': None if step is None else {'step': step},
                              'splits': {split: {'radius': {'1.0': {'success': sr, 'episodes': n}}}}}))
  return str(path)


def test_by_step_points_and_levels(tmp_path):
  log = _log(tmp_path / 'log.jsonl', [(100, dict(sr=0.25, episodes=8, agree=0.5, agree_queries=40)),
                                      (200, dict(sr=0.5, episodes=8))])
  pts = plots.log_points(log)
  assert [(p['x'], p['y'], p['n']) for p in pts] == [(100, 0.25, 8), (200, 0.5, 8)]
  assert (pts[0]['lo'], pts[0]['hi']) == pytest.approx(metrics.wilson_interval(2, 8))
  assert [p['x'] for p in plots.log_points(log, 'agree')] == [100]   # the record with agreement only
  at = _evaluated(tmp_path / 'r.json', 0.75, 8, step=300)
  assert plots.results_point(at, 'val_unseen', 1.0)['x'] == 300
  base = _evaluated(tmp_path / 'b.json', 0.125, 8)
  out = tmp_path / 'steps.png'
  assert plots.main(['by-step', '--out', str(out), f'run={log}', f'run={at}', '--level', f'fwd={base}']) == 0
  img = np.asarray(Image.open(out).convert('RGB'))
  assert img.shape == (420, 900, 3)
  # ymax: the highest whisker (Wilson hi of 6/8, about 0.95) -> the axis runs to 100%
  left, right, top, bottom = 60, 20, 30, 90
  Y = lambda v: int(round(420 - bottom - (420 - bottom - top) * v))
  X = lambda s: left + (900 - left - right) * (s - 90) / 220    # x 100..300 padded by 5% of 200
  for s, v in ((100, 0.25), (200, 0.5), (300, 0.75)):            # each point a marker of the series' colour
    assert tuple(img[Y(v), int(round(X(s)))]) == plots.COLOURS[0], (s, v)
  assert (img[Y(0.125), left + 2:900 - right - 2] == plots.COLOURS[1]).all(-1).mean() > 0.3   # dashed level
  assert not list(tmp_path.glob('*.tmp.png'))


def test_tokens_figure_and_errors(tmp_path, capsys):
  a = _log(tmp_path / 'a.jsonl', [(600, dict(agree=0.25, agree_queries=100))])
  b = _log(tmp_path / 'b.jsonl', [(300, dict(agree=0.2, agree_queries=100)), (600, dict(agree=0.5, agree_queries=100))])
  out = str(tmp_path / 't.png')
  assert plots.main(['tokens', '--metric', 'agree', '--out', out, f'1={a}', f'4={b}']) == 0
  img = np.asarray(Image.open(out).convert('RGB'))
  left, right, top, bottom = 60, 20, 30, 90
  Y = lambda v: int(round(420 - bottom - (420 - bottom - top) * v / 1.0))   # hi of 0.5 over 100 -> ymax 1.0
  assert tuple(img[Y(0.5), 900 - right - int(round(0.05 / 1.1 * (900 - left - right)))]) == plots.COLOURS[0]  # last eval
  base = _evaluated(tmp_path / 'b.json', 0.1, 8)
  noeval = _log(tmp_path / 'n.jsonl', [])
  for args, msg in ((['by-step', f'x={base}'], 'pass it with --level'),
                    (['by-step', f'x={noeval}'], 'no eval record'),
                    (['by-step', '--metric', 'agree', f'x={base}'], 'SR only'),
                    (['by-step', 'nolabel'], 'must look like LABEL=PATH'),
                    (['by-step', '--metric', 'agree', f'x={a}', '--split', 'val_seen', '--level', f'f={base}'], "no split 'val_seen'"),
                    (['tokens', f'four={a}', '--metric', 'agree'], 'tokens per frame (a number)'),
                    (['tokens', f'0={a}', '--metric', 'agree'], 'log x axis'),
                    (['by-step', f'x={tmp_path / "gone.jsonl"}'], 'gone.jsonl')):
    assert plots.main([args[0], '--out', out] + args[1:]) == 2, args
    assert msg in capsys.readouterr().err, args
  with pytest.raises(ValueError, match='rate=1.5'):
    plots._point(0, 1.5, 4)
