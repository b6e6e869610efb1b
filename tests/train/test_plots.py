"""`python -m experiments.plots by-length`: SR-by-length bars from evaluate's results.json."""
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
