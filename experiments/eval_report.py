"""What `experiments.evaluation.run_evaluation` writes: results.md (`markdown_table`),
results.json, episodes.jsonl, report.html, and media/ (a GIF of the agent's view and a
top-down map per shown episode), each file written atomically."""
from __future__ import annotations

import json
import math
import os
from typing import Callable

import jax
import numpy as np

from experiments import summaries as summaries_lib
from sim.config import SimConfig


def rkey(r: float) -> str:
  """Dict key of a success radius: 1.0 -> '1.0'."""
  return f'{float(r):.1f}'


COLUMNS = (('TL', 'tl', 1), ('NE', 'ne', 1), ('OS', 'oracle_success', 100), ('SR', 'success', 100),
           ('SPL', 'spl', 100), ('nDTW', 'ndtw', 100), ('SDTW', 'sdtw', 100))


def markdown_table(results: dict) -> str:
  """One markdown table: a row per split and radius (TL, NE in m; the rest in %)."""
  head = ('| split | radius (m) | episodes | ' + ' | '.join(c[0] for c in COLUMNS)
          + ' | SR 95% CI | valid actions (%) | s/step |')
  lines = [f'# {results["policy"]} ({results["kind"]}), seed {results["seed"]}, step cap {results["max_steps"]}',
           '', head, '|' + ' --- |' * (head.count('|') - 1)]
  for s, summ in results['splits'].items():
    for r, a in summ['radius'].items():
      cells = [f'{a[k] * f:.2f}' if f == 1 else f'{a[k] * f:.1f}' for _, k, f in COLUMNS]
      lines.append(f'| {s} | {r} | {a["episodes"]} | ' + ' | '.join(cells) + f' | {_ci(a.get("success_ci95"))}'
                   + f' | {100 * summ["valid_action_share"]:.1f} | {summ["sec_per_episode_step"]:.2e} |')
  lines += _length_section(results) + _behaviour_section(results)
  lines += ['', 's/step: wall time of the compiled batched rollout / (step cap x episodes), '
            'compile excluded; valid actions: share of agent answers that parse (greedy decoding; '
            '100% by construction for candidate scoring and the baselines).']
  lines += summaries_lib.markdown_section(results)
  return '\n'.join(lines) + '\n'


def _behaviour_section(results: dict) -> list[str]:
  """What the policy did: executed primitive shares, and for agents the share of queries
  whose answer began with the primitive executed just before (copying its last action)."""
  out = []
  for s, summ in results['splits'].items():
    shares = summ.get('primitive_shares')
    if not shares:
      continue
    line = f'- {s}: executed ' + ', '.join(f'{k} {100 * v:.1f}%' for k, v in shares.items())
    if summ.get('repeat_share') is not None:
      line += f'; queries that repeat the last primitive {100 * summ["repeat_share"]:.1f}%'
    out.append(line)
  return ['', 'What the policy did:', ''] + out if out else []


def length_bin_label(b: dict) -> str:
  """'4-6 m', or '>= 10 m' for the open last bin (hi None; files of the eighth session's
  first runs wrote 1e9 there)."""
  if b.get('hi') is None or b['hi'] >= 1e8:
    return f'>= {b["lo"]:g} m'
  return f'{b["lo"]:g}-{b["hi"]:g} m'


def _ci(ci) -> str:
  return '-' if not ci or math.isnan(ci[0]) else f'[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]'


def _length_section(results: dict) -> list[str]:
  """SR by the start -> goal geodesic at the first radius (the paper's long-horizon view)."""
  splits = {s: summ['by_length'] for s, summ in results['splits'].items() if summ.get('by_length')}
  if not splits:
    return []
  first = next(iter(splits.values()))
  r = next(iter(first))
  head = f'| split (radius {r} m) | ' + ' | '.join(length_bin_label(b) for b in first[r]) + ' |'
  lines = ['', 'SR (%) by start-goal geodesic, [95% Wilson interval] (episodes):', '', head,
           '|' + ' --- |' * (head.count('|') - 1)]
  for s, per in splits.items():
    cells = [f'{100 * b["success"]:.1f} {_ci(b["success_ci95"])} ({b["episodes"]})' if b['episodes'] else '- (0)'
             for b in per[r]]
    lines.append(f'| {s} | ' + ' | '.join(cells) + ' |')
  return lines


