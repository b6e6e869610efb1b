"""LLM benchmark: parameter counts and forward latency per preset, and on a GPU the
navid_7b LLM (Vicuna-7B shape, random bf16 weights) beside transformers' LlamaForCausalLM
on the same card in the same run.

Axis legend: B batch, T new tokens, P prefill length, S cache length, V vocab.

Phases, for both implementations:
  prefill  P tokens into an empty KV cache, logits of the last token only (what the agent needs)
  decode   one token at position P attending to the P cached tokens (+ itself)

Timing: `warmup` untimed calls (compilation), then `iters` timed calls, each ended by
`jax.block_until_ready` / `torch.cuda.synchronize`; median and min in ms are reported.
`python -m experiments.bench model` calls `main(argv)`; `bench_llm` is reusable for other rows.
"""
from __future__ import annotations

import argparse
import inspect
import json
import os
import statistics
import time
from typing import Any, Callable, Iterable

# JAX must not grab 75% of the GPU when torch shares the card in this process; effective
# only if this module is imported before JAX initialises its GPU backend.
os.environ.setdefault('XLA_PYTHON_CLIENT_PREALLOCATE', 'false')

import jax
import jax.numpy as jnp

from navid_jax import layers, llm
from navid_jax.config import PRESETS, LLMConfig

Row = dict[str, Any]


def time_fn(fn: Callable[[], Any], iters: int, warmup: int, sync: Callable[[Any], Any],
            after: Callable[[Any], Any] | None = None) -> dict[str, float]:
  """Median/min wall time in ms of `fn()`, each call synchronised by `sync(out)`;
  `after(out)` runs untimed after each call (e.g. to reset a cache)."""
  times = []
  for i in range(warmup + iters):
    t0 = time.perf_counter()
    out = fn()
    sync(out)
    dt = (time.perf_counter() - t0) * 1e3
    if i >= warmup:
      times.append(dt)
    if after is not None:
      after(out)
  return {'ms_median': statistics.median(times), 'ms_min': min(times), 'iters': iters}


def random_params(cfg: LLMConfig, key: jax.Array, dtype: Any) -> llm.Params:
  """Random parameters of `cfg` made directly in `dtype`, leaf by leaf (no fp32 copy of a
  7B model): normal(0.02) matrices, ones for norm weights."""
  shapes = jax.eval_shape(lambda k: llm.init_params(cfg, k), key)
  paths, tree = jax.tree_util.tree_flatten_with_path(shapes)

  from navid_jax.bench_navid import _random_leaf  # per-leaf jit: a whole-tree jit compiles for minutes
  keys = jax.random.split(key, len(paths))
  leaves = [_random_leaf(k, tuple(s.shape), jnp.dtype(dtype), 'ones' if 'norm' in jax.tree_util.keystr(p)
                         else 'normal') for (p, s), k in zip(paths, keys)]
  return jax.tree_util.tree_unflatten(tree, leaves)


def _jax_fns(cfg: LLMConfig, s: int, dtype: Any):
  """jitted prefill(params, ids_BP) -> (last logits [B,1,V], cache) and
  decode(params, ids_B1, pos_B1, cache) -> (logits [B,1,V], cache) (cache donated)."""

  def prefill(params, ids_BP):
    b, p = ids_BP.shape
    pos_BP = jnp.broadcast_to(jnp.arange(p, dtype=jnp.int32), (b, p))
    mask_BPS = pos_BP[:, :, None] >= jnp.arange(s)[None, None]
    cache = llm.init_cache(cfg, b, s, dtype)
    _, hidden, cache = llm.forward(params, cfg, llm.embed(params, ids_BP, dtype), pos_BP, mask_BPS,
                                   cache=cache, write_idx_BT=pos_BP, dtype=dtype, return_logits=False)
    return llm.logits_from_hidden(params, cfg, hidden[:, -1:]), cache

  def decode(params, ids_B1, pos_B1, cache):
    mask_B1S = pos_B1[:, :, None] >= jnp.arange(s)[None, None]
    logits, _, cache = llm.forward(params, cfg, llm.embed(params, ids_B1, dtype), pos_B1, mask_B1S,
                                   cache=cache, write_idx_BT=pos_B1, dtype=dtype)
    return logits, cache

  return jax.jit(prefill), jax.jit(decode, donate_argnums=3)


