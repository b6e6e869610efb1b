"""Synthetic training batches of the training benchmark (`navid_jax.bench_train`): no simulator.

A byte-level BPE trained on a few hundred synthetic instructions, the NaVid prompt and every
action sentence (vocab = the preset's LLM vocab, capped at VOCAB_CAP); per trajectory random
instruction ids (no special ids), query steps spread evenly over the trajectory (the last at
the last frame; 25 of 64 = one query every ~2.5 steps, as merged expert actions give), a random
action answer per query (`actions.answer_ids`), random uint8 frames. `packed_batch`: one
`pack_trajectory` row per trajectory (all its branches); `per_sample_batch`: one `build_step`
sequence per query step.
"""
from __future__ import annotations

import functools
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from navid_jax import actions, model, sequence
from navid_jax.config import SPECIAL_TOKENS, NaVidConfig

Row = dict[str, Any]
VOCAB_CAP = 4096
_WORDS = dict(
    verb=['walk', 'go', 'head', 'move', 'continue', 'proceed'],
    dir=['left', 'right', 'straight', 'around'],
    thing=['sofa', 'table', 'door', 'fridge', 'bed', 'plant', 'stairs', 'window', 'chair', 'sink'],
    colour=['red', 'blue', 'green', 'wooden', 'white', 'black', 'small', 'large'],
    room=['kitchen', 'hallway', 'bedroom', 'bathroom', 'living room', 'office', 'dining room'])


def synthetic_sentences(n: int, seed: int = 0) -> list[str]:
  """`n` random R2R-like instructions from a small word list (deterministic per seed)."""
  rng = np.random.default_rng(seed)
  pick = lambda k: _WORDS[k][rng.integers(len(_WORDS[k]))]
  out = []
  for _ in range(n):
    parts = [f'{pick("verb")} past the {pick("colour")} {pick("thing")}',
             f'turn {pick("dir")} into the {pick("room")}',
             f'stop next to the {pick("colour")} {pick("thing")}']
    if rng.random() < 0.5:
      parts[0], parts[1] = parts[1], parts[0]
    out.append(', then '.join(parts[:int(rng.integers(2, 4))]).capitalize() + '.')
  return out


@functools.lru_cache(maxsize=None)
def synthetic_tokenizer(vocab_size: int, seed: int = 0):
  """BPE of at most min(vocab_size, VOCAB_CAP) ids trained on 400 synthetic sentences,
  the prompts and the action sentences."""
  from navid_jax.tokenizer import train_bpe
  if vocab_size < 267:
    raise ValueError(f'vocab_size {vocab_size} too small for a byte-level BPE (needs >= 267)')
  texts = (synthetic_sentences(400, seed) + [sequence.NAV_PROMPT, sequence.REASON_PROMPT,
                                             'USER: ASSISTANT:'] * 20
           + [actions.format_action(a) for a in actions.all_actions()] * 10)
  return train_bpe(texts, min(vocab_size, VOCAB_CAP))


def query_steps(traj_len: int, queries: int) -> list[int]:
  """`queries` distinct steps spread evenly over 0..traj_len-1, first and last included."""
  if traj_len < 1:
    raise ValueError(f'traj_len must be >= 1, got {traj_len}')
  if not 1 <= queries <= traj_len:
    raise ValueError(f'queries must be in [1, traj_len={traj_len}], got {queries}')
  return sorted({int(round(x)) for x in np.linspace(0, traj_len - 1, queries)})


def synthetic_trajectories(tok, cfg: NaVidConfig, n: int, traj_len: int, queries: int,
                           instr_len: int, seed: int = 0) -> list[dict]:
  """`n` trajectories {instr: ids, steps: [t], answers: [answer ids]} with random
  instruction ids (no special ids) and random action answers."""
  if not 1 <= instr_len <= cfg.max_instruction_len:
    raise ValueError(f'instr_len must be in [1, max_instruction_len={cfg.max_instruction_len}], '
                     f'got {instr_len}')
  rng = np.random.default_rng(seed)
  acts = actions.all_actions(cfg.actions)
  steps = query_steps(traj_len, queries)
  out = []
  for _ in range(n):
    ins = rng.integers(len(SPECIAL_TOKENS), tok.vocab_size, instr_len).tolist()
    ans = [actions.answer_ids(tok, acts[rng.integers(len(acts))], cfg.actions) for _ in steps]
    out.append(dict(instr=ins, steps=steps, answers=ans))
  return out


