"""Train NaVid from a fresh install: `python -m experiments.train [--preset tiny] [--run-dir DIR]
[--set section.field=value ...]`.

Sections: model (NaVidConfig, e.g. model.llm.depth=4), sim (SimConfig), train (TrainConfig,
e.g. train.total_steps=50), run (RunConfig, e.g. run.train_episodes=64). Started again on the
same run directory it resumes (data collection, then training from the last checkpoint).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys

from experiments import enable_compile_cache, training
from navid_jax.config import override


def fields_help(obj, prefix: str = '') -> list[str]:
  """'section.field = default' for every scalar field of the (nested) job config."""
  out = []
  for f in dataclasses.fields(obj):
    v = getattr(obj, f.name)
    if dataclasses.is_dataclass(v):
      out += fields_help(v, f'{prefix}{f.name}.')
    elif prefix:
      out.append(f'  {prefix}{f.name} = {v!r}')
  return out


def parse(argv: list[str]) -> training.Job:
  epilog = 'settable fields (tiny defaults):\n' + '\n'.join(fields_help(training.make_job('tiny', 'runs/tiny')))
  p = argparse.ArgumentParser(prog='python -m experiments.train', description=__doc__, epilog=epilog,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--preset', default='tiny', choices=sorted(training.RUN_PRESETS))
  p.add_argument('--run-dir', default=None, help='default runs/<preset>')
  p.add_argument('--set', nargs='*', default=[], metavar='SECTION.FIELD=VALUE')
  a = p.parse_args(argv)
  job = training.make_job(a.preset, a.run_dir or f'runs/{a.preset}')
  return override(job, a.set)


def main(argv: list[str]) -> None:
  job = parse(argv)
  enable_compile_cache()
  print(f'NaVid-JAX training: run dir {job.run_dir}', flush=True)
  result = training.run(job, log=lambda s: print(s, flush=True))
  print(training.result_line(result))


if __name__ == '__main__':
  main(sys.argv[1:])