def _torch_rows(cfg: LLMConfig, name: str, batch: int, prefill: Iterable[int], iters: int,
                warmup: int, dtype_name: str) -> list[Row]:
  """Same shapes in transformers LlamaForCausalLM (SDPA, no_grad, use_cache); [] without torch."""
  try:
    import torch
    import transformers
  except ImportError:
    return []
  dev = 'cuda' if torch.cuda.is_available() else 'cpu'
  tdtype = {'bfloat16': torch.bfloat16, 'float16': torch.float16, 'float32': torch.float32}[dtype_name]
  hc = transformers.LlamaConfig(
      vocab_size=cfg.vocab_size, hidden_size=cfg.width, intermediate_size=cfg.mlp_dim,
      num_hidden_layers=cfg.depth, num_attention_heads=cfg.heads, num_key_value_heads=cfg.kv_heads,
      rope_theta=cfg.rope_theta, max_position_embeddings=cfg.max_len, rms_norm_eps=cfg.norm_eps,
      tie_word_embeddings=cfg.tie_embeddings, attn_implementation='sdpa')
  prev = torch.get_default_dtype()
  torch.set_default_dtype(tdtype)  # build directly in bf16: no fp32 copy of 7B weights
  try:
    with torch.device(dev):
      model = transformers.LlamaForCausalLM(hc).eval()
  finally:
    torch.set_default_dtype(prev)
  sig = inspect.signature(model.forward).parameters
  cache_kw = 'cache' if 'cache' in sig else 'past_key_values'  # transformers >= 5.x renamed it
  keep = {'logits_to_keep': 1} if 'logits_to_keep' in sig else (
      {'num_logits_to_keep': 1} if 'num_logits_to_keep' in sig else {})
  sync = (lambda _: torch.cuda.synchronize()) if dev == 'cuda' else (lambda _: None)
  device = torch.cuda.get_device_name() if dev == 'cuda' else 'cpu'
  base = dict(model=name, impl=f'torch {torch.__version__} / transformers {transformers.__version__} sdpa',
              batch=batch, dtype=dtype_name, device=device,
              params=sum(p.numel() for p in model.parameters()))
  rows = []
  gen = torch.Generator(device='cpu').manual_seed(0)
  for p in prefill:
    ids = torch.randint(0, cfg.vocab_size, (batch, p), generator=gen).to(dev)
    tok = torch.randint(0, cfg.vocab_size, (batch, 1), generator=gen).to(dev)
    with torch.no_grad():
      run_prefill = lambda: model(input_ids=ids, use_cache=True, **keep)
      rows.append(dict(base, phase='prefill', tokens=p, cache_len=p,
                       **time_fn(run_prefill, iters, warmup, sync)))
      out = run_prefill()
      kv = out[cache_kw] if cache_kw in out else out['past_key_values']
      step = lambda: model(input_ids=tok, use_cache=True, **{cache_kw: kv}, **keep)
      # DynamicCache grows in place: cut it back to the prefill untimed after each step
      # (a negative crop removes that many tokens in transformers 4.x and 5.x alike).
      reset = (lambda _: kv.crop(p - kv.get_seq_length())) if hasattr(kv, 'crop') else None
      rows.append(dict(base, phase='decode', tokens=p, cache_len=p + 1,
                       **time_fn(step, iters, warmup, sync, reset)))
  del model
  if dev == 'cuda':
    torch.cuda.empty_cache()
  return rows


