"""Figures, drawn with PIL (no plotting library) and written atomically: a training run's
curves.png (`training_curves`, written by `experiments.train` and `train_seq2seq`), and
SR by start-goal geodesic for several evaluated policies (issue 8):

  python -m experiments.plots by-length --out sr_by_length.png \
      expert-noisy=eval/a/results.json seq2seq-rgb=eval/b/results.json ...

Each LABEL=PATH is a `results.json` written by `python -m experiments.evaluate`; the figure
has one group of bars per length bin (the evaluator's bins, `evaluation.LENGTH_BINS_M`) and
one bar per policy, with its 95% Wilson interval as a whisker and the bin's episode count
underneath (one number where every policy ran the same episodes).

Two line figures with 95% Wilson whiskers (issue 8's SR-vs-steps and tokens-per-frame plots):

  python -m experiments.plots by-step --out sr_by_step.png \
      prev=runs/prev/log.jsonl prev=eval/step571/results.json --level forward=eval/fwd/results.json
  python -m experiments.plots tokens --out tokens.png --metric agree \
      1=runs/hg1/log.jsonl 4=runs/base/log.jsonl 16=runs/hg4/log.jsonl

`by-step`: one series per LABEL (repeat a label to join its files); a log.jsonl gives every
evaluation the run made on the way (its `eval` records, at the run's success radius), a
results.json the evaluated checkpoint's step (`source.step`). `--level` draws a policy
without a step (a baseline) as a horizontal line. `tokens`: x is the history tokens per
frame (the label), y the last evaluation's `--metric` in each log.jsonl (or a results.json's
SR); a point's interval is over its episodes (SR) or its queries (agreement).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

from experiments.eval_report import length_bin_label, rkey
from sim.metrics import wilson_interval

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


# ---- line figures: SR against training steps, and against tokens per frame ----------------

_COUNT = {'sr': 'episodes', 'os': 'episodes', 'agree': 'agree_queries', 'agree_train': 'agree_train_queries'}


def _point(x: float, rate: float, n: int) -> dict:
  """One plotted value: a rate over n trials and its 95% Wilson interval."""
  if not (n > 0 and 0.0 <= rate <= 1.0):
    raise ValueError(f'a rate in [0, 1] over n > 0 trials is needed, got rate={rate}, n={n}')
  lo, hi = wilson_interval(int(round(rate * n)), int(n))
  return dict(x=float(x), y=float(rate), lo=lo, hi=hi, n=int(n))


def log_points(path: str, metric: str = 'sr') -> list[dict]:
  """A run's log.jsonl -> one point per `eval` record that has `metric`, x = its step."""
  if metric not in _COUNT:
    raise ValueError(f'metric {metric!r} unknown; expected one of {sorted(_COUNT)}')
  pts = []
  with open(path) as f:
    for line in f:
      r = json.loads(line)
      ev = r.get('eval')
      if isinstance(ev, dict) and ev.get(metric) is not None and ev.get(_COUNT[metric]):
        pts.append(_point(r['step'], ev[metric], ev[_COUNT[metric]]))
  if not pts:
    raise ValueError(f'{path}: no eval record with {metric!r} and {_COUNT[metric]!r} '
                     f'(the run evaluates every train.eval_every steps)')
  return pts


def results_point(path: str, split: str, radius: float, need_step: bool = True) -> dict:
  """An evaluate results.json -> its SR on `split` at `radius`, x = the checkpoint's step
  (None for a baseline, which has no step)."""
  with open(path) as f:
    res = json.load(f)
  splits = res.get('splits', {})
  if split not in splits:
    raise ValueError(f'{path}: no split {split!r}; it has {sorted(splits)}')
  rad = splits[split].get('radius', {})
  if rkey(radius) not in rad:
    raise ValueError(f'{path}: no success radius {rkey(radius)}; it has {sorted(rad)}')
  a = rad[rkey(radius)]
  step = (res.get('source') or {}).get('step')
  if need_step and step is None:
    raise ValueError(f'{path}: {res.get("policy", "this policy")!r} has no checkpoint step '
                     f'(a baseline?): pass it with --level')
  pt = _point(0 if step is None else step, a['success'], a['episodes'])
  return dict(pt, x=None if step is None else float(step))


