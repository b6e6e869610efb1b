"""Figures, drawn with PIL (no plotting library) and written atomically: a training run's
curves.png (`training_curves`, written by `experiments.train` and `train_seq2seq`), and
SR by start-goal geodesic for several evaluated policies (issue 8):

  python -m experiments.plots by-length --out sr_by_length.png \
      expert-noisy=eval/a/results.json seq2seq-rgb=eval/b/results.json ...

Each LABEL=PATH is a `results.json` written by `python -m experiments.evaluate`; the figure
has one group of bars per length bin (the evaluator's bins, `evaluation.LENGTH_BINS_M`) and
one bar per policy, with its 95% Wilson interval as a whisker and the bin's episode count
underneath (one number where every policy ran the same episodes).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from experiments.eval_report import length_bin_label, rkey

COLOURS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75))


def load_bins(path: str, split: str, radius: float) -> list[dict]:
  """The SR-by-length bins of one split and radius in a results.json (ValueError naming what
  is missing)."""
  with open(path) as f:
    res = json.load(f)
  splits = res.get('splits', {})
  if split not in splits:
    raise ValueError(f'{path}: no split {split!r}; it has {sorted(splits)}')
  by = splits[split].get('by_length')
  if by is None:
    raise ValueError(f'{path}: split {split!r} has no by_length (evaluated before SR by length existed; '
                     f'run python -m experiments.evaluate again)')
  if rkey(radius) not in by:
    raise ValueError(f'{path}: no success radius {rkey(radius)} in by_length; it has {sorted(by)}')
  return by[rkey(radius)]


def by_length_png(entries: list[tuple[str, list[dict]]], path: str, title: str,
                  size: tuple[int, int] = (900, 420)) -> None:
  """Grouped bars: SR (%) per length bin and policy, whiskers at the 95% interval."""
  from PIL import Image, ImageDraw
  if not entries:
    raise ValueError('by_length_png needs at least one (label, bins) entry')
  edges = [(b['lo'], b.get('hi')) for b in entries[0][1]]
  for label, bins in entries[1:]:
    if [(b['lo'], b.get('hi')) for b in bins] != edges:
      raise ValueError(f'policy {label!r} has length bins {[(b["lo"], b.get("hi")) for b in bins]}, '
                       f'the first has {edges}: compare results made with the same bins')
  w, h = size
  left, right, top, bottom = 50, 20, 30, 90
  img = Image.new('RGB', size, 'white')
  d = ImageDraw.Draw(img)
  d.text((left, 8), title, fill='black')
  d.rectangle([left, top, w - right, h - bottom], outline='black')
  y = lambda v: h - bottom - (h - bottom - top) * v / 100.0
  for v in (0, 25, 50, 75, 100):
    d.line([(left - 4, y(v)), (left, y(v))], fill='black')
    d.text((4, y(v) - 6), f'{v}%', fill='black')
  n_bins, n_pol = len(edges), len(entries)
  group = (w - left - right) / n_bins
  bar = group * 0.8 / n_pol
  for i in range(n_bins):
    x0 = left + i * group + group * 0.1
    d.text((x0, h - bottom + 4), length_bin_label(entries[0][1][i]), fill='black')
    for j, (label, bins) in enumerate(entries):
      b, c = bins[i], COLOURS[j % len(COLOURS)]
      xa, xb = x0 + j * bar, x0 + (j + 1) * bar - 2
      if b['success'] is None:  # an empty bin: no bar
        continue
      d.rectangle([xa, y(100.0 * b['success']), xb, y(0)], fill=c)
      lo_ci, hi_ci = (100.0 * v for v in b['success_ci95'])
      xm = (xa + xb) / 2
      d.line([(xm, y(hi_ci)), (xm, y(lo_ci))], fill='black', width=1)
    counts = sorted({bins[i]['episodes'] for _, bins in entries})
    d.text((x0, h - bottom + 18), 'n = ' + '/'.join(str(n) for n in counts), fill='black')
  for j, (label, _) in enumerate(entries):  # legend, under the bin labels
    c = COLOURS[j % len(COLOURS)]
    lx = left + 8 + (j % 3) * 280
    ly = h - 46 + 16 * (j // 3)
    d.rectangle([lx, ly + 2, lx + 10, ly + 12], fill=c)
    d.text((lx + 14, ly), label, fill='black')
  _save(img, path)


def _save(img, path: str) -> None:
  """Write a PIL image atomically (a temporary file, then a rename)."""
  tmp = path + '.tmp.png'
  img.save(tmp)
  os.replace(tmp, path)


def training_curves(log_path: str, png_path: str, size=(640, 360)) -> None:
  """PNG of the training loss (blue) and answer accuracy (orange, right axis 0..1) from a
  run's log.jsonl (the run's curves.png); nothing with fewer than two progress records."""
  from PIL import Image, ImageDraw
  with open(log_path) as f:
    recs = [r for r in map(json.loads, f) if 'loss' in r]
  if len(recs) < 2:
    return
  w, h, m = size[0], size[1], 40
  img = Image.new('RGB', size, 'white')
  d = ImageDraw.Draw(img)
  d.rectangle([m, m // 2, w - m, h - m], outline='black')
  steps = [r['step'] for r in recs]
  lo, hi = min(steps), max(steps)
  lmax = max(r['loss'] for r in recs)
  x = lambda st: m + (w - 2 * m) * (st - lo) / max(hi - lo, 1)
  y = lambda v, top: h - m - (h - 1.5 * m) * v / top
  d.line([(x(r['step']), y(r['loss'], lmax)) for r in recs], fill=COLOURS[0], width=2)
  acc = [r.get('answer_acc', r.get('token_acc')) for r in recs]
  if None not in acc:
    d.line([(x(r['step']), y(a, 1.0)) for r, a in zip(recs, acc)], fill=COLOURS[1], width=2)
  d.text((m, 4), f'loss (blue, max {lmax:.2f}) and answer accuracy (orange, 0..1); steps {lo}..{hi}', fill='black')
  _save(img, png_path)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog='python -m experiments.plots', description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  sub = p.add_subparsers(dest='figure', required=True)
  bl = sub.add_parser('by-length', help='SR by start-goal geodesic, several policies')
  bl.add_argument('results', nargs='+', metavar='LABEL=PATH', help='a policy label and its results.json')
  bl.add_argument('--out', required=True, help='PNG to write')
  bl.add_argument('--split', default='val_unseen')
  bl.add_argument('--radius', type=float, default=1.0, help='success radius (m)')
  args = p.parse_args(argv)
  entries = []
  try:
    for item in args.results:
      if '=' not in item:
        raise ValueError(f'{item!r} must look like LABEL=path/to/results.json')
      label, path = item.split('=', 1)
      entries.append((label, load_bins(path, args.split, args.radius)))
    by_length_png(entries, args.out, f'SR (%) by start-goal geodesic, {args.split}, '
                                     f'success radius {args.radius:g} m (whiskers: 95% interval; '
                                     f'n: episodes per bin)')
  except (OSError, ValueError) as e:
    print(f'plots: {e}', file=sys.stderr)
    return 2
  print(f'wrote {args.out}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
