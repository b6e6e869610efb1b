"""Agent benchmark (issue 5): per-step latency of the incremental agent against history
length, beside a NaVid-style no-cache baseline, and batched steps/s.

Axis legend: B episodes, h history frames, S cache slots, L layers, K kv heads, H head
dim, T sequence tokens, La answer tokens (greedy's most), Lc tokens of the longest candidate
answer, Ln candidate tokens in a query's LLM pass (`actions.candidate_layout`), A actions, Ls suffix tokens, Nh
history tokens.

Latency (`--preset`, default navid_7b: EVA ViT-g/14 at 224 px + Vicuna-7B, random bf16
weights made on device), B = 1, at each history length h of `--hist`:
  (a) greedy      ours: one frame through the vision stack, its tokens appended to the
                  ring, the suffix over the cached prefix, La greedy tokens with the KV
                  cache, then the regex parser through `jax.pure_callback` (timed as is:
                  that host round trip is part of the real cost)
                  (`AgentConfig.greedy_tree`: the candidates ride along in the suffix's
                  pass; random weights never answer one of them, so this row always
                  pays the token-by-token fallback after that pass)
  (a') greedy_in_tree  the same compiled step with the fallback switched off: the cost of
                  greedy decoding when the model's answer is an action sentence, which a
                  trained model's nearly always is (its answers are then exactly
                  greedy's; with random weights only its time means anything)
  (b) candidates  ours: as (a), but all A answer sentences scored in one batched pass
                  (`AgentConfig.prune_candidates`: only the candidate tokens a choice of
                  the answer trie is predicted from)
  (b') candidates_all  (b) with every candidate token an answer token is predicted from
                  fed (prune_candidates off; the same scores: the pruning's baseline)
  (c) baseline    NaVid-style: all h + 1 frames through ViT + Q-Former + pooling, the whole
                  `build_step` sequence prefilled from scratch, then the same greedy decode
                  and parser
The history is built without h query steps: `act` runs h times with a one-primitive queue
pending (so it only encodes the frame and appends it, the agent's own append path); each
timed call then starts from t = h with an empty queue (a query step), and `t`, `steps`,
the queue and `done` are rewound untimed after it, so every iteration is the same step.
The state is donated to the timed call (as inside `lax.scan`).

Throughput (`--throughput-preset`: small on a GPU, candidate decoding) for B in `--batches`:
  scan   `--scan-steps` act() calls in one jitted `lax.scan`, forced non-stop actions of
         1..M primitives (a query about every second step, as in real episodes): steps/s
  query  one query step per call (as (b)): steps/s = B / latency

Floor: one read of all parameter bytes per step at `--bandwidth` B/s (and of the LLM's
alone, and with one read of the KV cache); printed with the ratio of (b) to it.
Timing: `--warmup` untimed calls (compilation), then the median of `--iters`.
"""
from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import traceback
import warnings
from typing import Any, Callable

from navid_jax import bench_model  # sets XLA_PYTHON_CLIENT_PREALLOCATE before JAX starts

import jax
import jax.numpy as jnp
import numpy as np

from navid_jax import actions, llm, profiling
from navid_jax import agent as agent_lib
from navid_jax.bench_navid import (BENCH_INSTRUCTION, bench_tokenizer, frame_encoders, instruction_arrays,
                                   param_bytes, random_frames, random_navid_params)
from navid_jax.bench_reencode import baseline_fn, time_baseline
from navid_jax.config import PRESETS, NaVidConfig, override

Row = dict[str, Any]
warnings.filterwarnings('ignore', message='Some donated buffers were not usable')


def cache_info(ag: agent_lib.Agent, batch: int = 1) -> dict[str, Any]:
  """Slot layout and bytes of the agent's KV cache (k and v) for `batch` episodes."""
  c = ag.cfg.llm
  per_slot = c.depth * 2 * c.kv_heads * c.head_dim * jnp.dtype(ag.cfg.compute_dtype).itemsize
  return dict(P=ag.P, C=ag.C, R=ag.R, Nh=ag.nh, Ls=ag.Ls, A=ag.A, La=ag.La, Lc=ag.Lc, Ln=ag.Ln, Lf=ag.Lf, S=ag.S,
              ring0=ag.ring0,
              bytes_per_slot=per_slot,
              bytes_per_episode=ag.S * per_slot, bytes=batch * ag.S * per_slot)