def _round_up(n: int, m: int) -> int:
  return -(-n // m) * m


def _instr(cfg: NaVidConfig, rows: list[list[int]]) -> tuple[jax.Array, jax.Array]:
  ids = np.zeros((len(rows), cfg.max_instruction_len), np.int32)
  msk = np.zeros_like(ids, bool)
  for b, r in enumerate(rows):
    ids[b, :len(r)], msk[b, :len(r)] = r, True
  return jnp.asarray(ids), jnp.asarray(msk)


def _frames(key: jax.Array, cfg: NaVidConfig, b: int, f: int) -> jax.Array:
  s = cfg.vision.image_size
  return jax.random.randint(key, (b, f, s, s, 3), 0, 256, jnp.int32).astype(jnp.uint8)


def _batch(cfg, metas, instr_rows, key, n_frames) -> model.Batch:
  host = sequence.stack(metas)
  model.check_loss_targets(cfg, host)  # model.loss_targets too small for a row: say so, not time NaNs
  meta = jax.tree_util.tree_map(jnp.asarray, host)
  ids, msk = _instr(cfg, instr_rows)
  return model.Batch(meta, _frames(key, cfg, len(metas), n_frames), ids, msk)


def packed_batch(tp, cfg, trajs: list[dict], key, pad_multiple: int) -> tuple[model.Batch, Row]:
  """One `pack_trajectory` per trajectory (all its branches); returns (batch, stats)."""
  brs = [[(t, tp.nav_prompt(tr['instr']), a) for t, a in zip(tr['steps'], tr['answers'])]
         for tr in trajs]
  real = [sequence.packed_length(tp, [(t, len(p), len(a)) for t, p, a in br]) for br in brs]
  length = _round_up(max(real), pad_multiple)
  times = []
  for _ in range(3):  # the host's share of a training step: pack every row, stack them
    t0 = time.perf_counter()
    metas = [sequence.pack_trajectory(tp, br, length) for br in brs]
    sequence.stack(metas)
    times.append(time.perf_counter() - t0)
  n_frames = max(tr['steps'][-1] for tr in trajs) + 1
  stats = dict(seq_len=length, real_tokens=int(sum(real)), frames=n_frames,
               samples_per_step=int(sum(len(br) for br in brs)), host_pack_ms=1e3 * sorted(times)[1])
  return _batch(cfg, metas, [tr['instr'] for tr in trajs], key, n_frames), stats


def per_sample_batch(tp, cfg, samples: list[tuple[dict, int]], key,
                     pad_multiple: int) -> tuple[model.Batch, Row]:
  """One `build_step` sequence per (trajectory, query index); frames 0..max t of the rows."""
  items = [(tr, tr['steps'][q], tr['answers'][q]) for tr, q in samples]
  metas0 = [sequence.build_step(tp, t, tp.nav_prompt(tr['instr']), a) for tr, t, a in items]
  real = [int(m.ids.shape[0]) for m in metas0]
  length = _round_up(max(real), pad_multiple)
  metas = [sequence.build_step(tp, t, tp.nav_prompt(tr['instr']), a, length) for tr, t, a in items]
  n_frames = max(t for _, t, _ in items) + 1
  stats = dict(seq_len=length, real_tokens=int(sum(real)), frames=n_frames,
               samples_per_step=len(items), t_min=min(t for _, t, _ in items),
               t_max=n_frames - 1)
  return _batch(cfg, metas, [tr['instr'] for tr, _, _ in items], key, n_frames), stats
