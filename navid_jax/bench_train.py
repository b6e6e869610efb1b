"""Training throughput benchmark: packed trajectories vs per-sample sequences, with MFU.

`python -m experiments.bench train [flags]` calls `main(argv)`.

Axis legend: B batch rows, F frames, T sequence tokens, D width, L layers, V vocab,
Q query steps of a trajectory.

Synthetic data (no simulator), from `navid_jax.bench_train_data`: per trajectory `--instr-len`
random instruction ids, `--queries` query steps spread evenly over `--traj-len` steps, a random
action answer per query, random uint8 frames.

Modes, same model, same `train_state.jit_train_step` (AdamW, clipping), same state:
  packed      B rows, each one `pack_trajectory` of a whole trajectory (all Q branches),
              frames [B, traj_len]: Q samples per row.
  per_sample  `--sample-batch` rows, each one `build_step` sequence (one query step, its
              whole history laid out again), one sample per row. Query steps are split into
              `--buckets` groups by t; a bucket's batch is padded to its longest step and
              carries frames 0..max t of the bucket (a length-bucketed loader, one compile
              per bucket). Its samples/s is that of a pass over every query step of the
              trajectories: samples / sum over buckets of (bucket samples / rows * step time).
Sequences are padded to a multiple of `--pad-multiple`. Batches are built once on the
host and reused; timing covers the jitted step only (`bench_model.time_fn`). The packed
row's `host_pack_ms` is the host's own share, timed apart: packing its B rows
(`pack_trajectory`) and stacking them (median of 3); training builds the next batch while
the device runs a step, so a host_pack_ms near step_ms means the host bounds the run.

Model FLOPs per step (what is counted), x6 = forward + backward of weight matmuls:
  LLM        6 * (LLM params - input embedding table; lm_head included, it runs on all T)
             * B * T (padded T, as computed); with model.loss_targets = K > 0 the lm_head's
             share counts B * min(K, T) tokens (the head runs on the gathered targets)
  LLM attn   12 * L * B * T^2 * D: QK^T and PV (2 T^2 D each, forward) x3, over the dense
             [T, T] mask; `mfu_useful_pct` counts only the allowed pairs (mask density
             of row 0) instead, `mfu_computed_pct` the pairs the kernels compute (all of
             them on the dense path; the kept key blocks of every query block on the
             block-sparse one, `attention`, `attn_block`, `attn_key_blocks` in the row)
  vision     per frame: 6 * (ViT params - position/class embeddings) * (patches + 1)
             + 12 * Lv * (patches + 1)^2 * Dv; Q-Former 6 * (params - embeddings)
             * (queries + max_instruction_len); projector 6 * params * pooled tokens
             (Q-Former cross-attention K/V over patches and its attention scores omitted)
             + context token 6 * params * patches
MFU = model FLOPs / median step time / the card's matmul rate in the compute dtype (bf16
on a GPU), measured in the same run on an N^3 jnp.matmul (`--peak-n`, 8192 on a GPU; its
fastest call). The summary's `flop_ratio` (per-sample / packed model FLOPs per sample) is
the speedup packing gives at equal MFU: the branches' prompts are not shared, so it grows
with the history (traj_len * Nh, ViT per frame) against the branch (prompt, Nc) length.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import traceback
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from navid_jax import layers, model, profiling, sequence, train_state
from navid_jax.bench_model import time_fn
from navid_jax.bench_train_data import Row, packed_batch, per_sample_batch, synthetic_tokenizer, synthetic_trajectories
from navid_jax.config import PRESETS, NaVidConfig, check_packed_block, override

# ---- FLOPs and the card's rate -----------------------------------------------------------

def _count(tree: Any, skip: tuple[str, ...] = ()) -> int:
  leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
  return int(sum(np.prod(x.shape) for p, x in leaves
                 if not any(s in jax.tree_util.keystr(p) for s in skip)))


def flop_counts(params: model.Params) -> dict[str, int]:
  """Matmul parameter counts per part (the embeddings the FLOP model leaves out removed)."""
  out = dict(llm=_count(params['llm'], ('embed_tokens',)),
             vision=_count(params['vision'], ('position_embedding', 'class_embedding')),
             projector=_count(params['projector']))
  out['qformer'] = _count(params.get('qformer', {}), ('word_embeddings', 'position_embeddings',
                                                      'query_tokens'))
  out['context'] = _count(params.get('context', {}))
  out['lm_head'] = _count(params['llm'].get('lm_head', {}))  # also in 'llm'
  return out


def step_flops(cfg: NaVidConfig, counts: dict[str, int], b: int, t: int, frames: int,
               mask_density: float = 1.0, computed_density: float = 1.0) -> dict[str, float]:
  """Model FLOPs of one training step (forward + backward) by part; see the module doc."""
  c, v = cfg.llm, cfg.vision
  if v.stem != 'patch':
    raise ValueError(f"step_flops counts the patch stem only (vision.stem='patch'), got {v.stem!r}")
  tv = v.num_patches + 1
  llm = 6.0 * counts['llm'] * b * t
  if cfg.loss_targets > 0:  # the head runs on the gathered target tokens only
    llm -= 6.0 * counts['lm_head'] * b * (t - min(cfg.loss_targets, t))
  attn = 12.0 * c.depth * b * t * t * c.width
  per_frame = (6.0 * counts['vision'] * tv + 12.0 * v.depth * tv * tv * v.width
               + 6.0 * counts['projector'] * (cfg.history_grid ** 2 + cfg.current_grid ** 2))
  if cfg.use_context_token:
    per_frame += 6.0 * counts['qformer'] * (cfg.qformer.num_queries + cfg.max_instruction_len)
    per_frame += 6.0 * counts['context'] * v.num_patches
  vision = per_frame * b * frames
  return dict(llm=llm, attn=attn, vision=vision, total=llm + attn + vision,
              useful=llm + attn * mask_density + vision,
              computed=llm + attn * computed_density + vision)


def matmul_rate(n: int, dtype: Any, iters: int = 50, warmup: int = 50) -> dict[str, float]:
  """Measured FLOP/s of an n^3 jnp.matmul in `dtype` on the default device (best of
  `iters` calls after `warmup` untimed ones: a few calls are too short for a GPU to reach
  its clocks: with 2 warm-up calls one H200 read 577 and then 466 TFLOP/s, where
  other H200 runs read 664-675)."""
  ka, kb = jax.random.split(jax.random.key(1))
  a = jax.random.normal(ka, (n, n), jnp.float32).astype(dtype)
  bm = jax.random.normal(kb, (n, n), jnp.float32).astype(dtype)
  f = jax.jit(jnp.matmul)
  tm = time_fn(lambda: f(a, bm), iters, warmup, jax.block_until_ready)
  return dict(n=n, dtype=str(jnp.dtype(dtype)), ms_min=tm['ms_min'], ms_median=tm['ms_median'],
              flops_per_s=2.0 * n ** 3 / (tm['ms_min'] * 1e-3))


def attention_plan(cfg: NaVidConfig, meta: sequence.TokenMeta, frames: int) -> Row:
  """How the forward computes this batch's attention (`model.packed_attention_plan`):
  dense, blocked (the gather) or pallas (the kernels), the block and K, whether the blocks
  hold every allowed pair (else the dense fallback runs), and `computed_density`, the
  fraction of the dense [T, T] pairs the kernels compute."""
  t = int(np.asarray(meta.ids).shape[-1])
  plan = model.packed_attention_plan(cfg, t, frames)
  if plan is None:
    return dict(attention='dense', computed_density=1.0)
  block, kb = plan
  mask = sequence.attention_mask(meta, meta, cfg.history_capacity)
  ok = bool(layers.block_mask(mask, block, kb).ok)
  dens = math.ceil(t / block) * block * kb * block / t ** 2 if ok else 1.0
  name = model.packed_attention_kind(cfg)
  return dict(attention=name if ok else f'{name} (dense fallback)', attn_block=block,
              attn_key_blocks=kb, computed_density=dens)


def mask_density(meta: sequence.TokenMeta, capacity: int) -> float:
  """Fraction of the dense [T, T] pairs of row 0 that the mask allows."""
  row = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], meta)
  return float(jnp.mean(sequence.attention_mask(row, row, capacity)))


# ---- timing -----------------------------------------------------------------------------

def time_steps(step, state, batch, iters: int, warmup: int):
  """time_fn over the donated train step; returns (timing, state, last metrics)."""
  box = {'state': state, 'metrics': None}

  def run():
    box['state'], box['metrics'] = step(box['state'], batch)
    return box['metrics']

  tm = time_fn(run, iters, warmup, jax.block_until_ready)
  return tm, box['state'], box['metrics']


def _row(base: Row, stats: Row, tm: dict, fl: dict, peak: float, metrics: dict) -> Row:
  s = tm['ms_median'] * 1e-3
  return dict(base, **stats, **tm, step_ms=tm['ms_median'],
              samples_per_s=stats['samples_per_step'] / s,
              tokens_per_s=base['batch'] * stats['seq_len'] / s,
              real_tokens_per_s=stats['real_tokens'] / s,
              tflop_per_step=fl['total'] / 1e12, gflop_per_sample=fl['total'] / stats['samples_per_step'] / 1e9,
              attn_flop_share=fl['attn'] / fl['total'],
              mfu_pct=100 * fl['total'] / s / peak, mfu_useful_pct=100 * fl['useful'] / s / peak,
              mfu_computed_pct=100 * fl['computed'] / s / peak,
              loss=float(metrics['loss']), flops=fl)


def device_peak_gib(dev) -> float | None:
  """The device allocator's peak bytes in use since the process started, in GiB (None where
  the backend keeps no such count, as the CPU's): the headroom of the largest step run so far."""
  try:
    st = dev.memory_stats()
  except Exception:  # noqa: BLE001  (a backend without the call)
    return None
  if not st or 'peak_bytes_in_use' not in st:
    return None
  return st['peak_bytes_in_use'] / 2 ** 30