class Recorder(list):
  """The result rows: each appended row is printed at once and the JSON at `path`
  rewritten, so a run cut short (time limit, OOM kill) still leaves its figures."""

  def __init__(self, path: str, header: dict[str, Any]):
    super().__init__()
    self.path, self.header = path, header

  def append(self, row: Row) -> None:
    super().append(row)
    print(_line(row), flush=True)
    self.dump()

  def result(self) -> dict[str, Any]:
    return {**self.header, 'summary': summary(self, self.header.get('floor')), 'rows': list(self)}

  def dump(self) -> None:
    with open(self.path, 'w') as fh:
      json.dump(self.result(), fh, indent=1, default=str)


class _InTreeAgent(agent_lib.Agent):
  """Times greedy decoding's in-tree path: the token-by-token fallback never runs."""

  def _tree_fallback(self, miss_B):
    return jnp.zeros((), bool)


class _Bench:
  """One preset's model, tokenizer and agents, with donated act() calls."""

  def __init__(self, cfg: NaVidConfig, param_dtype: str, max_steps: int, seed: int = 0,
               suffix_instruction_len: int = 0):
    self.cfg = cfg
    self.key = jax.random.key(seed)
    self.params = random_navid_params(cfg, self.key, param_dtype)
    self.tok = bench_tokenizer(cfg.llm.vocab_size)
    self.ins = self.tok.encode_instruction(BENCH_INSTRUCTION, cfg.max_instruction_len)
    if suffix_instruction_len < 0:  # fit the benchmark instruction, rounded up to 16 tokens
      suffix_instruction_len = min(cfg.max_instruction_len, -(-len(self.ins) // 16) * 16)
    acfg = lambda d: agent_lib.AgentConfig(decode=d, max_steps=max_steps,
                                           suffix_instruction_len=suffix_instruction_len)
    self.agents = {d: agent_lib.Agent(cfg, self.tok, acfg(d)) for d in ('candidates', 'greedy')}
    self.agents['greedy_in_tree'] = _InTreeAgent(cfg, self.tok, acfg('greedy'))
    self.agents['candidates_all'] = agent_lib.Agent(cfg, self.tok, dataclasses.replace(
        acfg('candidates'), prune_candidates=False))  # (b) with every candidate token fed
    self.step = {d: jax.jit(a.act_fn, donate_argnums=1) for d, a in self.agents.items()}
    s = cfg.vision.image_size
    self.frames = random_frames(seed + 7, (4, 1, s, s, 3))
    self._baseline = None

  @property
  def baseline(self) -> Callable:
    """The jitted NaVid-style baseline query of this model (`baseline_fn`), made once."""
    if self._baseline is None:
      self._baseline = baseline_fn(self)
    return self._baseline

  def reset(self, batch: int) -> agent_lib.AgentState:
    return self.agents['candidates'].reset(self.params, [self.ins] * batch)

  def fill(self, state: agent_lib.AgentState, frames: int) -> agent_lib.AgentState:
    """Append `frames` frames through act()'s no-query path (a primitive is pending)."""
    b, m = state.t.shape[0], state.queue.shape[1]
    q = np.full((b, m), -1, np.int32)
    q[:, 0] = actions.FORWARD
    for i in range(frames):  # setup, untimed: reuses the timed step's executable (no extra compile)
      state = state._replace(queue=jnp.asarray(q), qlen=jnp.ones((b,), jnp.int32),
                             done=jnp.zeros((b,), bool), steps=jnp.zeros((b,), jnp.int32))
      fr = jnp.broadcast_to(self.frames[i % 4], (b,) + self.frames.shape[2:])
      state, _, info = self.step['candidates'](self.params, state, fr, jax.random.fold_in(self.key, i))
    return rewind(state, int(state.t[0]))

  def time_query(self, decode: str, state: agent_lib.AgentState, iters: int, warmup: int) -> dict:
    """Median latency of one query step from `state` (consumed), rewound after each call."""
    h = int(state.t[0])
    b = state.t.shape[0]
    fr = jnp.broadcast_to(self.frames[0], (b,) + self.frames.shape[2:])
    box = {'st': state}

    def call():
      box['st'], prim, info = self.step[decode](self.params, box['st'], fr, self.key)
      return box['st'].cache.k[0], prim, info

    def after(out):
      box['st'] = rewind(box['st'], h)

    res = bench_model.time_fn(call, iters, warmup, jax.block_until_ready, after)
    _, _, info = call()
    if not bool(np.all(np.asarray(info.queried))):
      raise RuntimeError(f'timed step at t={h} did not query every episode: {np.asarray(info.queried)}')
    del box
    if not decode.startswith('candidates'):  # did the model's greedy answer parse (be a candidate)?
      res['answer_valid'] = float(np.mean(~np.asarray(info.invalid)))
      res['one_pass'] = float(np.mean(np.asarray(info.one_pass)))  # answered in the candidate tree
    return res


def rewind(state: agent_lib.AgentState, t: int) -> agent_lib.AgentState:
  """The state at frame t with an empty queue, not done, no step counted: a query step."""
  b, m = state.queue.shape
  return state._replace(t=jnp.full((b,), t, jnp.int32), steps=jnp.zeros((b,), jnp.int32),
                        queue=jnp.full((b, m), -1, jnp.int32), qlen=jnp.zeros((b,), jnp.int32),
                        done=jnp.zeros((b,), bool))


def _error(row: Row, e: Exception) -> Row:
  gc.collect()
  return dict(row, error=f'{type(e).__name__}: {e}'[:2000], trace=traceback.format_exc(limit=6)[-3000:])


# The run's model (kept after `main` returns, so tests reuse its compiled steps).
_BENCHES: dict[tuple, _Bench] = {}


def get_bench(args, cfg: NaVidConfig, param_dtype: str | None) -> _Bench:
  """One `_Bench` per (config, weight dtype) in a run, so compiled steps are shared."""
  pdt = param_dtype or ('float32' if cfg.dtype == 'float32' else cfg.dtype)
  max_steps = max(max(args.hist or [1]), args.scan_steps) + 16
  sil = getattr(args, 'suffix_instruction_len', 0)
  k = (cfg, pdt, max_steps, sil)
  if k not in _BENCHES:
    _BENCHES.clear()  # one model on the device at a time
    gc.collect()
    _BENCHES[k] = _Bench(cfg, pdt, max_steps, suffix_instruction_len=sil)
  return _BENCHES[k]


def step_costs(bench: _Bench, peak_flops: float, bandwidth: float) -> dict[str, dict[str, float]]:
  """Per-mode lower bounds of one query step of ours: LLM passes (each reads every LLM
  weight once: one pass over append + suffix (+ candidates), then up to La - 1 decode
  steps for greedy), tokens through
  the LLM, and the approximate matmul FLOPs (2 x weights x tokens; attention left out)
  as times at `bandwidth` B/s and `peak_flops` FLOP/s."""
  cfg, ag, p = bench.cfg, bench.agents['candidates'], bench.params
  n = lambda t: sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(t))
  head = cfg.llm.vocab_size * cfg.llm.width
  body = n(p['llm']) - head * (1 if cfg.llm.tie_embeddings else 2)
  vis_flops = 2 * n(p['vision']) * (cfg.vision.num_patches + 1) + 2 * n(p.get('qformer', {})) * (
      cfg.qformer.num_queries + cfg.max_instruction_len) + 2 * n(p['projector']) * ag.nc
  llm_bytes = param_bytes(p['llm'])
  other_bytes = param_bytes(p) - llm_bytes
  out = {}
  # The query is one LLM pass over [history append, suffix, (Ln candidate tokens)]; greedy then
  # runs at most La - 1 one-token decode passes (none on the last token picked).
  # With greedy_tree the candidates are in the first pass too; (a') stops there.
  tree, cand = ag.Lf, ag.Ln  # greedy's tree feeds every candidate token; (b) only the trie's choices
  modes = (('greedy', ag.La, ag.nh + ag.Ls + tree + ag.La - 1, 1 + tree + ag.La - 1),
           ('greedy_in_tree', 1, ag.nh + ag.Ls + tree, 1 + tree),
           ('candidates', 1, ag.nh + ag.Ls + cand, 1 + cand),
           ('candidates_all', 1, ag.nh + ag.Ls + tree, 1 + tree))
  for mode, passes, tokens, logit_tokens in modes:
    flops = 2 * body * tokens + 2 * head * logit_tokens + vis_flops
    out[mode] = dict(llm_passes=passes, llm_tokens=tokens, flops=float(flops),
                     read_floor_ms=(passes * llm_bytes + other_bytes) / bandwidth * 1e3,
                     flop_floor_ms=flops / peak_flops * 1e3)
  return out


def latency_section(args, cfg: NaVidConfig, rows: Recorder) -> None:
  """(a), (b), (c) at each history length; appends rows; puts cache and floor info in
  the recorder's header."""
  hist = sorted(set(args.hist))
  bench = get_bench(args, cfg, args.param_dtype)
  ag = bench.agents['candidates']
  c = cache_info(ag)
  rows.header.update(cache=c, param_dtype=jnp.dtype(jax.tree_util.tree_leaves(bench.params)[0].dtype).name)
  print(f'[{args.preset}] cache: S = P + Ls + max(Lf, La) + (C+1)*Nh, rounded up to 8 = {c["P"]} + {c["Ls"]} + '
        f'max({c["Lf"]}, {c["La"]}) + {c["R"]}*{c["Nh"]} -> {c["S"]} slots x {c["bytes_per_slot"] / 2**20:.3f} MiB = '
        f'{c["bytes_per_episode"] / 2**30:.3f} GiB per episode', flush=True)
  if hist[-1] > ag.C:
    print(f'warning: history {hist[-1]} > ring capacity {ag.C}: the window holds only {ag.C} frames')
  pb, lb = param_bytes(bench.params), param_bytes(bench.params['llm'])
  rows.header['floor'] = {
      'param_bytes': pb, 'llm_param_bytes': lb, 'bandwidth': args.bandwidth, 'peak_flops': args.peak_flops,
      'floor_ms': pb / args.bandwidth * 1e3, 'floor_llm_ms': lb / args.bandwidth * 1e3,
      'floor_with_cache_ms': (pb + c['bytes_per_episode']) / args.bandwidth * 1e3,
      'ours': step_costs(bench, args.peak_flops, args.bandwidth)}
  floor = rows.header['floor']
  base = dict(section='latency', preset=args.preset, batch=1, dtype=cfg.dtype)
  if getattr(args, 'parts', False):
    parts_rows(bench, base, rows, args.iters, args.warmup, getattr(args, 'profile', False))
  ours = [m for m in ('greedy', 'greedy_in_tree', 'candidates', 'candidates_all') if m in args.modes]
  state = bench.reset(1) if ours else None
  done = 0
  for h in hist:
    if ours:
      try:
        state = bench.fill(state, h - done)
        done = h
      except Exception as e:  # noqa: BLE001
        rows.append(_error(dict(base, mode='fill', hist=h), e))
        ours = []
    for mode in ours:
      row = dict(base, mode=f'ours_{mode}', hist=h, llm_tokens=floor['ours'][mode]['llm_tokens'],
                 kv_slots=ag.ring0 + min(h + 1, ag.R) * ag.nh)  # the keys its query reads (of S)
      try:
        work = jax.tree_util.tree_map(jnp.copy, state)
        r = bench.time_query(mode, work, args.iters, args.warmup)
        row.update(r, floor_ratio=r['ms_median'] / floor['floor_ms'])
      except Exception as e:  # noqa: BLE001
        row = _error(row, e)
      rows.append(row)
    if 'baseline' in args.modes:
      row = dict(base, mode='baseline_greedy', hist=h, frames=h + 1)
      try:
        r, n = time_baseline(bench, h, args.iters, args.warmup)
        row.update(r, llm_tokens=n + ag.La)
      except Exception as e:  # noqa: BLE001
        row = _error(row, e)
      rows.append(row)
  del state


def parts_rows(bench: _Bench, base: Row, rows: Recorder, iters: int, warmup: int,
               profile: bool = False) -> None:
  """Where a query step's time goes, at B = 1: one frame through the vision tower alone and
  through the whole frame encoder (ViT, Q-Former, pooling, projector); and the LLM pass
  alone over as many tokens as (b)'s query (append + suffix + candidates) into a cache of
  the agent's S slots, all of them read (causal mask over the cache: the matmul sizes of a
  query, and the attention of one whose ring is full, past C+1 frames).
  With `profile`, each part's row also gets its kernel table (navid_jax.profiling)."""
  cfg, p = bench.cfg, bench.params
  ag = bench.agents['candidates']
  fr = bench.frames[0]
  ids, msk = instruction_arrays(cfg, bench.ins, 1)
  enc, vit = frame_encoders(cfg)
  t = ag.nh + ag.Ls + ag.Ln
  dt = cfg.compute_dtype
  emb = jax.random.normal(bench.key, (1, t, cfg.llm.width), dt)
  pos = jnp.arange(ag.S - t, ag.S, dtype=jnp.int32)[None]
  mask = jnp.arange(ag.S)[None, None, :] <= pos[:, :, None]
  llm_pass = jax.jit(lambda p, cache: llm.forward(p['llm'], cfg.llm, emb, pos, mask, cache, pos, dtype=dt,
                                                  return_logits=False)[2], donate_argnums=1)
  box = {}

  def llm_call():  # the cache is donated and handed back, as in act()
    box['c'] = llm_pass(p, box.get('c') or llm.init_cache(cfg.llm, 1, ag.S, dt))
    return box['c'].k

  calls = {'part_vision': lambda: vit(p, fr), 'part_encode_frames': lambda: enc(p, fr, ids, msk),
           'part_llm_pass': llm_call}
  for mode, call in calls.items():
    row = dict(base, mode=mode, **({'llm_tokens': t} if mode == 'part_llm_pass' else {}))
    try:
      row.update(bench_model.time_fn(call, iters, warmup, jax.block_until_ready))
      if profile:
        row.update(profiling.profiled(mode, call, iters))
    except Exception as e:  # noqa: BLE001
      row = _error(row, e)
    rows.append(row)
  box.clear()


def throughput_section(args, rows: Recorder) -> None:
  """steps/s of candidate decoding for B concurrent episodes (scan and query rows)."""
  name = args.throughput_preset
  cfg = _config(name, args.set if name == args.preset else [])
  if args.throughput_dtype:
    cfg = dataclasses.replace(cfg, dtype=args.throughput_dtype)
  k = args.scan_steps
  same = name == args.preset and cfg == _config(args.preset, args.set)
  bench = get_bench(args, cfg, args.param_dtype if same else None)
  ag = bench.agents['candidates']
  s = cfg.vision.image_size
  period = list(range(1, ag.A))  # every non-stop action: 1..M primitives each

  @jax.jit
  def run(params, st, frames_KB, keys_K, forced_KB):
    def body(st, x):
      st, prim, info = ag.act_fn(params, st, *x)
      return st, info.queried
    st, queried = jax.lax.scan(body, st, (frames_KB, keys_K, forced_KB))
    return st.t, queried

  for b in args.batches:
    base = dict(section='throughput', preset=name, batch=b, dtype=cfg.dtype,
                cache_bytes=cache_info(ag, b)['bytes'])
    row = dict(base, mode='scan', steps=k)
    try:
      st0 = bench.reset(b)
      frames = random_frames(1000 + b, (k, b, s, s, 3))
      keys = jax.random.split(bench.key, k)
      forced = jnp.asarray(np.array([[period[(i + j) % len(period)] for j in range(b)] for i in range(k)],
                                    np.int32))
      r = bench_model.time_fn(lambda: run(bench.params, st0, frames, keys, forced), args.iters,
                              args.warmup, jax.block_until_ready)
      _, queried = run(bench.params, st0, frames, keys, forced)
      row.update(r, steps_per_s=b * k / (r['ms_median'] / 1e3),
                 queries_per_step=float(np.asarray(queried).mean()))
    except Exception as e:  # noqa: BLE001
      row = _error(row, e)
    rows.append(row)
    row = dict(base, mode='query')
    try:
      r = bench.time_query('candidates', bench.reset(b), args.iters, args.warmup)
      row.update(r, steps_per_s=b / (r['ms_median'] / 1e3))
    except Exception as e:  # noqa: BLE001
      row = _error(row, e)
    rows.append(row)


COLS = ('section', 'preset', 'mode', 'hist', 'batch', 'llm_tokens', 'kv_slots', 'ms_median', 'ms_min', 'steps_per_s',
        'floor_ratio', 'answer_valid', 'error')


def _cell(v: Any) -> str:
  if isinstance(v, float):
    return f'{v:.2f}' if v >= 1 else f'{v:.3f}'
  return '' if v is None else str(v)[:60]


def _line(row: Row) -> str:
  return '  '.join(f'{c}={_cell(row[c])}' for c in COLS if c in row)


def format_table(rows: list[Row]) -> str:
  """Fixed-width table of `COLS` (blank where a row lacks the column)."""
  cells = [[_cell(r.get(c)) for c in COLS] for r in rows]
  widths = [max([len(c)] + [len(x[i]) for x in cells]) for i, c in enumerate(COLS)]
  line = lambda xs: '  '.join(x.ljust(w) for x, w in zip(xs, widths)).rstrip()
  return '\n'.join([line(COLS), line(['-' * w for w in widths])] + [line(x) for x in cells])


def summary(rows: list[Row], floor: dict | None) -> dict[str, float]:
  """Issue 5's figures from the latency rows: each mode's ms at each history length, the
  growth from the shortest to the longest history, speedups over (c) at the longest, and
  (b) over the one-read floor."""
  ms = {(r['mode'], r['hist']): r['ms_median'] for r in rows
        if r.get('section') == 'latency' and 'ms_median' in r and 'hist' in r}
  hs = sorted({h for _, h in ms})
  out: dict[str, float] = {}
  if not hs:
    return out
  lo, hi = hs[0], hs[-1]
  get = lambda m, h: ms.get((m, h))
  for (m, h), v in sorted(ms.items()):
    out[f'{m}_ms_at_{h}'] = v
  for m in ('ours_candidates', 'ours_greedy', 'ours_greedy_in_tree', 'baseline_greedy'):
    if lo != hi and get(m, lo) and get(m, hi):
      out[f'{m}_growth_{lo}_to_{hi}'] = get(m, hi) / get(m, lo)
  for m in ('ours_candidates', 'ours_greedy', 'ours_greedy_in_tree'):
    if get(m, hi) and get('baseline_greedy', hi):
      out[f'speedup_{m}_vs_baseline_at_{hi}'] = get('baseline_greedy', hi) / get(m, hi)
  for h in hs:  # what pruning the candidate tokens gives (b)
    if get('ours_candidates', h) and get('ours_candidates_all', h):
      out[f'speedup_pruned_candidates_at_{h}'] = get('ours_candidates_all', h) / get('ours_candidates', h)
  if floor and get('ours_candidates', hi):
    out[f'ours_candidates_over_floor_at_{hi}'] = get('ours_candidates', hi) / floor['floor_ms']
  return out


def _config(name: str, sets: list[str]) -> NaVidConfig:
  if name not in PRESETS:
    raise SystemExit(f'unknown preset {name!r}; expected one of {sorted(PRESETS)}')
  return override(PRESETS[name], sets)


def _bytes(n: float) -> str:
  return f'{n / 1e9:.2f} GB' if n >= 1e8 else f'{n / 1e6:.2f} MB'


def main(argv: list[str] | None = None) -> dict[str, Any]:
  """CLI entry (`python -m experiments.bench agent`): prints the table, writes --out
  (rewritten after every row), returns the result dict."""
  on_gpu = jax.devices()[0].platform == 'gpu'
  ap = argparse.ArgumentParser(prog='bench agent', description=__doc__.split('\n')[0])
  ap.add_argument('--preset', default='navid_7b', help='latency preset (random weights)')
  ap.add_argument('--set', nargs='*', default=[], help="overrides of the latency preset, 'a.b=value'")
  ap.add_argument('--param-dtype', default=None, choices=['float32', 'bfloat16', 'float16'],
                  help='weight dtype of the latency preset (default: its compute dtype)')
  ap.add_argument('--hist', type=int, nargs='*', default=[10, 100, 300],
                  help='history lengths in frames (empty: skip the latency section)')
  ap.add_argument('--modes', nargs='+', default=['greedy', 'greedy_in_tree', 'candidates', 'baseline'],
                  choices=['greedy', 'greedy_in_tree', 'candidates', 'candidates_all', 'baseline'])
  ap.add_argument('--throughput-preset', default='small' if on_gpu else 'tiny',
                  help='preset of the steps/s rows (default: small on a GPU, tiny elsewhere)')
  ap.add_argument('--throughput-dtype', default='bfloat16' if on_gpu else None,
                  choices=['float32', 'bfloat16', 'float16'],
                  help="compute (and weight) dtype of the throughput preset (default: bfloat16 on a "
                       "GPU, else the preset's)")
  ap.add_argument('--batches', type=int, nargs='*', default=[1, 8, 64],
                  help='concurrent episodes (empty: skip the throughput section)')
  ap.add_argument('--scan-steps', type=int, default=32, help='act() calls per scan in the throughput rows')
  ap.add_argument('--suffix-instruction-len', type=int, default=0,
                  help="the agent's query-suffix room for instruction tokens (AgentConfig."
                       "suffix_instruction_len): 0 = the model's max_instruction_len, -1 = the "
                       'benchmark instruction rounded up to 16')
  ap.add_argument('--parts', action='store_true',
                  help='also time the vision tower and the whole frame encoder alone (B = 1)')
  ap.add_argument('--profile', action='store_true',
                  help="with --parts: each part's kernel table from JAX's profiler (the largest "
                       'kernels, their share of the device time, events per call)')
  ap.add_argument('--iters', type=int, default=10)
  ap.add_argument('--warmup', type=int, default=2)
  ap.add_argument('--bandwidth', type=float, default=3.0e12, help='memory bandwidth for the floor, B/s')
  ap.add_argument('--peak-flops', type=float, default=989e12,
                  help='dense matmul peak for the FLOP floor (H100 SXM bf16: 989e12)')
  ap.add_argument('--compile-cache', default=None,
                  help='directory for JAX\'s persistent compilation cache (reruns skip compiles)')
  ap.add_argument('--out', default='bench_agent.json')
  args = ap.parse_args(argv)
  for name, vals in (('hist', args.hist), ('batches', args.batches)):
    if any(v < 1 for v in vals):
      raise SystemExit(f'--{name} values must be >= 1, got {vals}')
  if args.iters < 1 or args.warmup < 0 or args.scan_steps < 1 or args.bandwidth <= 0 or args.peak_flops <= 0:
    raise SystemExit(f'need --iters >= 1, --warmup >= 0, --scan-steps >= 1, --bandwidth > 0, '
                     f'--peak-flops > 0; got {args.iters}, {args.warmup}, {args.scan_steps}, '
                     f'{args.bandwidth}, {args.peak_flops}')
  if args.compile_cache:
    jax.config.update('jax_compilation_cache_dir', args.compile_cache)
    jax.config.update('jax_persistent_cache_min_compile_time_secs', 1.0)
  dev = jax.devices()[0]
  device = f'{dev.platform}:{dev.device_kind}'
  print(f'device: {device}  (jax {jax.__version__})', flush=True)
  rows = Recorder(args.out, {'device': device, 'jax': jax.__version__, 'args': vars(args)})
  if args.hist:
    try:
      latency_section(args, _config(args.preset, args.set), rows)
    except Exception as e:  # noqa: BLE001
      rows.append(_error(dict(section='latency', preset=args.preset, mode='setup'), e))
  if args.batches:
    try:
      throughput_section(args, rows)
    except Exception as e:  # noqa: BLE001
      rows.append(_error(dict(section='throughput', preset=args.throughput_preset, mode='setup'), e))
  result = rows.result()
  print(f'\ndevice: {device}  (jax {jax.__version__}); greedy rows include the host parser\'s '
        f'jax.pure_callback round trip')
  print(format_table(rows))
  if 'floor' in result:
    f = result['floor']
    print(f'floor: one read of {_bytes(f["param_bytes"])} of weights at {f["bandwidth"] / 1e12:.2f} TB/s = '
          f'{f["floor_ms"]:.3f} ms (LLM alone {f["floor_llm_ms"]:.3f} ms; + one KV-cache read '
          f'{f["floor_with_cache_ms"]:.3f} ms)')
    for m, c in f['ours'].items():
      print(f'  ours {m}: {c["llm_passes"]} LLM passes (one weight read each) -> '
            f'{c["read_floor_ms"]:.3f} ms; '
            f'{c["llm_tokens"]} LLM tokens, {c["flops"] / 1e12:.2f} TFLOP -> {c["flop_floor_ms"]:.3f} ms '
            f'at {f["peak_flops"] / 1e12:.0f} TFLOP/s')
  for k, v in result['summary'].items():
    print(f'{k}: {v:.3f}')
  for r in rows:
    if r.get('mode', '').startswith('part_') and 'ms_median' in r:
      print(f'{r["mode"]}_ms: {r["ms_median"]:.3f}')
  rows.dump()
  print(f'wrote {args.out}')
  return result


if __name__ == '__main__':
  main()