def series_points(path: str, metric: str, split: str, radius: float) -> list[dict]:
  """log.jsonl (every evaluation on the way) or results.json (one evaluated checkpoint)."""
  if path.endswith('.jsonl'):
    return log_points(path, metric)
  if metric != 'sr':
    raise ValueError(f'{path}: a results.json gives SR only, not {metric!r}')
  return [results_point(path, split, radius)]


def _labelled(items: list[str]) -> list[tuple[str, str]]:
  out = []
  for item in items:
    if '=' not in item:
      raise ValueError(f'{item!r} must look like LABEL=PATH')
    out.append(tuple(item.split('=', 1)))
  return out


def line_png(series: list[tuple[str, list[dict]]], path: str, title: str, xlabel: str, ylabel: str,
             levels: list[tuple[str, dict]] = (), log_x: bool = False, size=(900, 420)) -> None:
  """Lines with markers and 95% whiskers, y in %; levels are horizontal dashed lines."""
  from PIL import Image, ImageDraw
  pts = [p for _, ps in series for p in ps]
  if not pts:
    raise ValueError('line_png needs at least one point')
  w, h = size
  left, right, top, bottom = 60, 20, 30, 90
  top_v = max([p['hi'] for p in pts] + [lv['hi'] for _, lv in levels])
  ymax = next(v for v in (0.02, 0.05, 0.1, 0.2, 0.25, 0.5, 1.0) if v >= top_v * 1.05 or v == 1.0)
  fx = (lambda v: math.log2(v)) if log_x else (lambda v: v)
  if log_x and min(p['x'] for p in pts) <= 0:
    raise ValueError('a log x axis needs x > 0')
  xs = [fx(p['x']) for p in pts]
  lo_x, hi_x = min(xs), max(xs)
  pad = 0.05 * (hi_x - lo_x) or 0.5
  lo_x, hi_x = lo_x - pad, hi_x + pad
  X = lambda v: left + (w - left - right) * (fx(v) - lo_x) / (hi_x - lo_x)
  Y = lambda v: h - bottom - (h - bottom - top) * v / ymax
  img = Image.new('RGB', size, 'white')
  d = ImageDraw.Draw(img)
  d.text((left, 8), title, fill='black')
  d.rectangle([left, top, w - right, h - bottom], outline='black')
  for k in range(5):
    v = ymax * k / 4
    d.line([(left - 4, Y(v)), (left, Y(v))], fill='black')
    d.text((4, Y(v) - 6), f'{100 * v:.3g}%', fill='black')
  ticks = sorted({p['x'] for p in pts})
  if len(ticks) > 8:
    ticks = [ticks[round(i * (len(ticks) - 1) / 7)] for i in range(8)]
  for t in ticks:
    d.line([(X(t), h - bottom), (X(t), h - bottom + 4)], fill='black')
    d.text((X(t) - 8, h - bottom + 6), f'{t:g}', fill='black')
  d.text((left, h - bottom + 22), xlabel, fill='black')
  d.text((w - right - 8 * len(ylabel), top + 4), ylabel, fill='black')
  n = len(series)
  for j, (label, lv) in enumerate(levels):
    c = COLOURS[(n + j) % len(COLOURS)]
    for x0 in range(left, w - right, 12):
      d.line([(x0, Y(lv['y'])), (min(x0 + 6, w - right), Y(lv['y']))], fill=c, width=2)
  for j, (label, ps) in enumerate(series):
    c = COLOURS[j % len(COLOURS)]
    ps = sorted(ps, key=lambda p: p['x'])
    if len(ps) > 1:
      d.line([(X(p['x']), Y(p['y'])) for p in ps], fill=c, width=2)
    for p in ps:
      xm = X(p['x'])
      d.line([(xm, Y(p['hi'])), (xm, Y(p['lo']))], fill='black')
      d.ellipse([xm - 4, Y(p['y']) - 4, xm + 4, Y(p['y']) + 4], fill=c)
  names = [(lab, COLOURS[j % len(COLOURS)], '') for j, (lab, _) in enumerate(series)] + [
      (lab, COLOURS[(n + j) % len(COLOURS)], f' {100 * lv["y"]:.1f}% (n {lv["n"]})') for j, (lab, lv) in enumerate(levels)]
  for j, (lab, c, extra) in enumerate(names):
    lx, ly = left + 8 + (j % 3) * 280, h - 46 + 16 * (j // 3)
    d.rectangle([lx, ly + 2, lx + 10, ly + 12], fill=c)
    d.text((lx + 14, ly), lab + extra, fill='black')
  _save(img, path)


def _by_length(args) -> None:
  entries = [(label, load_bins(path, args.split, args.radius)) for label, path in _labelled(args.results)]
  by_length_png(entries, args.out, f'SR (%) by start-goal geodesic, {args.split}, '
                                   f'success radius {args.radius:g} m (whiskers: 95% interval; '
                                   f'n: episodes per bin)')


def _by_step(args) -> None:
  series: dict[str, list[dict]] = {}
  for label, path in _labelled(args.series):
    series.setdefault(label, []).extend(series_points(path, args.metric, args.split, args.radius))
  levels = [(label, results_point(path, args.split, args.radius, need_step=False))
            for label, path in _labelled(args.level)]
  what = {'sr': 'SR', 'os': 'OS', 'agree': 'agreement with the expert', 'agree_train': 'agreement (training episodes)'}
  line_png(list(series.items()), args.out, f'{what[args.metric]} against training steps, {args.split} '
           f'(whiskers: 95% interval)', 'training step', what[args.metric], levels)


def _tokens(args) -> None:
  pts = []
  for label, path in _labelled(args.series):
    try:
      x = float(label)
    except ValueError:
      raise ValueError(f'label {label!r} must be the history tokens per frame (a number)') from None
    p = series_points(path, args.metric, args.split, args.radius)[-1]   # the run's last evaluation
    pts.append(dict(p, x=x))
  line_png([(args.name, pts)], args.out, f'{args.metric} against history tokens per frame '
           f'(whiskers: 95% interval)', 'history tokens per frame (log scale)', args.metric, log_x=True)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog='python -m experiments.plots', description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  sub = p.add_subparsers(dest='figure', required=True)
  bl = sub.add_parser('by-length', help='SR by start-goal geodesic, several policies')
  bl.add_argument('results', nargs='+', metavar='LABEL=PATH', help='a policy label and its results.json')
  bl.add_argument('--out', required=True, help='PNG to write')
  bl.add_argument('--split', default='val_unseen')
  bl.add_argument('--radius', type=float, default=1.0, help='success radius (m)')
  for name, hlp in (('by-step', 'a metric against training steps, several runs'),
                    ('tokens', 'a metric against history tokens per frame')):
    sp = sub.add_parser(name, help=hlp)
    sp.add_argument('series', nargs='+', metavar='LABEL=PATH',
                    help='a label and a log.jsonl or results.json' if name == 'by-step' else
                    'tokens per frame and that run\'s log.jsonl (its last evaluation) or results.json')
    sp.add_argument('--out', required=True, help='PNG to write')
    sp.add_argument('--metric', default='sr', choices=sorted(_COUNT))
    sp.add_argument('--split', default='val_unseen', help='of a results.json')
    sp.add_argument('--radius', type=float, default=1.0, help='success radius (m) of a results.json')
    if name == 'by-step':
      sp.add_argument('--level', nargs='*', default=[], metavar='LABEL=PATH',
                      help='a baseline\'s results.json, drawn as a horizontal line')
    else:
      sp.add_argument('--name', default='NaVid-JAX', help='the series\' legend')
  args = p.parse_args(argv)
  draw = {'by-length': _by_length, 'by-step': _by_step, 'tokens': _tokens}[args.figure]
  try:
    draw(args)
  except (OSError, ValueError, KeyError) as e:
    print(f'plots: {e}', file=sys.stderr)
    return 2
  print(f'wrote {args.out}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
