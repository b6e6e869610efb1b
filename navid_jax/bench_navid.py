"""Full-NaVid benchmark rows and the shared pieces of the NaVid benchmarks.

Axis legend: B batch (frames or episodes), F frames, P patches, T sequence tokens,
D LLM width, V vocab.

Rows (added to `python -m experiments.bench model` through `navid_rows`, a hook of
`bench_model.main`), per preset in `--presets` and `navid_7b` when `--navid7b` is on:
  encode_frames   B frames through ViT + Q-Former/context token + grid pooling + projector
                  (what the incremental agent pays per step for vision)
  full_step       one step built from scratch: F = FULL_STEP_T + 1 frames through
                  `encode_episode`, then the whole `build_step` sequence through the LLM
                  (no cache), logits of the last token (what a no-cache policy pays)
Random weights throughout, made directly in the requested dtype leaf by leaf on device
(`random_navid_params`): a 7B model never exists in fp32 or on the host.

Also used by `bench_agent` and `bench_reencode`: `bench_tokenizer`, `BENCH_INSTRUCTION`,
`param_bytes`, `instruction_arrays`, `random_frames`.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import traceback
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from navid_jax import actions, layers, llm, model, sequence, vision
from navid_jax.bench_model import time_fn
from navid_jax.config import PRESETS, NaVidConfig

Row = dict[str, Any]

# A typical R2R instruction (about 40 words); every benchmark episode gets it.
BENCH_INSTRUCTION = ('Walk out of the bedroom and turn left into the hallway. Go past the red sofa '
                     'and the wooden table, then enter the kitchen on your right. Stop next to the '
                     'fridge, facing the window.')
FULL_STEP_T = 16  # history frames of the `full_step` row


@functools.lru_cache(maxsize=None)
def bench_tokenizer(vocab_size: int):
  """A byte-level BPE trained on the prompt, the action sentences and the benchmark
  instruction, with at most `vocab_size` ids (the LLM's vocab caps it). Word-level merges
  make the prompt about as long in tokens as with Vicuna's sentencepiece model."""
  from navid_jax.tokenizer import train_bpe
  if vocab_size < 267:
    raise ValueError(f'vocab_size {vocab_size} too small for a byte-level BPE (needs >= 267)')
  texts = ([sequence.NAV_PROMPT, sequence.REASON_PROMPT, 'USER: ASSISTANT:', BENCH_INSTRUCTION] * 30
           + [actions.format_action(a) for a in actions.all_actions()] * 30)
  return train_bpe(texts, min(vocab_size, 4000))


def random_navid_params(cfg: NaVidConfig, key: jax.Array, dtype: Any,
                        host_max_bytes: int = 2**30) -> model.Params:
  """Random parameters of the whole NaVid model in `dtype`: ones for norm weights, zeros
  for biases, normal(0.02) otherwise. A model whose fp32 tree fits `host_max_bytes` is
  drawn with numpy (no compile); a larger one under one jit on the default device, each
  leaf made in `dtype` directly, so no fp32 copy of a 7B tree exists anywhere."""
  dtype = jnp.dtype(dtype)
  shapes = model.abstract_params(cfg)
  paths, tree = jax.tree_util.tree_flatten_with_path(shapes)

  def kind(path) -> str:
    names = [str(getattr(p, 'key', p)).lower() for p in path]
    if names[-1] in ('weight', 'scale') and len(names) > 1 and 'norm' in names[-2]:
      return 'ones'
    return 'zeros' if 'bias' in names[-1] else 'normal'

  kinds = [kind(p) for p, _ in paths]
  if sum(int(np.prod(s.shape)) for _, s in paths) * 4 <= host_max_bytes:  # small: numpy, no compile
    rng = np.random.default_rng(int(jax.random.randint(key, (), 0, 2**31 - 1)))
    make_np = {'ones': lambda s: np.ones(s, np.float32), 'zeros': lambda s: np.zeros(s, np.float32),
               'normal': lambda s: 0.02 * rng.standard_normal(s, np.float32)}
    return jax.tree_util.tree_unflatten(tree, [jnp.asarray(make_np[kd](s.shape), dtype)
                                               for (_, s), kd in zip(paths, kinds)])

  # One small jitted generator per distinct (shape, kind): a 7B tree has ~20 of them, and one
  # jit over the whole tree took minutes to compile on an H200.
  keys = jax.random.split(key, len(paths))
  out = [_random_leaf(k, tuple(s.shape), jnp.dtype(dtype), kd) for (_, s), k, kd in zip(paths, keys, kinds)]
  return jax.tree_util.tree_unflatten(tree, out)


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _random_leaf(key, shape, dtype, kind):
  if kind == 'ones':
    return jnp.ones(shape, dtype)
  if kind == 'zeros':
    return jnp.zeros(shape, dtype)
  return (0.02 * jax.random.normal(key, shape, jnp.float32)).astype(dtype)


def param_bytes(tree: Any) -> int:
  """Bytes of a pytree of arrays or ShapeDtypeStructs."""
  return int(sum(np.prod(x.shape) * jnp.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(tree)))


def instruction_arrays(cfg: NaVidConfig, ids: list[int], batch: int) -> tuple[jax.Array, jax.Array]:
  """Q-Former text input [B, max_instruction_len] (ids, mask) of one instruction repeated."""
  lq = cfg.max_instruction_len
  if not 0 < len(ids) <= lq:
    raise ValueError(f'instruction has {len(ids)} tokens; expected 1..{lq} (max_instruction_len)')
  a = np.zeros((batch, lq), np.int32)
  m = np.zeros((batch, lq), bool)
  a[:, :len(ids)], m[:, :len(ids)] = ids, True
  return jnp.asarray(a), jnp.asarray(m)


def random_frames(seed: int, shape: tuple[int, ...]) -> jax.Array:
  """uint8 RGB frames of `shape` (..., H, W, 3), drawn on the host (no compile per shape:
  the largest, 301 frames at 224 px, is 45 MB) and put on the default device."""
  return jnp.asarray(np.random.default_rng(seed).integers(0, 256, shape, np.uint8))


def frame_encoders(cfg: NaVidConfig):
  """jits of (params, frames, ids, mask) -> `model.encode_frames` (ViT, Q-Former/context
  token, pooling, projector) and of (params, frames) -> the ViT alone (un-normed patches)."""
  enc = jax.jit(lambda p, f, i, m: model.encode_frames(p, cfg, f, i, m))
  vit = jax.jit(lambda p, f: vision.encode(p['vision'], cfg.vision, f, cfg.compute_dtype, final_norm=False))
  return enc, vit


def _device() -> str:
  d = jax.devices()[0]
  return f'{d.platform}:{d.device_kind}'


def bench_navid(cfg: NaVidConfig, name: str, batch: int = 1, iters: int = 10, warmup: int = 2,
                param_dtype: str = 'float32', full_t: int = FULL_STEP_T,
                attention: tuple[str, ...] = ('xla',)) -> list[Row]:
  """`encode_frames` (once per attention implementation, see navid_jax.layers), `vision`
  (the ViT alone, to split encode_frames) and `full_step` rows of one config (columns as
  bench_model's rows)."""
  if batch < 1:
    raise ValueError(f'batch must be >= 1, got {batch}')
  key = jax.random.key(0)
  params = random_navid_params(cfg, key, param_dtype)
  tok = bench_tokenizer(cfg.llm.vocab_size)
  ins = tok.encode_instruction(BENCH_INSTRUCTION, cfg.max_instruction_len)
  base = dict(model=f'{name}.navid', impl=f'jax {jax.__version__}', batch=batch, dtype=cfg.dtype,
              params=model.num_params(params), device=_device())
  s = cfg.vision.image_size
  rows = []
  ids, msk = instruction_arrays(cfg, ins, batch)
  frames = random_frames(1, (batch, s, s, 3))
  for impl in attention:
    enc, vit = frame_encoders(cfg)
    with layers.attention_choice(impl):  # traced on the first (untimed) call
      q = jax.ShapeDtypeStruct((batch, cfg.vision.num_patches + 1, cfg.vision.heads,
                                cfg.vision.width // cfg.vision.heads), cfg.compute_dtype)
      b_impl = dict(base, impl=f'{base["impl"]} attention={layers.attention_impl(q, q, q)}')
      rows.append(dict(b_impl, phase='encode_frames', tokens=cfg.vision.num_patches, cache_len=0,
                       **time_fn(lambda: enc(params, frames, ids, msk), iters, warmup, jax.block_until_ready)))
      rows.append(dict(b_impl, phase='vision', tokens=cfg.vision.num_patches, cache_len=0,
                       **time_fn(lambda: vit(params, frames), iters, warmup, jax.block_until_ready)))
  tp = sequence.Template.build(tok, cfg)
  meta = sequence.build_step(tp, full_t, tp.nav_prompt(ins))
  n = int(meta.ids.shape[0])
  if tp.hist_pos(full_t) + n >= cfg.llm.max_len:
    raise ValueError(f'full_step t={full_t} needs {n} positions beyond llm.max_len {cfg.llm.max_len}')
  meta_b = jax.tree_util.tree_map(lambda a: jnp.asarray(np.broadcast_to(a, (batch,) + a.shape)), meta)
  ep = random_frames(2, (batch, full_t + 1, s, s, 3))

  @jax.jit
  def full(p, fr, i, m, meta):
    hist, cur = model.encode_episode(p, cfg, fr, i, m)
    _, hidden = model.forward_sequence(p, cfg, meta, hist, cur, return_logits=False)
    return llm.logits_from_hidden(p['llm'], cfg.llm, hidden[:, -1:])

  rows.append(dict(base, phase=f'full_step_t{full_t}', tokens=n, cache_len=0, frames=full_t + 1,
                   **time_fn(lambda: full(params, ep, ids, msk, meta_b), iters, warmup,
                             jax.block_until_ready)))
  del params
  return rows


def navid_rows(args: argparse.Namespace) -> list[Row]:
  """`bench_model.main` hook: full-NaVid rows per preset of args.presets (compute dtype
  args.dtype, fp32 parameters) and navid_7b (bf16 weights) when args.navid7b is on, or
  'auto' on a GPU. A failing config becomes a row with `error` and the rest go on."""
  on_gpu = jax.devices()[0].platform == 'gpu'
  jobs = [(n, dataclasses.replace(PRESETS[n], dtype=args.dtype), 'float32')
          for n in [x for x in args.presets.split(',') if x]]
  if args.navid7b == 'on' or (args.navid7b == 'auto' and on_gpu):
    jobs.append(('navid_7b', PRESETS['navid_7b'], 'bfloat16'))
  rows: list[Row] = []
  for name, cfg, pdt in jobs:
    try:
      rows += bench_navid(cfg, name, args.batch, args.iters, args.warmup, pdt,
                          attention=tuple(a for a in getattr(args, 'attention', 'xla').split(',') if a))
    except Exception as e:  # noqa: BLE001  (record and go on: one OOM must not end the run)
      rows.append(dict(model=f'{name}.navid', phase='error', error=f'{type(e).__name__}: {e}'[:2000],
                       trace=traceback.format_exc(limit=4)[-2000:]))
  return rows
