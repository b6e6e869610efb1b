"""An agent's evaluation against the expert's on the same episodes
(`python -m experiments.route_compare`).

Both are `python -m experiments.evaluate` output directories (their `episodes.jsonl`); the
episodes they share (same split, index and instruction) are compared, per split:

- the first executed primitive, the agent's against the expert's (forward / left / right /
  stop counts, the share that agree, and the agent's answer where the expert turns left or
  right): does the agent read from its first frame which way the route leaves?
- the agent's track against the expert's: the share of episodes in which the agent goes more
  than `--off-route` metres from the expert's track, how much of that track (its share, by
  the nearest point) it covered before it first did, and of the failures, how many never
  left the route and how many of those stopped short on it (ended before 90% of the route):
  a stop problem, not a way-finding one.
- where the agent first left the route, in executed primitives (the median), and with
  `--window N` (the model's `history_capacity`) how many left it only after more than N
  primitives, when the first frames had already left the agent's history window.

  python -m experiments.route_compare --agent runs/eval_h8k --expert runs/eval_expert_s0 \\
      [--radius 1.0] [--off-route 1.0] [--window 16] [--out FILE.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from experiments.compare_evals import read_episodes
from navid_jax import actions

NAMES = {actions.STOP: 'stop', actions.FORWARD: 'forward', actions.LEFT: 'left', actions.RIGHT: 'right'}
SHORT_OF = 0.9   # a stop before this share of the expert's track is a stop short


def _first(rec: dict) -> int:
  return int(rec['primitives'][0]) if rec['primitives'] else actions.STOP


def _dense(track: np.ndarray, per_segment: int = 5) -> np.ndarray:
  """The polyline of a track's x, y positions with `per_segment` points per segment."""
  xy = np.asarray(track, np.float64)[:, :2]
  if len(xy) == 1:
    return xy
  parts = [np.linspace(xy[i], xy[i + 1], per_segment, endpoint=False) for i in range(len(xy) - 1)]
  return np.concatenate(parts + [xy[-1:]])


def route_progress(agent_track, expert_track, off_route: float) -> tuple[bool, float, float, int]:
  """(left the route, share of the expert's track covered before first leaving it, share at
  the agent's last position, the index of the first position off it, -1 if none): each agent
  position is matched to its nearest point of the expert's track; leaving it is being more
  than `off_route` metres from every point. Position i of a track is where the robot was after
  i executed primitives."""
  ref = _dense(expert_track)
  d = np.linalg.norm(np.asarray(agent_track, np.float64)[:, None, :2] - ref[None], axis=-1)
  near, along = d.min(1), d.argmin(1) / max(len(ref) - 1, 1)
  off = np.nonzero(near > off_route)[0]
  before = along[:off[0]] if len(off) else along
  return (bool(len(off)), float(before.max()) if len(before) else 0.0, float(along[-1]),
          int(off[0]) if len(off) else -1)


def compare_split(agent: dict[str, dict], expert: dict[str, dict], ids: list[str], radius: str,
                  off_route: float, window: int | None = None) -> dict:
  """The first-primitive table and the route figures of one split's shared episodes."""
  succ = np.array([agent[k]['metrics'][radius]['success'] for k in ids], bool)
  fe, fa = np.array([_first(expert[k]) for k in ids]), np.array([_first(agent[k]) for k in ids])
  first = dict(expert={n: int((fe == p).sum()) for p, n in NAMES.items()},
               agent={n: int((fa == p).sum()) for p, n in NAMES.items()},
               same=float(np.mean(fe == fa)),
               **{f'expert_{s}': {n: int(((fe == ps) & (fa == p)).sum()) for p, n in NAMES.items()}
                  for ps, s in ((actions.LEFT, 'left'), (actions.RIGHT, 'right'))})
  prog = [route_progress(agent[k]['track'], expert[k]['track'], off_route) for k in ids]
  left = np.array([p[0] for p in prog]); covered = np.array([p[1] for p in prog])
  end = np.array([p[2] for p in prog])
  at = np.array([p[3] for p in prog])[left]
  on_route_fail = ~left & ~succ
  fails = covered[~succ]
  return dict(episodes=len(ids), sr=float(succ.mean()), first=first,
              left_route=float(left.mean()),
              left_at_median=float(np.median(at)) if at.size else float('nan'),
              left_after_window=None if window is None else int((at > window).sum()),
              covered_median_failures=float(np.median(fails)) if fails.size else float('nan'),
              failures=int((~succ).sum()), failures_on_route=int(on_route_fail.sum()),
              stopped_short_on_route=int((on_route_fail & (end < SHORT_OF)).sum()))


