"""DAgger on a trained run: `python -m experiments.dagger [--preset tiny|small|base] [--run-dir DIR]
[--rounds N] [--episodes-per-round N] [--beta B] [--beta-decay D] [--steps-per-round N]
[--set section.field=value ...]`. The preset sets both the DAgger rounds
(`dagger_loop.DAGGER_PRESETS`; tiny: 2 rounds of 16 episodes, 50 steps each) and the job.

Train first (`python -m experiments.train` on the same run directory); each round adds
expert-labelled samples from the agent's own visits, trains on, and evaluates. Resumable.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys

from experiments import dagger_loop, enable_compile_cache, train


def main(argv: list[str]) -> None:
  p = argparse.ArgumentParser(prog='python -m experiments.dagger', description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--preset', default='tiny', choices=sorted(dagger_loop.DAGGER_PRESETS),
                  help='DAgger and training preset (default tiny; the flags below override it)')
  for name, tp in (('rounds', int), ('episodes-per-round', int), ('beta', float), ('beta-decay', float),
                   ('steps-per-round', int)):
    p.add_argument(f'--{name}', type=tp, default=None)
  a, rest = p.parse_known_args(argv)
  job = train.parse(rest + ['--preset', a.preset])
  enable_compile_cache()
  given = {k: v for k, v in vars(a).items() if k != 'preset' and v is not None}
  dc = dataclasses.replace(dagger_loop.DAGGER_PRESETS[a.preset], **given)
  try:
    records = dagger_loop.run(job, dc, log=lambda s: print(s, flush=True))
  except FileNotFoundError as e:
    raise SystemExit(f'error: {e}') from None
  print(dagger_loop.format_table(records))


if __name__ == '__main__':
  main(sys.argv[1:])