def bench_llm(cfg: LLMConfig, name: str, batch: int = 1, prefill: Iterable[int] = (128,),
              iters: int = 10, warmup: int = 2, dtype: str = 'float32', param_dtype: str = 'float32',
              cache_slack: int = 128, torch_ref: bool = False,
              attention: Iterable[str] = ('xla',)) -> list[Row]:
  """Rows of {model, impl, phase, tokens, cache_len, batch, dtype, params, device, ms_*}
  for our LLM (and transformers' when torch_ref): prefill of each length P into a cache of
  S = P + cache_slack slots, then one decode step at position P; ours once per attention
  implementation in `attention` ($NAVID_ATTENTION values, navid_jax.layers)."""
  prefill = list(prefill)
  attention = list(attention)
  for a in attention:
    if a not in layers.ATTENTION_IMPLS:
      raise ValueError(f'attention {a!r} unknown; expected some of {layers.ATTENTION_IMPLS}')
  key = jax.random.key(0)
  params = random_params(cfg, key, jnp.dtype(param_dtype))
  count = llm.param_count(params)
  dev = jax.devices()[0]
  rows = []
  for p, impl in [(p, a) for p in prefill for a in attention]:
    if p + cache_slack > cfg.max_len:
      raise ValueError(f'prefill {p} + cache_slack {cache_slack} exceeds {name} max_len {cfg.max_len}')
    s = p + cache_slack
    q_like = jax.ShapeDtypeStruct((batch, p, cfg.heads, cfg.head_dim), jnp.dtype(dtype))
    kv_like = jax.ShapeDtypeStruct((batch, s, cfg.kv_heads, cfg.head_dim), jnp.dtype(dtype))
    with layers.attention_choice(impl):
      used = layers.attention_impl(q_like, kv_like, kv_like)
    base = dict(model=name, impl=f'jax {jax.__version__} attention={used}', batch=batch, dtype=dtype,
                params=count, device=f'{dev.platform}:{dev.device_kind}')
    prefill_fn, decode_fn = _jax_fns(cfg, s, jnp.dtype(dtype))
    ids = jax.random.randint(jax.random.fold_in(key, p), (batch, p), 0, cfg.vocab_size)
    with layers.attention_choice(impl):  # jit traces on the first (untimed) call
      rows.append(dict(base, phase='prefill', tokens=p, cache_len=s,
                       **time_fn(lambda: prefill_fn(params, ids), iters, warmup, jax.block_until_ready)))
      _, cache = prefill_fn(params, ids)
    tok = jnp.zeros((batch, 1), jnp.int32)
    pos = jnp.full((batch, 1), p, jnp.int32)
    state = {'cache': cache}

    def step():  # the donated cache comes back and is fed to the next step (same slot P)
      logits, state['cache'] = decode_fn(params, tok, pos, state['cache'])
      return logits

    with layers.attention_choice(impl):  # decode (T = 1) runs XLA's attention in any case
      rows.append(dict(base, phase='decode', tokens=p, cache_len=s,
                       **time_fn(step, iters, warmup, jax.block_until_ready)))
    del cache, state
  del params
  if torch_ref:
    rows += _torch_rows(cfg, name, batch, prefill, iters, warmup, dtype)
  return rows


def format_table(rows: list[Row]) -> str:
  cols = ['model', 'impl', 'phase', 'tokens', 'cache_len', 'batch', 'dtype', 'params', 'ms_median', 'ms_min']
  cells = [[_fmt(r.get(c, '')) for c in cols] for r in rows]
  widths = [max(len(c), *(len(x[i]) for x in cells)) if cells else len(c) for i, c in enumerate(cols)]
  line = lambda xs: '  '.join(x.ljust(w) for x, w in zip(xs, widths))
  return '\n'.join([line(cols), line(['-' * w for w in widths])] + [line(x) for x in cells])


def _fmt(v: Any) -> str:
  if isinstance(v, float):
    return f'{v:.3f}'
  if isinstance(v, int) and v >= 10_000:
    return f'{v / 1e6:.2f}M'
  return str(v)


class _Rows(list):
  """The result rows; each group added with += is also printed at once (flushed), so a
  benchmark killed by a time limit keeps in its log what it had measured."""

  def __iadd__(self, new):
    for r in new:
      print('row: ' + '  '.join(f'{k}={r[k]}' for k in ('model', 'impl', 'phase', 'tokens', 'ms_median')
                                if k in r), flush=True)
    self.extend(new)
    return self


