"""Benchmarks: `python -m experiments.bench {model,sim,agent,train,dagger,serve,memory} [flags]`.

Each prints a table naming the device and writes JSON; the logic lives in the packages.
"""
from __future__ import annotations

import importlib
import sys

_TARGETS = {
    'model': 'navid_jax.bench_model',
    'sim': 'sim.benchmark',
    'agent': 'navid_jax.bench_agent',
    'train': 'navid_jax.bench_train',
    'dagger': 'experiments.bench_dagger',
    'serve': 'experiments.bench_serve',
    'memory': 'navid_jax.bench_memory',
}


def main(argv: list[str]) -> None:
  if not argv or argv[0] not in _TARGETS:
    raise SystemExit(f'usage: python -m experiments.bench {{{",".join(_TARGETS)}}} [flags]; got {argv[:1]}')
  importlib.import_module(_TARGETS[argv[0]]).main(argv[1:])


if __name__ == '__main__':
  main(sys.argv[1:])
