"""DAgger collection benchmark (issue 7): `python -m experiments.bench dagger [flags]`.

What is timed: `pipeline.rollout_agent`, the DAgger round's collector, on B train-split
worlds at once: one jitted `lax.scan` of `--max-steps` steps of the incremental agent
(candidate scoring) with the vmapped env, the expert's action executed with probability
`--beta` at each query and every state labelled with the expert's merged action (its
look-ahead steps included), then the frames and labels copied to the host, as a round
stores them. Worlds and agent are built untimed; the first call (compile + run) is
reported apart (`first_call_s`), then the median wall time of `--iters` calls.

  query_steps_per_s  labelled query states (queried and live) / wall
  env_steps_per_s    live primitive steps / wall
  episodes_per_s     B / wall (the scan always runs max_steps; episodes that have not
                     stopped by then are cut there, `finished` is the share that stopped)

Weights: random (`--dtype`, bf16 on a GPU) unless `--run-dir` names a trained NaVid run
(its latest checkpoint and tokenizer). Random weights answer much the same at every query,
often stop, so by default the expert drives them (beta 1): episodes keep their real
lengths, and the agent's forward still runs at every query (its answer is computed, then
overridden), so the cost per query is DAgger's at any beta. Defaults: on a GPU the `small` agent, 64 px
(`small` sim), B in 256 1024, 100 steps; elsewhere `tiny` (32 px), B = 4, 24 steps.
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from typing import Any

import jax
import numpy as np

from experiments import pipeline, training
from navid_jax import agent as agent_lib
from navid_jax import data, train_state
from navid_jax.bench_navid import bench_tokenizer, random_navid_params
from navid_jax.config import PRESETS, NaVidConfig, override
from sim.config import get_sim_config

COLS = ('preset', 'px', 'batch', 'max_steps', 'beta', 'first_call_s', 'wall_s', 'query_steps_per_s',
        'env_steps_per_s', 'episodes_per_s', 'queries', 'env_steps', 'finished', 'mean_len', 'error')


def parse_args(argv: list[str] | None) -> argparse.Namespace:
  gpu = jax.devices()[0].platform == 'gpu'
  ap = argparse.ArgumentParser(prog='python -m experiments.bench dagger', description=__doc__.split('\n')[0])
  ap.add_argument('--preset', default='small' if gpu else 'tiny', choices=sorted(training.RUN_PRESETS),
                  help='agent preset (and, by training.SIM_PRESET, the sim preset)')
  ap.add_argument('--set', nargs='*', default=[], help="agent config overrides, 'a.b=value'")
  ap.add_argument('--batches', type=int, nargs='+', default=[256, 1024] if gpu else [4],
                  help='parallel episodes')
  ap.add_argument('--max-steps', type=int, default=100 if gpu else 24, help='scan length (step cap)')
  ap.add_argument('--beta', type=float, default=None,
                  help="expert's share at queries; default 0.75 (VLN-CE round 1) with --run-dir, 1.0 with "
                       "random weights (which stop at once; the agent still scores every query)")
  ap.add_argument('--iters', type=int, default=1, help='timed calls after the first')
  ap.add_argument('--dtype', default='bfloat16' if gpu else None, choices=['float32', 'bfloat16'],
                  help="compute and weight dtype (default: bf16 on a GPU, else the preset's)")
  ap.add_argument('--run-dir', default=None, help='a trained NaVid run: its latest checkpoint instead of random weights')
  ap.add_argument('--seed', type=int, default=0)
  ap.add_argument('--out', default='bench_dagger.json')
  a = ap.parse_args(argv)
  if a.beta is None:
    a.beta = 0.75 if a.run_dir else 1.0
  if min(a.batches) < 1 or a.max_steps < 1 or a.iters < 1 or not 0 <= a.beta <= 1:
    ap.error(f'need --batches >= 1, --max-steps >= 1, --iters >= 1, --beta in [0, 1]; got {a.batches}, '
             f'{a.max_steps}, {a.iters}, {a.beta}')
  return a


def load(args) -> tuple[NaVidConfig, Any, Any, str]:
  """(agent config, params, tokenizer, where the weights come from)."""
  if args.run_dir:
    step = train_state.all_steps(args.run_dir)
    if not step:
      raise SystemExit(f'error: no committed checkpoint in {args.run_dir!r}; expected a NaVid training run')
    cfg, tcfg = train_state.load_run_config(args.run_dir, step[-1])
    state, _ = train_state.restore(args.run_dir, step[-1], train_state.abstract_train_state(cfg, tcfg))
    return cfg, jax.device_put(state.params), train_state.load_tokenizer(args.run_dir, step[-1]), \
        f'{args.run_dir}@{step[-1]}'
  cfg = override(PRESETS[args.preset], args.set)
  if args.dtype:
    cfg = dataclasses.replace(cfg, dtype=args.dtype)
  params = random_navid_params(cfg, jax.random.key(args.seed), cfg.dtype)
  return cfg, params, bench_tokenizer(cfg.llm.vocab_size), f'random {cfg.dtype}'


def counts(out: dict) -> dict:
  """Work done by one rollout_agent output: queries, live env steps, finished episodes."""
  valid = np.asarray(out['valid'])
  length = valid.sum(1)
  return dict(queries=int(np.asarray(out['queried']).sum()), env_steps=int(valid.sum()),
              finished=float(np.mean(~valid[:, -1])), mean_len=float(length.mean()))


def bench_batch(ag, params, w: pipeline.Worlds, scfg, beta: float, iters: int, seed: int) -> dict:
  key = jax.random.key(seed)
  t0 = time.perf_counter()
  out = pipeline.rollout_agent(ag, params, w, scfg, key, beta)
  first = time.perf_counter() - t0
  walls = []
  for i in range(iters):
    t0 = time.perf_counter()
    again = pipeline.rollout_agent(ag, params, w, scfg, key, beta)
    walls.append(time.perf_counter() - t0)
  np.testing.assert_array_equal(again['primitives'], out['primitives'])  # same inputs, same rollout
  c, wall = counts(out), statistics.median(walls)
  b = len(w.texts)
  return dict(first_call_s=first, wall_s=wall, query_steps_per_s=c['queries'] / wall,
              env_steps_per_s=c['env_steps'] / wall, episodes_per_s=b / wall, **c)


def _cell(v: Any) -> str:
  if isinstance(v, float):
    return f'{v:,.1f}' if v >= 10 else f'{v:.3f}'
  return '' if v is None else str(v)[:60]


def format_table(rows: list[dict]) -> str:
  cols = [c for c in COLS if any(c in r for r in rows)]
  cells = [[_cell(r.get(c)) for c in cols] for r in rows]
  widths = [max([len(c)] + [len(x[i]) for x in cells]) for i, c in enumerate(cols)]
  line = lambda xs: '  '.join(x.ljust(w) for x, w in zip(xs, widths)).rstrip()
  return '\n'.join([line(cols), line(['-' * w for w in widths])] + [line(x) for x in cells])


def main(argv: list[str] | None = None) -> dict:
  """Prints the table, writes --out (after every row), returns the result dict."""
  args = parse_args(argv)
  dev = jax.devices()[0]
  device = f'{dev.platform}:{dev.device_kind}'
  print(f'device: {device}  (jax {jax.__version__})', flush=True)
  cfg, params, tok, weights = load(args)
  scfg = get_sim_config(training.SIM_PRESET[args.preset], max_steps=args.max_steps)
  if scfg.image_size != cfg.vision.image_size:
    raise SystemExit(f'error: sim preset renders {scfg.image_size} px, the agent expects {cfg.vision.image_size} px')
  ag = agent_lib.Agent(cfg, tok, agent_lib.AgentConfig(max_steps=scfg.max_steps))
  t0 = time.perf_counter()
  w_all = pipeline.worlds('train', list(range(max(args.batches))), scfg, args.seed)
  print(f'{max(args.batches)} train worlds built in {time.perf_counter() - t0:.1f}s (untimed); weights: {weights}',
        flush=True)
  result = dict(device=device, jax=jax.__version__, weights=weights, args=vars(args), rows=[])
  for b in args.batches:
    w = pipeline.Worlds(jax.tree.map(lambda x: x[:b], w_all.scenes), jax.tree.map(lambda x: x[:b], w_all.episodes),
                        w_all.texts[:b], w_all.qa[:b])
    row = dict(preset=args.preset, px=scfg.image_size, batch=b, max_steps=scfg.max_steps, beta=args.beta)
    try:
      row.update(bench_batch(ag, params, w, scfg, args.beta, args.iters, args.seed))
    except Exception as e:  # noqa: BLE001  (an OOM at one size still leaves the others)
      row['error'] = f'{type(e).__name__}: {str(e)[:200]}'
    result['rows'].append(row)
    print('  '.join(f'{c}={_cell(row[c])}' for c in COLS if c in row), flush=True)
    data.write_json_atomic(args.out, result, indent=1, default=str)
  print(f'\ndevice: {device}; DAgger collection (pipeline.rollout_agent: agent + env + expert labels, frames '
        f'to the host); weights {weights}')
  print(format_table(result['rows']))
  print(f'wrote {args.out}')
  return result


if __name__ == '__main__':
  import sys
  main(sys.argv[1:])