def main(argv: list[str] | None = None,
         hooks: Iterable[Callable[[argparse.Namespace], list[Row]]] | None = None) -> dict[str, Any]:
  """CLI entry: prints the table, writes JSON to --out, returns the result dict.
  `hooks` add rows from the parsed args; None (default) = the full-NaVid rows of
  `bench_navid.navid_rows` (encode_frames, full_step); () = LLM rows only."""
  if hooks is None:
    from navid_jax.bench_navid import navid_rows  # imports this module: import here
    hooks = (navid_rows,)
  on_gpu = jax.devices()[0].platform == 'gpu'
  ap = argparse.ArgumentParser(prog='bench model', description=__doc__.split('\n')[0])
  ap.add_argument('--presets', default='tiny,small,base' if on_gpu else 'tiny',
                  help='comma list of presets whose LLM to time (navid_7b: see --navid7b)')
  ap.add_argument('--prefill', default='128', help='comma list of prefill lengths for presets')
  ap.add_argument('--batch', type=int, default=1)
  ap.add_argument('--iters', type=int, default=10)
  ap.add_argument('--warmup', type=int, default=2)
  ap.add_argument('--dtype', default='bfloat16' if on_gpu else 'float32',
                  choices=['float32', 'bfloat16', 'float16'], help='compute dtype')
  ap.add_argument('--cache-slack', type=int, default=128, help='cache slots beyond the prefill')
  ap.add_argument('--navid7b', choices=['auto', 'on', 'off'], default='auto',
                  help='time the navid_7b LLM with random bf16 weights (auto: on a GPU)')
  ap.add_argument('--navid7b-prefill', default='512,1536')
  ap.add_argument('--attention', default='auto,xla' if on_gpu else 'xla',
                  help='comma list of attention implementations for the navid_7b LLM rows '
                       f'(NAVID_ATTENTION values {layers.ATTENTION_IMPLS}; auto = cuDNN flash where it applies)')
  ap.add_argument('--torch', choices=['auto', 'on', 'off'], default='auto',
                  help='transformers reference beside ours (auto: when torch imports)')
  ap.add_argument('--out', default='bench_model.json')
  args = ap.parse_args(argv)
  ints = lambda s: [int(x) for x in s.split(',') if x]
  torch_ref = args.torch != 'off'
  if args.torch == 'on':
    import torch  # noqa: F401  (fail loudly when asked for and missing)
  dev = jax.devices()[0]
  print(f'device: {dev.platform}:{dev.device_kind}  (jax {jax.__version__})', flush=True)
  rows = _Rows()
  for name in [x for x in args.presets.split(',') if x]:
    if name not in PRESETS:
      raise SystemExit(f'unknown preset {name!r}; expected one of {sorted(PRESETS)}')
    rows += bench_llm(PRESETS[name].llm, f'{name}.llm', args.batch, ints(args.prefill), args.iters,
                      args.warmup, args.dtype, 'float32', args.cache_slack, torch_ref)
  if args.navid7b == 'on' or (args.navid7b == 'auto' and on_gpu):
    cfg = PRESETS['navid_7b'].llm
    rows += bench_llm(cfg, 'navid_7b.llm', args.batch, ints(args.navid7b_prefill), args.iters,
                      args.warmup, 'bfloat16', 'bfloat16', args.cache_slack, torch_ref,
                      [a for a in args.attention.split(',') if a])
  for hook in hooks:
    rows += hook(args)
  rows = list(rows)
  result = {'device': f'{dev.platform}:{dev.device_kind}', 'jax': jax.__version__,
            'args': vars(args), 'rows': rows}
  print(f'device: {result["device"]}  (jax {jax.__version__})')
  print(format_table(rows))
  with open(args.out, 'w') as f:
    json.dump(result, f, indent=1)
  print(f'wrote {args.out}')
  return result


if __name__ == '__main__':
  main()