def _gif(frames_THW3: np.ndarray, instruction: str, labels: list[str], path: str) -> None:
  """The agent's view upscaled (nearest) to >= 256 px, step and action above it, the
  instruction below, one GIF frame per step (PIL default font)."""
  import textwrap
  from PIL import Image, ImageDraw, ImageFont  # pillow only where media are written
  font = ImageFont.load_default()
  h = frames_THW3.shape[1]
  size = h * max(1, -(-256 // h))
  lines = textwrap.wrap(instruction, width=max(20, size // 6))[:10]
  top, bottom = 18, 12 * len(lines) + 8
  imgs = []
  for t, label in enumerate(labels):
    canvas = Image.new('RGB', (size, top + size + bottom), (0, 0, 0))
    canvas.paste(Image.fromarray(frames_THW3[t]).resize((size, size), Image.NEAREST), (0, top))
    d = ImageDraw.Draw(canvas)
    d.text((4, 3), f'{t:3d}: {label}', fill=(255, 230, 0), font=font)
    for i, line in enumerate(lines):
      d.text((4, top + size + 4 + 12 * i), line, fill=(255, 255, 255), font=font)
    imgs.append(canvas)
  _write_atomic(path, lambda tmp: imgs[0].save(tmp, format='GIF', save_all=True, append_images=imgs[1:],
                                                duration=150, loop=0))


def _map(scene, ep, rec: dict, scfg: SimConfig, path: str, radius: float, px_per_m: float = 40.0) -> None:
  """Top-down map (sim.scenes.topdown_image): reference path magenta, agent track cyan,
  start green, goal red with the success circle of `radius` m."""
  from PIL import Image, ImageDraw
  from sim import scenes as scenes_lib
  ref = np.concatenate([np.asarray(ep.start)[None, :2], np.asarray(ep.waypoints)[:int(ep.n_waypoints)]], 0)
  img = Image.fromarray(scenes_lib.topdown_image(scene, scfg, px_per_m, tracks=[ref, np.asarray(rec['track'])]))
  d = ImageDraw.Draw(img)
  n = img.size[1]
  to_px = lambda p: (float(p[0]) * px_per_m, n - float(p[1]) * px_per_m)
  (sx, sy), (gx, gy) = to_px(ep.start), to_px(ep.goal)
  d.ellipse([sx - 6, sy - 6, sx + 6, sy + 6], fill=(0, 220, 0))
  d.ellipse([gx - 6, gy - 6, gx + 6, gy + 6], fill=(230, 0, 0))
  r = radius * px_per_m
  d.ellipse([gx - r, gy - r, gx + r, gy + r], outline=(230, 0, 0), width=1)
  d.text((4, 4), 'start green, goal red, reference magenta, agent cyan', fill=(255, 255, 255))
  _write_atomic(path, lambda tmp: img.save(tmp, format='PNG'))


def write_media(scfg: SimConfig, res: dict, out_dir: str, videos: int,
                labels_of: Callable[[dict, int], list[str]], radius: float) -> list[dict]:
  """GIF + map PNG of the first `videos` episodes of a split (`evaluation.evaluate_split`'s
  result; they all lie in the first batch) under out_dir/media, `labels_of(out, b)` the
  per-step captions, `radius` the success circle drawn; returns their entries for the
  report (relative paths)."""
  if videos <= 0:
    return []
  os.makedirs(os.path.join(out_dir, 'media'), exist_ok=True)
  _, w, out, keep = res['outs'][0]
  entries = []
  for b in range(min(videos, keep, res['frames'].shape[0])):
    rec = res['records'][b]
    stem = f'media/{rec["split"]}_{rec["index"]:05d}'
    labels = labels_of(out, b)
    _gif(res['frames'][b][:len(labels)], rec['instruction'], labels, os.path.join(out_dir, stem + '.gif'))
    pick = lambda tree: jax.tree.map(lambda x: np.asarray(x)[b], tree)
    _map(pick(w.scenes), pick(w.episodes), rec, scfg, os.path.join(out_dir, stem + '_map.png'), radius)
    entries.append(dict(episode_id=rec['episode_id'], gif=stem + '.gif', map=stem + '_map.png',
                        instruction=rec['instruction'], metrics=rec['metrics'], steps=rec['steps']))
  return entries


def _html(results: dict, media: dict, radius: float) -> str:
  import html
  esc = html.escape
  rows = []
  for s, summ in results['splits'].items():
    for r, a in summ['radius'].items():
      cells = ''.join(f'<td>{a[k] * f:.2f}</td>' if f == 1 else f'<td>{a[k] * f:.1f}</td>' for _, k, f in COLUMNS)
      rows.append(f'<tr><td>{esc(s)}</td><td>{r}</td><td>{a["episodes"]}</td>{cells}'
                  f'<td>{100 * summ["valid_action_share"]:.1f}</td><td>{summ["sec_per_episode_step"]:.2e}</td></tr>')
  head = ''.join(f'<th>{c[0]}</th>' for c in COLUMNS)
  parts = [f'<!doctype html><html><head><meta charset="utf-8"><title>NaVid-JAX evaluation: {esc(results["policy"])}'
           '</title><style>body{font-family:sans-serif}td,th{border:1px solid #999;padding:2px 6px}'
           'table{border-collapse:collapse}.ep{display:inline-block;vertical-align:top;width:560px;margin:8px}'
           '</style></head><body>', f'<h1>{esc(results["policy"])} ({esc(results["kind"])})</h1>',
           f'<p>seed {results["seed"]}, {results["episodes"]} episodes per split, step cap {results["max_steps"]}; '
           f'source {esc(str(results["source"]))}. Files: <a href="results.json">results.json</a>, '
           '<a href="results.md">results.md</a>, <a href="episodes.jsonl">episodes.jsonl</a>.</p>',
           f'<table><tr><th>split</th><th>radius (m)</th><th>episodes</th>{head}<th>valid actions (%)</th>'
           f'<th>s/step</th></tr>{"".join(rows)}</table>']
  for s, entries in media.items():
    if entries:
      parts.append(f'<h2>{esc(s)}</h2>')
    for e in entries:
      m = e['metrics'][rkey(radius)]
      parts.append(f'<div class="ep"><b>{esc(e["episode_id"])}</b>: SR {m["success"]:.0f}, SPL {m["spl"]:.2f}, '
                   f'NE {m["ne"]:.2f} m, {e["steps"]} steps<br><i>{esc(e["instruction"])}</i><br>'
                   f'<img src="{e["gif"]}" width="256"> <img src="{e["map"]}" width="280"></div>')
  parts += summaries_lib.html_section(results)
  return '\n'.join(parts) + '\n</body></html>\n'


def _write_atomic(path: str, write: Callable[[str], None]) -> None:
  """write(tmp) then rename over path: a reader sees the old file or the whole new one."""
  tmp = f'{path}.tmp-{os.getpid()}'
  try:
    write(tmp)
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


def _write_text(path: str, text: str) -> None:
  def write(tmp):
    with open(tmp, 'w', encoding='utf-8') as f:
      f.write(text)
  _write_atomic(path, write)


def write_results(out_dir: str, results: dict, records: list[dict], media: dict, radius: float = 1.0) -> None:
  """results.json, results.md, episodes.jsonl and report.html under out_dir (each
  atomically); the report's episode lines give the metrics at `radius`."""
  _write_text(os.path.join(out_dir, 'results.json'), json.dumps(results, indent=1))
  _write_text(os.path.join(out_dir, 'results.md'), markdown_table(results))
  _write_text(os.path.join(out_dir, 'episodes.jsonl'), ''.join(json.dumps(r) + '\n' for r in records))
  _write_text(os.path.join(out_dir, 'report.html'), _html(results, media, radius))
