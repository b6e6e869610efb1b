"""DAgger on a trained run: `python -m experiments.dagger [--preset tiny] [--run-dir DIR]
[--rounds N] [--episodes-per-round N] [--beta 0.75] [--beta-decay 0.5] [--steps-per-round N]
[--set section.field=value ...]`.

Train first (`python -m experiments.train` on the same run directory); each round adds
expert-labelled samples from the agent's own visits, trains on, and evaluates. Resumable.
"""
from __future__ import annotations

import argparse
import sys

from experiments import dagger_loop, enable_compile_cache, train


def main(argv: list[str]) -> None:
  p = argparse.ArgumentParser(prog='python -m experiments.dagger', description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  d = dagger_loop.DaggerConfig()
  p.add_argument('--rounds', type=int, default=d.rounds)
  p.add_argument('--episodes-per-round', type=int, default=d.episodes_per_round)
  p.add_argument('--beta', type=float, default=d.beta)
  p.add_argument('--beta-decay', type=float, default=d.beta_decay)
  p.add_argument('--steps-per-round', type=int, default=d.steps_per_round)
  a, rest = p.parse_known_args(argv)
  job = train.parse(rest)
  enable_compile_cache()
  dc = dagger_loop.DaggerConfig(a.rounds, a.episodes_per_round, a.beta, a.beta_decay, a.steps_per_round)
  try:
    records = dagger_loop.run(job, dc, log=lambda s: print(s, flush=True))
  except FileNotFoundError as e:
    raise SystemExit(f'error: {e}') from None
  print(dagger_loop.format_table(records))


if __name__ == '__main__':
  main(sys.argv[1:])