def _error_row(base: Row, e: BaseException) -> Row:
  return dict(base, error=f'{type(e).__name__}: {e}'[:2000], trace=traceback.format_exc(limit=6)[-3000:])


def _emit(row: Row) -> Row:
  """Print one row as soon as it is measured (flushed: a bench killed by a time limit keeps
  what it measured in its log); returns it."""
  keys = ('preset', 'mode', 'bucket', 'batch', 'seq_len', 'step_ms', 'samples_per_s', 'attention', 'attn_block',
          'mfu_pct', 'mfu_useful_pct', 'peak_mem_gib', 'error')
  print('row: ' + '  '.join(f'{k}={_cell(row[k])[:160]}' for k in keys if k in row), flush=True)
  return row


def _is_oom(e: BaseException) -> bool:
  return 'RESOURCE_EXHAUSTED' in str(e) or 'Out of memory' in str(e)


def _per_sample_pass(tp, cfg, args, common, trajs, groups, sb, key, step, state, counts, peak):
  """Every bucket at `sb` rows per step. Returns (rows, state, parts or None, oom): parts
  (bucket samples, step seconds, FLOPs, row) only when every bucket ran; oom when a bucket
  ran out of device memory (its row says so, and that the pass is retried at sb // 2)."""
  rows, parts = [], []
  for k, g in enumerate(groups):
    base = dict(common, mode='per_sample', batch=sb,
                bucket=f'{k}: t {trajs[0]["steps"][g[0]]}..{trajs[0]["steps"][g[-1]]}')
    samples = [(trajs[(r // len(g)) % len(trajs)], int(g[r % len(g)])) for r in range(sb)]
    try:
      batch, stats = per_sample_batch(tp, cfg, samples, jax.random.fold_in(key, 2 + k), args.pad_multiple)
      dens = mask_density(batch.meta, cfg.history_capacity)
      plan = attention_plan(cfg, batch.meta, stats['frames'])
      tm, state, met = time_steps(step, state, batch, args.iters, args.warmup)
      fl = step_flops(cfg, counts, sb, stats['seq_len'], stats['frames'], dens, plan['computed_density'])
      rows.append(_emit(_row(base, dict(stats, **plan, mask_density=dens, queries_in_bucket=len(g)), tm, fl, peak,
                             met)))
      parts.append((len(g), tm['ms_median'] * 1e-3, fl, rows[-1]))
      del batch
    except Exception as e:  # noqa: BLE001  (record and go on: one OOM must not end the run)
      oom = _is_oom(e)
      row = _error_row(base, e)
      if oom and sb > 1 and args.oom_halving:
        row['error'] = f'out of memory at {sb} rows per step; the pass runs again at {sb // 2}: ' + row['error']
      return rows + [_emit(row)], state, None, oom
  return rows, state, parts, False


def bench_preset(name: str, cfg: NaVidConfig, args: argparse.Namespace, peak: float,
                 per_sample: bool | None = None, variant: str = '') -> list[Row]:
  """Packed and per-sample rows of one config (`per_sample` None: as --no-per-sample says);
  each failing config (OOM, ...) becomes a row with `error` and the others go on."""
  dev = jax.devices()[0]
  tok = synthetic_tokenizer(cfg.llm.vocab_size, args.seed)
  tp = sequence.Template.build(tok, cfg)
  instr_len = min(args.instr_len, cfg.max_instruction_len)
  trajs = synthetic_trajectories(tok, cfg, max(args.batch, args.sample_batch), args.traj_len,
                                 args.queries, instr_len, args.seed)
  key = jax.random.key(args.seed)
  common = dict(preset=name, device=dev.device_kind, dtype=cfg.dtype, remat=cfg.remat, variant=variant)
  tcfg = train_state.get_train_config(name if name in train_state.TRAIN_PRESETS else 'tiny')
  tcfg = override(tcfg, getattr(args, 'train_set', []))
  fresh = lambda: train_state.init_train_state(key, cfg, tcfg)
  try:
    state = fresh()
    step = train_state.jit_train_step(cfg, tcfg)
    counts = flop_counts(state.params)
    common['params'] = model.num_params(state.params)
  except Exception as e:  # noqa: BLE001
    return [_emit(_error_row(dict(common, mode='init'), e))]
  rows: list[Row] = []
  base = dict(common, mode='packed', batch=args.batch, bucket='all')
  try:
    batch, stats = packed_batch(tp, cfg, trajs[:args.batch], jax.random.fold_in(key, 1), args.pad_multiple)
    dens = mask_density(batch.meta, cfg.history_capacity)
    plan = attention_plan(cfg, batch.meta, stats['frames'])
    tm, state, met = time_steps(step, state, batch, args.iters, args.warmup)
    fl = step_flops(cfg, counts, args.batch, stats['seq_len'], stats['frames'], dens, plan['computed_density'])
    row = _row(base, dict(stats, **plan, mask_density=dens), tm, fl, peak, met)
    row['peak_mem_gib'] = device_peak_gib(dev)   # the process's peak so far: this step's, as it runs first
    if getattr(args, 'profile', False):
      box = {'state': state}

      def one_step():
        box['state'], m = step(box['state'], batch)
        return m
      row.update(profiling.profiled(f'{name} packed step', one_step, args.iters))
      state = box.pop('state')
    rows.append(_emit(row))
    del batch
  except Exception as e:  # noqa: BLE001  (record and go on: one OOM must not end the run)
    rows.append(_emit(_error_row(base, e)))
    try:
      state = fresh()  # a failed step may have consumed the donated state
    except Exception as e2:  # noqa: BLE001
      return rows + [_error_row(dict(common, mode='init'), e2)]
  if not (getattr(args, 'per_sample', True) if per_sample is None else per_sample):
    del state
    return rows
  nq = len(trajs[0]['steps'])
  groups = [g for g in np.array_split(np.arange(nq), min(args.buckets, nq)) if len(g)]
  sb = args.sample_batch
  while True:  # out of memory: halve the per-sample rows and run every bucket again
    prow, state, parts, oom = _per_sample_pass(tp, cfg, args, common, trajs, groups, sb, key, step, state,
                                               counts, peak)
    rows += prow
    if not (oom and sb > 1 and args.oom_halving):
      break
    sb //= 2
    try:
      state = fresh()  # a failed step may have consumed the donated state
    except Exception as e:  # noqa: BLE001
      return rows + [_error_row(dict(common, mode='init'), e)]
  if parts:  # a pass over every query step: bucket k runs n_k / rows steps per trajectory
    t_all = sum(n * s / sb for n, s, _, _ in parts)
    fl_all = sum(n * f['total'] / sb for n, _, f, _ in parts)
    us_all = sum(n * f['useful'] / sb for n, _, f, _ in parts)
    co_all = sum(n * f['computed'] / sb for n, _, f, _ in parts)
    tok_all = sum(n * r['seq_len'] for n, _, _, r in parts)
    real_all = sum(n * r['real_tokens'] / sb for n, _, _, r in parts)
    rows.append(_emit(dict(common, mode='per_sample', batch=sb, bucket='all (pass)', samples_per_step=sb,
                     step_ms=1e3 * t_all * sb / nq, samples_per_s=nq / t_all,
                     tokens_per_s=tok_all / t_all, real_tokens_per_s=real_all / t_all,
                     tflop_per_step=fl_all * sb / nq / 1e12, gflop_per_sample=fl_all / nq / 1e9,
                     mfu_pct=100 * fl_all / t_all / peak,
                     mfu_useful_pct=100 * us_all / t_all / peak,
                     mfu_computed_pct=100 * co_all / t_all / peak)))
  del state
  return rows


def summarize(rows: list[Row]) -> dict[str, Any]:
  """Per preset (and --attention variant): packed / per-sample samples/s and packed MFU,
  with the issue's goals; every variant is set against its preset's one per-sample pass."""
  out = {}
  for name, var in dict.fromkeys((r['preset'], r.get('variant', '')) for r in rows):
    pk = next((r for r in rows if r['preset'] == name and r.get('variant', '') == var and r['mode'] == 'packed'
               and 'error' not in r), None)
    ps = next((r for r in rows if r['preset'] == name and r.get('bucket') == 'all (pass)'), None)
    s = dict(packed_samples_per_s=pk and pk['samples_per_s'], per_sample_samples_per_s=ps and ps['samples_per_s'],
             packed_mfu_pct=pk and pk['mfu_pct'], per_sample_mfu_pct=ps and ps['mfu_pct'],
             packed_mfu_useful_pct=pk and pk['mfu_useful_pct'], packed_mfu_computed_pct=pk and pk['mfu_computed_pct'],
             packed_attention=pk and pk['attention'])
    s['speedup'] = (pk['samples_per_s'] / ps['samples_per_s']) if pk and ps else None
    # The speedup packing would give at equal MFU: model FLOPs per sample, per-sample / packed.
    s['flop_ratio'] = (ps['gflop_per_sample'] / pk['gflop_per_sample']) if pk and ps else None
    s['goal_speedup_5x'] = None if s['speedup'] is None else bool(s['speedup'] >= 5)
    if name == 'base':
      # Against the FLOPs the step executes (computed pairs): with dense attention that is the
      # dense count, but a block-sparse kernel skips tiles the dense count would still credit.
      s['goal_mfu_40'] = None if pk is None else bool(pk['mfu_computed_pct'] >= 40)
    out[name + (f' [{var}]' if var else '')] = s
  return out


ATTENTION_VARIANTS = ('dense', 'blocked', 'pallas')


def parse_variants(text: str) -> list[str]:
  """--attention: comma-separated 'dense', 'blocked', 'blocked:BLOCK', 'pallas' or
  'pallas:BLOCK' ('' = as the config says); raises ValueError naming a bad one."""
  out = [v.strip() for v in text.split(',') if v.strip()]
  for v in out:
    kind, _, block = v.partition(':')
    if kind not in ATTENTION_VARIANTS or (block and kind == 'dense'):
      raise ValueError(f"--attention variant {v!r}: expected 'dense', 'blocked', 'blocked:BLOCK', "
                       f"'pallas' or 'pallas:BLOCK'")
    if block:
      check_packed_block(block)
  return out or ['']


def variant_config(cfg: NaVidConfig, variant: str) -> NaVidConfig:
  """cfg with the packed attention of an --attention variant (as `parse_variants` checked
  it; '' leaves cfg). The fields are static, so each variant's step is its own traced
  program."""
  if not variant:
    return cfg
  kind, _, block = variant.partition(':')
  return dataclasses.replace(cfg, packed_attention=kind, packed_block=int(block) if block else cfg.packed_block)


def _cell(v: Any) -> str:
  if isinstance(v, float):
    return f'{v:,.0f}' if abs(v) >= 1000 else f'{v:.3g}'
  return str(v)


COLUMNS = ['preset', 'mode', 'bucket', 'batch', 'samples_per_step', 'seq_len', 'frames', 'step_ms', 'host_pack_ms',
           'samples_per_s', 'tokens_per_s', 'tflop_per_step', 'attention', 'mfu_pct', 'mfu_useful_pct',
           'mfu_computed_pct', 'error']


def table(rows: list[Row]) -> str:
  """bench_model.format_table's layout (and number format) with this benchmark's columns."""
  shown = [{c: (r[c] if c != 'error' else r[c][:60]) for c in COLUMNS if c in r} for r in rows]
  cells = [[_cell(r.get(c, '')) for c in COLUMNS] for r in shown]
  widths = [max(len(c), *(len(x[i]) for x in cells)) if cells else len(c) for i, c in enumerate(COLUMNS)]
  line = lambda xs: '  '.join(x.ljust(w) for x, w in zip(xs, widths))
  return '\n'.join([line(COLUMNS), line(['-' * w for w in widths])] + [line(x) for x in cells])


def parse_args(argv: list[str] | None) -> argparse.Namespace:
  on_gpu = jax.devices()[0].platform == 'gpu'
  ap = argparse.ArgumentParser(prog='bench train', description=__doc__.split('\n')[0])
  ap.add_argument('--presets', default='small,base' if on_gpu else 'tiny')
  ap.add_argument('--batch', type=int, default=1, help='packed rows (trajectories) per step')
  ap.add_argument('--sample-batch', type=int, default=None,
                  help='per-sample rows per step (default: batch * queries, the same samples per step)')
  ap.add_argument('--traj-len', type=int, default=64)
  ap.add_argument('--queries', type=int, default=25, help='query steps per trajectory')
  ap.add_argument('--instr-len', type=int, default=40, help='instruction tokens (capped by the preset)')
  ap.add_argument('--no-oom-halving', dest='oom_halving', action='store_false',
                  help='per-sample: record an out-of-memory bucket as an error instead of halving '
                       '--sample-batch and running the pass again (samples/s is per sample either way)')
  ap.add_argument('--buckets', type=int, default=4, help='per-sample length buckets (compiles)')
  ap.add_argument('--no-per-sample', dest='per_sample', action='store_false',
                  help='the packed row (and its MFU) alone, without the per-sample baseline')
  ap.add_argument('--profile', action='store_true',
                  help="the packed step's kernel table from JAX's profiler (largest kernels first)")
  ap.add_argument('--pad-multiple', type=int, default=64)
  ap.add_argument('--iters', type=int, default=10)
  ap.add_argument('--warmup', type=int, default=2)
  ap.add_argument('--dtype', default='bfloat16' if on_gpu else 'float32',
                  choices=['float32', 'bfloat16', 'float16'], help='model compute dtype')
  ap.add_argument('--remat', action='store_true', help='rematerialise LLM blocks (cfg.remat)')
  ap.add_argument('--set', action='append', default=[], metavar='FIELD=VALUE',
                  help='model config override, e.g. --set llm.depth=4 (repeatable)')
  ap.add_argument('--train-set', action='append', default=[], metavar='FIELD=VALUE',
                  help='train config override, e.g. --train-set flat_optimizer=true (repeatable)')
  ap.add_argument('--peak-n', type=int, default=8192 if on_gpu else 512, help='matmul size for the peak rate')
  ap.add_argument('--attention', default='',
                  help="packed attention variants, comma-separated: 'dense', 'blocked', 'blocked:BLOCK' "
                       "(block-sparse by a gather), 'pallas', 'pallas:BLOCK' (block-sparse by the "
                       "Pallas kernels; on a GPU BLOCK 16, 32, 64 or 128) (one packed row each, in one "
                       "process; the per-sample pass runs with the first; default: as the config says, "
                       "--set packed_attention=... packed_block=...)")
  ap.add_argument('--seed', type=int, default=0)
  ap.add_argument('--out', default='bench_train.json')
  args = ap.parse_args(argv)
  try:
    args.variants = parse_variants(args.attention)
  except ValueError as e:
    ap.error(str(e))
  if args.sample_batch is None:
    args.sample_batch = args.batch * args.queries
  for name, lo in (('batch', 1), ('sample_batch', 1), ('traj_len', 1), ('queries', 1), ('instr_len', 1),
                   ('buckets', 1), ('pad_multiple', 1), ('iters', 1), ('warmup', 0), ('peak_n', 16)):
    if getattr(args, name) < lo:
      ap.error(f'--{name.replace("_", "-")} must be >= {lo}, got {getattr(args, name)}')
  if args.queries > args.traj_len:
    ap.error(f'--queries {args.queries} exceeds --traj-len {args.traj_len}')
  for p in [x for x in args.presets.split(',') if x]:
    if p not in PRESETS:
      ap.error(f'unknown preset {p!r}; expected one of {sorted(PRESETS)}')
  try:
    override(train_state.TRAIN_PRESETS['tiny'], args.train_set)
  except (ValueError, TypeError) as e:
    ap.error(f'--train-set: {e}')
  return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
  """CLI entry: prints the table, writes JSON to --out, returns the result dict."""
  args = parse_args(argv)
  dev = jax.devices()[0]
  peak = matmul_rate(args.peak_n, jnp.dtype(args.dtype))
  head = (f'device: {dev.device_kind} ({dev.platform}, jax {jax.__version__}); measured {peak["dtype"]} '
          f'matmul {peak["n"]}^3: {peak["flops_per_s"] / 1e12:.1f} TFLOP/s')
  print(head, flush=True)
  rows: list[Row] = []
  for name in [x for x in args.presets.split(',') if x]:
    try:
      cfg = override(dataclasses.replace(PRESETS[name], dtype=args.dtype, remat=args.remat), args.set)
    except ValueError as e:
      rows.append(_emit(dict(preset=name, mode='config', error=str(e))))
      continue
    for i, var in enumerate(args.variants):
      rows += bench_preset(name, variant_config(cfg, var), args, peak['flops_per_s'],
                           per_sample=args.per_sample and i == 0, variant=var)
  end = matmul_rate(args.peak_n, jnp.dtype(args.dtype))  # the clocks after the run, for the record
  result = dict(device=dev.device_kind, platform=dev.platform, jax=jax.__version__,
                args=vars(args), matmul_peak=peak, matmul_peak_end=end, rows=rows, summary=summarize(rows))
  print(head + f' (at the end: {end["flops_per_s"] / 1e12:.1f} TFLOP/s)')
  print(table(rows))
  for name, s in result['summary'].items():
    sp = 'n/a' if s['speedup'] is None else f'{s["speedup"]:.2f}x'
    mfu = 'n/a' if s['packed_mfu_pct'] is None else (
        f'{s["packed_mfu_pct"]:.1f}% (allowed pairs {s["packed_mfu_useful_pct"]:.1f}%, computed pairs '
        f'{s["packed_mfu_computed_pct"]:.1f}%; attention {s["packed_attention"]})')
    goals = {k: v for k, v in s.items() if k.startswith('goal')}
    fr = 'n/a' if s['flop_ratio'] is None else f'{s["flop_ratio"]:.2f}x'
    print(f'{name}: packed / per-sample samples/s = {sp} (model FLOPs per sample ratio {fr}); '
          f'packed MFU {mfu}; goals {goals}')
  with open(args.out, 'w') as f:
    json.dump(result, f, indent=1, default=str)
  print(f'wrote {args.out}')
  return result


if __name__ == '__main__':
  main()
