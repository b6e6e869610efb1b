"""Two evaluations of the same episodes, compared episode by episode: `python -m
experiments.compare_evals A B [--radius 1.0] [--out F.json]`.

A and B are output directories of `python -m experiments.evaluate` (their episodes.jsonl),
for example one agent with its own instructions and with `--instruction other`, or two
checkpoints. For every split the two share, on the episodes both ran (matched by
episode_id): SR of each, how many episodes only A or only B solved, the exact two-sided
sign test on those discordant pairs (McNemar's exact test: the chance of a split at least
as uneven if A and B were equally good), and the mean nDTW of each. A paired test sees
differences that two separate Wilson intervals of 200 episodes hide. Host only.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys


def read_episodes(out_dir: str) -> dict[str, dict]:
  """episode_id -> record of an evaluation's episodes.jsonl; errors name the path."""
  path = os.path.join(os.fspath(out_dir), 'episodes.jsonl')
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{path!r} does not exist: expected the output directory of '
                            f'python -m experiments.evaluate')
  recs = {}
  with open(path, encoding='utf-8') as f:
    for n, line in enumerate(f, 1):
      if not line.strip():
        continue
      try:
        r = json.loads(line)
        recs[r['episode_id']] = r
      except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f'{path!r} line {n}: not an episode record ({e})') from None
  return recs


def sign_test(only_a: int, only_b: int) -> float:
  """Exact two-sided sign test of only_a against only_b discordant pairs (1.0 if none)."""
  n, k = only_a + only_b, min(only_a, only_b)
  if n == 0:
    return 1.0
  return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n)


def compare(a: dict[str, dict], b: dict[str, dict], radius: str = '1.0') -> list[dict]:
  """One row per split with episodes in both (see the module doc); records whose sampled
  episode failed (`error`) in either run are left out."""
  rows = []
  splits = sorted({r['split'] for r in a.values()} & {r['split'] for r in b.values()})
  for split in splits:
    ids = sorted(k for k, r in a.items() if r['split'] == split and k in b
                 and not r.get('error') and not b[k].get('error'))
    if not ids:
      continue
    try:
      ma = [a[k]['metrics'][radius] for k in ids]
      mb = [b[k]['metrics'][radius] for k in ids]
    except KeyError:
      raise ValueError(f'success radius {radius!r} not in the records; they have '
                       f'{sorted(a[ids[0]]["metrics"])}') from None
    sa, sb = [bool(m['success']) for m in ma], [bool(m['success']) for m in mb]
    only_a = sum(x and not y for x, y in zip(sa, sb))
    only_b = sum(y and not x for x, y in zip(sa, sb))
    rows.append(dict(split=split, episodes=len(ids), sr_a=sum(sa) / len(ids), sr_b=sum(sb) / len(ids),
                     both=sum(x and y for x, y in zip(sa, sb)), only_a=only_a, only_b=only_b,
                     p_sign=sign_test(only_a, only_b),
                     ndtw_a=sum(m['ndtw'] for m in ma) / len(ids), ndtw_b=sum(m['ndtw'] for m in mb) / len(ids)))
  if not rows:
    raise ValueError('the two evaluations share no episode (episode_id) of any split')
  return rows


def markdown(rows: list[dict], name_a: str, name_b: str) -> str:
  head = (f'| split | episodes | SR A (%) | SR B (%) | both | only A | only B | p (sign) | nDTW A (%) | nDTW B (%) |\n'
          f'|---|---|---|---|---|---|---|---|---|---|\n')
  body = ''.join(f'| {r["split"]} | {r["episodes"]} | {100 * r["sr_a"]:.1f} | {100 * r["sr_b"]:.1f} | {r["both"]} '
                 f'| {r["only_a"]} | {r["only_b"]} | {r["p_sign"]:.3f} | {100 * r["ndtw_a"]:.1f} '
                 f'| {100 * r["ndtw_b"]:.1f} |\n' for r in rows)
  return f'A = {name_a}\nB = {name_b}\n\n' + head + body


def main(argv: list[str]) -> int:
  p = argparse.ArgumentParser(prog='python -m experiments.compare_evals', description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('a', help='output directory of python -m experiments.evaluate')
  p.add_argument('b', help='another one, of the same episodes')
  p.add_argument('--radius', default='1.0', help='success radius of the records (m), as in results.json')
  p.add_argument('--out', default=None, help='write the rows as JSON here too')
  args = p.parse_args(argv)
  try:
    rows = compare(read_episodes(args.a), read_episodes(args.b), args.radius)
  except (FileNotFoundError, ValueError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  print(markdown(rows, args.a, args.b))
  if args.out:
    tmp = args.out + '.tmp'
    with open(tmp, 'w', encoding='utf-8') as f:
      json.dump(dict(a=args.a, b=args.b, radius=args.radius, rows=rows), f, indent=1)
    os.replace(tmp, args.out)
  return 0


if __name__ == '__main__':
  sys.exit(main(sys.argv[1:]))