def compare(agent_dir: str, expert_dir: str, radius: float = 1.0, off_route: float = 1.0,
            window: int | None = None) -> dict:
  """Per split: `compare_split` of the episodes both evaluations hold (same instruction)."""
  agent, expert = read_episodes(agent_dir), read_episodes(expert_dir)
  r = str(float(radius))
  shared = [k for k in agent if k in expert]
  if not shared:
    raise ValueError(f'{agent_dir!r} and {expert_dir!r} share no episode (episode_id): evaluate both on the '
                     'same split, episodes and seed')
  for k in shared:
    if agent[k]['instruction'] != expert[k]['instruction']:
      raise ValueError(f'episode {k}: the two evaluations read different instructions (other seeds or '
                       f'sim presets?): {agent[k]["instruction"]!r} against {expert[k]["instruction"]!r}')
    if r not in agent[k]['metrics']:
      raise ValueError(f'--radius {radius}: the agent evaluation has radii {sorted(agent[k]["metrics"])}')
  if window is not None and window < 1:
    raise ValueError(f'--window {window}: expected a history capacity >= 1 (frames)')
  splits = sorted({agent[k]['split'] for k in shared})
  return dict(agent=os.path.abspath(agent_dir), expert=os.path.abspath(expert_dir), radius=float(radius),
              off_route=float(off_route), window=window,
              splits={s: compare_split(agent, expert, [k for k in shared if agent[k]['split'] == s], r, off_route,
                                       window)
                      for s in splits})


def format_report(res: dict) -> str:
  lines = [f"| split | episodes | SR | first: expert F/L/R | agent F/L/R | same | expert L: agent L/R | "
           f"expert R: agent L/R | left route (> {res['off_route']:g} m) | covered (failures, median) | "
           f"failures on route / stopped short | left at (primitives, median) |"
           + (f" left after {res['window']} |" if res.get('window') else ''),
           '|' + '---|' * (13 if res.get('window') else 12)]
  for s, v in res['splits'].items():
    f = v['first']
    flr = lambda d: f"{d['forward']} / {d['left']} / {d['right']}"
    lines.append(f"| {s} | {v['episodes']} | {100 * v['sr']:.1f}% | {flr(f['expert'])} | {flr(f['agent'])} | "
                 f"{100 * f['same']:.1f}% | {f['expert_left']['left']} / {f['expert_left']['right']} | "
                 f"{f['expert_right']['left']} / {f['expert_right']['right']} | {100 * v['left_route']:.1f}% | "
                 f"{v['covered_median_failures']:.2f} | {v['failures_on_route']} / {v['stopped_short_on_route']} "
                 f"(of {v['failures']}) | {v['left_at_median']:g} |"
                 + (f" {v['left_after_window']} of {round(v['left_route'] * v['episodes'])} |"
                    if res.get('window') else ''))
  return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog='python -m experiments.route_compare', description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--agent', required=True, help="the agent's evaluation directory")
  p.add_argument('--expert', required=True, help="the expert's (evaluate --baseline expert), same episodes")
  p.add_argument('--radius', type=float, default=1.0, help='success radius of the SR column (m)')
  p.add_argument('--off-route', type=float, default=1.0, help='metres from the expert track that count as off it')
  p.add_argument('--window', type=int, default=None,
                 help="the agent's history capacity (frames): count the departures after that many primitives")
  p.add_argument('--out', default=None, help='write the figures as JSON here')
  a = p.parse_args(argv)
  if a.off_route <= 0:
    p.error(f'--off-route {a.off_route}: expected a distance > 0')
  try:
    res = compare(a.agent, a.expert, a.radius, a.off_route, a.window)
  except (FileNotFoundError, ValueError) as e:
    print(f'route_compare: {e}', file=sys.stderr)
    return 2
  print(format_report(res))
  if a.out:
    tmp = a.out + '.tmp'
    with open(tmp, 'w', encoding='utf-8') as f:
      json.dump(res, f, indent=1)
    os.replace(tmp, a.out)
  return 0


if __name__ == '__main__':
  sys.exit(main())
