"""The NaVid-style baseline (c) of `bench agent`: every frame re-encoded and the whole
prompt prefilled at each query, then the agent's own greedy decode and parser.

`bench` is `bench_agent._Bench` (its cfg, params, tokenizer, instruction, agents).
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from navid_jax import agent as agent_lib
from navid_jax import bench_model, llm, model, sequence
from navid_jax.bench_navid import instruction_arrays, random_frames
from navid_jax.sequence import BRANCH, PAD, TokenMeta


def baseline_fn(bench) -> Callable:
  """jit: (params, frames u8[1,F,H,W,3], ids, mask, meta [1,T]) -> (action i32[1], answer).
  Every frame re-encoded, the whole sequence prefilled into an empty cache of T + La slots,
  then greedy tokens by the agent's own `decode` loop and the host parser: what the public
  NaVid code does per query."""
  cfg, ag = bench.cfg, bench.agents['greedy']
  la, dt, pad_id, eos = ag.La, cfg.compute_dtype, ag.tp.pad_id, ag.tp.eos_id
  vocab = bench.tok.vocab_size

  def fn(params, frames, ids, msk, meta):
    hist, cur = model.encode_episode(params, cfg, frames, ids, msk)
    emb = model.sequence_embeds(params, cfg, meta, hist, cur)
    t = meta.kind.shape[1]
    h = meta.frame[0, -1]
    pos_last = meta.pos[:, -1]
    ext = lambda x, v: jnp.concatenate([x, jnp.broadcast_to(jnp.asarray(v, x.dtype), (1, la))], 1)
    kind = ext(meta.kind, PAD)
    keys = lambda kind: TokenMeta(None, None, None, None, kind, ext(meta.frame, h), ext(meta.branch, 0),
                                  ext(meta.cand, -1), ext(meta.pos, pos_last[:, None] + 1 + jnp.arange(la)),
                                  None, None)
    mask = sequence.attention_mask(meta, keys(kind), ag.C)
    cache = llm.init_cache(cfg.llm, 1, t + la, dt)
    _, hidden, cache = llm.forward(params['llm'], cfg.llm, emb, meta.pos, mask, cache,
                                   jnp.arange(t)[None], dtype=dt, return_logits=False)
    lg = llm.logits_from_hidden(params['llm'], cfg.llm, hidden[:, -1:])[:, 0]

    def forward(i, tok, real, carry):
      cache, kind = carry
      kind = kind.at[:, t + i].set(jnp.where(real, BRANCH, PAD))
      one = jnp.ones((1, 1), jnp.int32)
      q = TokenMeta(None, None, None, None, kind[:, t + i][:, None], h * one, 0 * one, -one,
                    (pos_last + 1 + i)[:, None], None, None)
      m = sequence.attention_mask(q, keys(kind), ag.C)
      _, hid, cache = llm.forward(params['llm'], cfg.llm, llm.embed(params['llm'], tok[:, None], dt),
                                  q.pos, m, cache, jnp.full((1, 1), t + i, jnp.int32), dtype=dt,
                                  return_logits=False)
      return (cache, kind), llm.logits_from_hidden(params['llm'], cfg.llm, hid)[:, 0]

    pick = lambda lg, _: jnp.argmax(jnp.where(jnp.arange(lg.shape[-1]) < vocab, lg, -jnp.inf),
                                    -1).astype(jnp.int32)
    answer, _ = agent_lib.decode(lg, forward, (cache, kind), la, jnp.zeros((1,), bool), eos, pad_id,
                                 pick, jax.random.key(0))
    action = jax.pure_callback(ag._parse_host, jax.ShapeDtypeStruct((1,), jnp.int32), answer)
    return action, answer

  return jax.jit(fn)


def time_baseline(bench, h: int, iters: int, warmup: int) -> tuple[dict, int]:
  """Median latency of the baseline's query at frame h; returns (timing, sequence tokens)."""
  cfg, tp = bench.cfg, bench.agents['greedy'].tp
  meta = sequence.build_step(tp, h, tp.nav_prompt(bench.ins))
  meta = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], meta)
  ids, msk = instruction_arrays(cfg, bench.ins, 1)
  s = cfg.vision.image_size
  frames = random_frames(100 + h, (1, h + 1, s, s, 3))
  res = bench_model.time_fn(lambda: bench.baseline(bench.params, frames, ids, msk, meta), iters, warmup,
                            jax.block_until_ready)
  return res, int(meta.ids.shape[1])
