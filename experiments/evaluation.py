"""The evaluator behind `python -m experiments.evaluate`: a NaVid checkpoint or a baseline
on N episodes per split, batched on the device, with VLN-CE metrics at two success radii.

Axis legend: B worlds of a batch, T = sim max_steps primitive steps, H = W image size,
K recorded episodes (the first `videos` of each split).

What acts (`Policy.kind`):
  agent    the incremental NaVid agent of a run directory (`run_dirs.load_agent`); decode
           'candidates' (valid by construction) or 'greedy' (regex-parsed; an answer that
           does not parse is counted invalid and executed as stop, `Info.invalid`).
  random   each step STOP with probability `stop_prob` (default 0.01), else FORWARD /
           LEFT / RIGHT uniformly; keys per episode index, so a world's actions do not
           depend on the batch it runs in.
  forward  FORWARD at every step.
  expert   the oracle (`sim.expert`, as in `pipeline.collect_oracle`): the upper bound.
           With `expert_noise` p > 0, each step's primitive is replaced, with chance p, by
           a uniformly random move (forward / left / right; its own key stream per
           episode), or with `expert_noise_move='forward'` by FORWARD (a policy biased to
           drive on), and the expert replans from wherever that leaves it: how much
           per-step disagreement with the expert a policy can afford (experiments/RESULTS.md).
  seq2seq  'seq2seq-rgb', the paper's RGB-Seq2Seq (`navid_jax.seq2seq`) from its run
           directory (`run_dirs.load_seq2seq`, trained by `python -m experiments.train_seq2seq`):
           argmax over 4 primitives each step, its GRU state carried through the scan.
Every policy runs under the same rules: one `lax.scan` of T steps; at step T-1 the
action is forced to STOP (the agent's own step-cap rule, applied to the baselines too,
so an episode that reaches the cap counts as stopped where it stands, as in NaVid's
evaluation); a finished world is stepped with no-ops. The final env states give the
metrics at both radii (`sim.env.episode_metrics`) and the tracks.

Timing: the rollout is compiled ahead of time (`compile_s`), then run and waited for
(`rollout_s`). `sec_per_batched_step` = rollout_s / (T x batches): one step of all B
worlds; `sec_per_episode_step` = rollout_s / (T x B x batches): the brief's wall / (steps x
episodes), where steps is the scan length T (finished worlds included) and padded
rows of a last partial batch count as episodes.
An episode the env rejects (state.error: an invalid sample) is recorded with error=true
and left out of the means (`sampler_failures`; pipeline.worlds already skips such samples).
Determinism: numbers depend only on (policy, split, episodes, seed, sim config, batch
size); timings are the only fields that differ between runs.

Trajectory summaries (`--summaries N`, the paper's instruction reasoning, NaVid runs only):
`experiments.summaries`, run per route split by `run_evaluation`.
"""
from __future__ import annotations

import dataclasses
import functools
import os
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from experiments import eval_report, pipeline
from experiments.eval_report import rkey
from experiments import summaries as summaries_lib
from navid_jax import actions
from navid_jax import seq2seq as s2s_lib
from sim import config as sim_config
from sim import env as env_lib
from sim import episodes as ep_lib
from sim import metrics as metrics_lib
from sim.config import SimConfig

SPLITS = ('val_seen', 'val_unseen', 'val_unseen_rxr', 'objectnav')
RADII = (1.0, 3.0)
BASELINES = ('random', 'forward', 'expert', 'seq2seq-rgb')
TRAINED_BASELINES = ('seq2seq-rgb',)   # need their run directory (`run_dirs.load_seq2seq`)
PRIMITIVE_NAMES = {sim_config.STOP: 'stop', sim_config.FORWARD: 'forward',
                   sim_config.LEFT: 'turn left', sim_config.RIGHT: 'turn right'}


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
  """What acts. kind: 'agent' (agent + params) or a baseline name; source: provenance for
  the report (run_dir, step, decode)."""
  name: str
  kind: str
  agent: Any = None
  params: Any = None
  stop_prob: float = 0.01
  source: dict = dataclasses.field(default_factory=dict)
  expert_noise: float = 0.0
  expert_noise_move: str = 'random'
  instruction: str = 'own'   # what a trained policy reads (`INSTRUCTIONS`, `with_instruction`)


NOISE_MOVES = ('random', 'forward')
# The instruction a trained policy reads in an episode: its own, or the next episode's of the
# same batch (another route, usually another house): the unimodal ablation of VLN (Thomason
# et al., NAACL 2019), in the form that keeps the text's length and words in distribution.
# A policy that scores the same with another route's instruction does not follow its own.
# (No empty-instruction variant: the tokenizer and the agent refuse an instruction without
# tokens, and any stand-in text would be a choice of ours, not an absence.)
INSTRUCTIONS = ('own', 'other')


def with_instruction(policy: Policy, mode: str) -> Policy:
  """`policy` reading `mode`'s instruction (`INSTRUCTIONS`); only trained policies read one."""
  if mode not in INSTRUCTIONS:
    raise ValueError(f'instruction mode {mode!r} unknown; expected one of {INSTRUCTIONS}')
  if mode == 'own':
    return policy
  if policy.kind not in ('agent', 'seq2seq'):
    raise ValueError(f'instruction mode {mode!r} applies to a trained policy (a NaVid run or seq2seq-rgb), '
                     f'not the {policy.kind!r} baseline, which reads no instruction')
  return dataclasses.replace(policy, name=f'{policy.name}-instr-{mode}', instruction=mode,
                             source=dict(policy.source, instruction=mode))


def read_texts(policy: Policy, texts: list[str]) -> list[str]:
  """The instructions the policy reads in a batch of episodes with `texts` (`INSTRUCTIONS`)."""
  if policy.instruction == 'own':
    return list(texts)
  if len(texts) < 2:
    raise ValueError(f"instruction mode 'other' needs batches of at least 2 episodes, got {len(texts)}")
  return list(texts[1:]) + [texts[0]]


def baseline_policy(name: str, stop_prob: float = 0.01, expert_noise: float = 0.0,
                    expert_noise_move: str = 'random') -> Policy:
  """A baseline by name (`BASELINES`, but not the trained ones: `run_dirs.load_seq2seq`); stop_prob is
  the random baseline's per-step STOP chance, expert_noise the expert's per-step chance of a
  random move instead of its own."""
  if name in TRAINED_BASELINES:
    raise ValueError(f'baseline {name!r} is a trained policy: load it from its run directory '
                     f'(run_dirs.load_seq2seq; CLI: --baseline {name} --run-dir DIR)')
  if name not in BASELINES:
    raise ValueError(f'unknown baseline {name!r}; expected one of {BASELINES}')
  if not 0.0 <= stop_prob <= 1.0:
    raise ValueError(f'random stop probability must lie in [0, 1], got {stop_prob}')
  if not 0.0 <= expert_noise <= 1.0:
    raise ValueError(f'expert noise must lie in [0, 1], got {expert_noise}')
  if expert_noise and name != 'expert':
    raise ValueError(f'expert noise {expert_noise} applies to the expert baseline only, not {name!r}')
  if expert_noise_move not in NOISE_MOVES:
    raise ValueError(f'expert noise move {expert_noise_move!r} unknown; expected one of {NOISE_MOVES}')
  if expert_noise:
    tag = '' if expert_noise_move == 'random' else f'-{expert_noise_move}'
    return Policy(f'expert-noise{expert_noise:g}{tag}', name, expert_noise=expert_noise,
                  expert_noise_move=expert_noise_move,
                  source={'baseline': name, 'expert_noise': expert_noise, 'expert_noise_move': expert_noise_move})
  return Policy(name, name, stop_prob=stop_prob, source={'baseline': name, 'stop_prob': stop_prob})


def seq2seq_policy(cfg: s2s_lib.Seq2SeqConfig, tok, params, source: dict | None = None) -> Policy:
  """The seq2seq-rgb Policy of params (training's evaluations and `run_dirs.load_seq2seq`)."""
  return Policy(f'seq2seq-rgb@{(source or {}).get("step", "?")}', 'seq2seq', s2s_lib.Seq2SeqAgent(cfg, tok),
                params, source=dict(baseline='seq2seq-rgb', **(source or {})))


# ---- the batched rollout ---------------------------------------------------------------

def _random_prims(keys_B, t, stop_prob: float):
  """Random baseline primitives i32[B] at step t: STOP w.p. stop_prob, else uniform turn/forward."""
  k = jax.vmap(lambda k: jax.random.fold_in(k, t))(keys_B)
  u = jax.vmap(lambda k: jax.random.uniform(k, (2,)))(k)
  move = 1 + jnp.minimum(jnp.floor(u[:, 1] * 3), 2).astype(jnp.int32)
  return jnp.where(u[:, 0] < stop_prob, sim_config.STOP, move)


def _noisy(prims, keys_B, t, noise: float, move: str = 'random'):
  """prims, each replaced w.p. `noise` by a uniform random move, or by FORWARD with
  move='forward' (its own key stream)."""
  k = jax.vmap(lambda k: jax.random.fold_in(jax.random.fold_in(k, 104_729), t))(keys_B)
  u = jax.vmap(lambda k: jax.random.uniform(k, ()))(k)
  if move == 'forward':
    other = jnp.full_like(prims, sim_config.FORWARD)
  else:
    other = _random_prims(jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys_B), t, 0.0)
  return jnp.where(u < noise, other, prims)


@functools.lru_cache(maxsize=None)
def _rollout_fn(scfg: SimConfig, kind: str, agent, stop_prob: float, n_rec: int, noise: float = 0.0,
                noise_move: str = 'random'):
  """jit of run(params, scenes_B, episodes_B, agent_state, key, keys_B) -> dict (see `rollout`)."""
  _, step, observe, expert_setup, expert = pipeline._world_fns(scfg)
  T = scfg.max_steps

  def run(params, scenes, eps, ast, key, keys_B):
    state = jax.vmap(lambda s, e: env_lib.reset(s, e, scfg))(scenes, eps)
    b = eps.start.shape[0]
    occ, fields = expert_setup(scenes, eps) if kind == 'expert' else (None, None)

    def body(c, t):
      state, ast, idx = c
      live = ~state.done
      queried = invalid = one_pass = jnp.zeros((b,), bool)
      act = jnp.full((b,), -1, jnp.int32)
      frame = None
      if kind == 'agent':
        frame = observe(state)
        ast, prim, info = agent.act_fn(params, ast, frame, jax.random.fold_in(key, t))
        queried, invalid, act, one_pass = info.queried, info.invalid, info.action, info.one_pass
      elif kind == 'seq2seq':
        frame = observe(state)
        ast, prim, _ = agent.act_fn(params, ast, frame)
        queried = jnp.ones((b,), bool)   # every step is one decision of the policy
      elif kind == 'expert':
        prim, idx = expert(occ, fields, eps, state.pose, idx)
        if noise:
          prim = _noisy(prim, keys_B, t, noise, noise_move)
      elif kind == 'forward':
        prim = jnp.full((b,), sim_config.FORWARD, jnp.int32)
      else:
        prim = _random_prims(keys_B, t, stop_prob)
      prim = pipeline.executed(prim, live, t, scfg)
      if n_rec == 0:
        rec = jnp.zeros((0, scfg.image_size, scfg.image_size, 3), jnp.uint8)
      else:
        rec = frame[:n_rec] if frame is not None else observe(jax.tree.map(lambda x: x[:n_rec], state))
      state = step(state, prim)
      return (state, ast, idx), (prim, live, queried & live, invalid & live, act, rec, one_pass & live)

    init = (state, ast, jnp.zeros((b,), jnp.int32))
    (state, _, _), ys = jax.lax.scan(body, init, jnp.arange(T))
    sw = lambda x: jnp.swapaxes(x, 0, 1)
    prims, live, queried, invalid, act, rec, one_pass = map(sw, ys)
    metrics = {rkey(r): jax.vmap(lambda st, r=r: env_lib.episode_metrics(st, scfg, r))(state) for r in RADII}
    return dict(primitives=prims, valid=live, queried=queried, invalid=invalid, one_pass=one_pass,
                actions=act, frames=rec,
                metrics=metrics, track=state.track, track_len=state.track_len, stopped=state.stopped,
                path_length=state.path_length, steps=state.t, error=state.error)
  return jax.jit(run)


_COMPILED: dict = {}


def rollout(policy: Policy, w: pipeline.Worlds, scfg: SimConfig, key: jax.Array, keys_B: jax.Array,
            n_rec: int = 0) -> tuple[dict, float, float]:
  """One batch of worlds -> (out, compile_s, rollout_s). out (numpy): primitives i32[B,T],
  valid/queried/invalid bool[B,T], actions i32[B,T] (agent's action index at queries, -1
  else), frames uint8[n_rec,T,H,W,3] (the first n_rec worlds), metrics {radius: {name: [B]}},
  track f32[B,T+1,2], track_len/steps i32[B], stopped/error bool[B], path_length f32[B]."""
  ast, texts = None, read_texts(policy, w.texts)
  if policy.kind == 'agent':
    ag = policy.agent
    ast = ag.reset(policy.params, [ag.tok.encode_instruction(t, ag.cfg.max_instruction_len) for t in texts])
  elif policy.kind == 'seq2seq':
    ast = policy.agent.reset(policy.params, policy.agent.encode(texts))
  fn = _rollout_fn(scfg, policy.kind, policy.agent, float(policy.stop_prob), int(n_rec),
                   float(policy.expert_noise), policy.expert_noise_move)
  args = (policy.params, w.scenes, w.episodes, ast, key, keys_B)
  ck = (fn, len(w.texts))
  t0 = time.perf_counter()
  if ck not in _COMPILED:
    _COMPILED[ck] = fn.lower(*args).compile()
  t1 = time.perf_counter()
  out = jax.block_until_ready(_COMPILED[ck](*args))
  t2 = time.perf_counter()
  return jax.device_get(out), t1 - t0, t2 - t1


def policy_metrics(policy: Policy, w: pipeline.Worlds, scfg: SimConfig, key: jax.Array) -> dict:
  """Mean SR/SPL/NE/OS/TL/nDTW at the sim's success radius of one `rollout` batch (the
  evaluations during training; no frames copied to the host)."""
  out, _, _ = rollout(policy, w, scfg, key, jax.random.split(key, len(w.texts)))
  m = {k: float(np.mean(np.asarray(v, np.float64))) for k, v in out['metrics'][rkey(scfg.success_radius)].items()}
  return dict(sr=m['success'], spl=m['spl'], ne=m['ne'], os=m['oracle_success'], tl=m['tl'], ndtw=m['ndtw'],
              episodes=len(w.texts))


def evaluate_split(policy: Policy, split: str, episodes: int, scfg: SimConfig, seed: int = 0,
                   batch_size: int = 64, videos: int = 0) -> dict:
  """Episodes 0..episodes-1 of `split` in batches of batch_size (the last padded with later
  episodes, dropped). Returns host data: records (per-episode dicts), metrics {radius:
  {name: f32[N]}}, outs [(indices, Worlds, rollout out, rows kept)] per batch, frames
  uint8[K,T,H,W,3] of the first K = min(videos, batch) episodes, timing."""
  if episodes < 1:
    raise ValueError(f'episodes must be >= 1, got {episodes}')
  if batch_size < 1:
    raise ValueError(f'batch_size must be >= 1, got {batch_size}')
  bs = min(batch_size, episodes)
  n_rec = min(videos, bs)
  ksplit = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), 7919), ep_lib.split_id(split))
  outs, compile_s, roll_s, batches = [], 0.0, 0.0, 0
  for start in range(0, episodes, bs):
    idx = list(range(start, start + bs))
    w = pipeline.worlds(split, idx, scfg, seed)
    keys_B = jax.vmap(lambda i: jax.random.fold_in(ksplit, i))(jnp.asarray(idx))
    out, c, r = rollout(policy, w, scfg, jax.random.fold_in(ksplit, 1_000_003 + start), keys_B, n_rec)
    compile_s, roll_s, batches = compile_s + c, roll_s + r, batches + 1
    keep = min(bs, episodes - start)
    outs.append((idx[:keep], w, out, keep))
  frames = outs[0][2]['frames'][:videos]
  records, per = [], {rkey(r): {} for r in RADII}
  for idx, w, out, keep in outs:
    for b in range(keep):
      records.append(_record(policy, split, idx[b], w, out, b))
    for r in per:
      for k, v in out['metrics'][r].items():
        per[r].setdefault(k, []).append(np.asarray(v)[:keep])
  per = {r: {k: np.concatenate(v) for k, v in m.items()} for r, m in per.items()}
  steps = scfg.max_steps * batches
  timing = dict(compile_s=compile_s, rollout_s=roll_s, batches=batches, batch_size=bs,
                sec_per_batched_step=roll_s / steps, sec_per_episode_step=roll_s / (steps * bs))
  return dict(records=records, metrics=per, outs=outs, frames=frames, timing=timing)


def _record(policy: Policy, split: str, index: int, w: pipeline.Worlds, out: dict, b: int) -> dict:
  """The JSON record of world b of a batch (episodes.jsonl)."""
  n, valid, labels = int(out['track_len'][b]), out['valid'][b], step_labels(policy, out, b)
  return dict(
      split=split, index=int(index), episode_id=f'{split}:{index}', instruction=w.texts[b],
      **({} if policy.instruction == 'own' else {'instruction_read': read_texts(policy, w.texts)[b]}),
      metrics={r: {k: (bool(v[b]) if k == 'valid' else float(v[b])) for k, v in m.items()}
               for r, m in out['metrics'].items()},
      path_length=float(out['path_length'][b]), steps=int(out['steps'][b]),
      stopped=bool(out['stopped'][b]), error=bool(out['error'][b]), geodesic=float(w.episodes.geodesic[b]),
      queries=int(out['queried'][b].sum()), invalid_actions=int(out['invalid'][b].sum()),
      one_pass_queries=int(out['one_pass'][b].sum()), **_repeats(out, b),
      primitives=[int(p) for p in out['primitives'][b][valid]],
      actions=[labels[t] for t in np.nonzero(out['queried'][b])[0]] if policy.kind == 'agent' else [],
      track=np.round(out['track'][b][:n], 4).tolist())


def _repeats(out: dict, b: int) -> dict[str, int]:
  """Queries after world b's first step, and how many of them began with the primitive
  executed just before (a policy that copies its last action scores near 1)."""
  prims = out['primitives'][b]
  t = np.nonzero(out['queried'][b] & out['valid'][b])[0]
  t = t[t > 0]
  return dict(repeat_queries=len(t), query_repeats=int(np.sum(prims[t] == prims[t - 1])))


def primitive_shares(recs: list[dict]) -> dict[str, float]:
  """Shares of the executed primitives (stop, forward, turn left, turn right) over the
  records' valid steps; empty without any."""
  p = np.concatenate([np.asarray(r.get('primitives', []), np.int64) for r in recs] + [np.zeros(0, np.int64)])
  return {name: float(np.mean(p == k)) for k, name in PRIMITIVE_NAMES.items()} if len(p) else {}


def step_labels(policy: Policy, out: dict, b: int) -> list[str]:
  """What the policy did at each valid step of world b: the primitive, and for the agent
  the language action of the query it belongs to (carried over the queued primitives)."""
  labels, current = [], ''
  for t in np.nonzero(out['valid'][b])[0]:
    prim = PRIMITIVE_NAMES.get(int(out['primitives'][b, t]), '?')
    if policy.kind == 'agent':
      if out['queried'][b, t]:
        a = int(out['actions'][b, t])
        current = ('INVALID answer (stop)' if out['invalid'][b, t] else
                   actions.format_action(actions.action_from_index(a, policy.agent.cfg.actions),
                                         policy.agent.cfg.actions) if a >= 0 else '?')
      labels.append(f'{current} -> {prim}')
    else:
      labels.append(prim)
  return labels


LENGTH_BINS_M = (0.0, 4.0, 6.0, 8.0, 10.0, float('inf'))  # start -> goal geodesic, metres


def by_length(recs: list[dict], radius: str, edges=LENGTH_BINS_M) -> list[dict]:
  """SR by the episode's start -> goal geodesic (the paper's long-horizon figure):
  `sim.metrics.success_by_bins` over the records, sampler failures (`error`) left out."""
  recs = [r for r in recs if not r['error']]
  return metrics_lib.success_by_bins([r['geodesic'] for r in recs],
                                     [r['metrics'][radius]['success'] for r in recs], edges)


def summarize(policy: Policy, res: dict) -> dict:
  """Per-split summary: sim.metrics.aggregate at each radius, valid-action share, timing."""
  recs = res['records']
  queries = sum(r['queries'] for r in recs)
  invalid = sum(r['invalid_actions'] for r in recs)
  share = 1.0 if queries == 0 or policy.kind != 'agent' else 1.0 - invalid / queries
  # Queries answered by their one LLM pass (greedy: the answer was in the candidate tree).
  one_pass = sum(r.get('one_pass_queries', 0) for r in recs) / queries if queries else None
  ok = ~np.asarray([r['error'] for r in recs], bool)   # episodes the sampler could not build
  rq = sum(r.get('repeat_queries', 0) for r in recs)
  repeat = sum(r.get('query_repeats', 0) for r in recs) / rq if rq else None
  return dict(radius={r: metrics_lib.aggregate({k: v[ok] for k, v in m.items()}) for r, m in res['metrics'].items()},
              sampler_failures=int((~ok).sum()), valid_action_share=share, queries=queries, invalid_actions=invalid,
              one_pass_share=one_pass, by_length={r: by_length(recs, r) for r in res['metrics']},
              primitive_shares=primitive_shares(recs), repeat_share=repeat,
              mean_steps=float(np.mean([r['steps'] for r in recs])), **res['timing'])


def run_evaluation(policy: Policy, scfg: SimConfig, out_dir: str, splits=SPLITS, episodes: int = 8,
                   seed: int = 0, videos: int = 2, batch_size: int = 64,
                   log: Callable[[str], None] = print, summaries: int = 0) -> dict:
  """Evaluate `policy` on each split and write results.json, results.md, episodes.jsonl,
  media/ and report.html under out_dir; with `summaries` > 0 (a NaVid agent), trajectory
  summaries (`experiments.summaries`) of that many episodes of each split in SUMMARY_SPLITS.
  Returns the results dict (as in results.json)."""
  for s in splits:
    if s not in SPLITS:
      raise ValueError(f'unknown evaluation split {s!r}; expected some of {SPLITS}')
  if summaries < 0 or (summaries and policy.kind != 'agent'):
    raise ValueError(f'summaries={summaries}: expected 0, or >= 1 with a NaVid agent (not {policy.kind!r})')
  os.makedirs(out_dir, exist_ok=True)
  results = dict(policy=policy.name, kind=policy.kind, source=policy.source, seed=seed, episodes=episodes,
                 max_steps=scfg.max_steps, radii=list(RADII), sim=dataclasses.asdict(scfg),
                 splits={}, summaries={})
  records, media = [], {}
  for s in splits:
    res = evaluate_split(policy, s, episodes, scfg, seed, batch_size, videos)
    results['splits'][s] = summarize(policy, res)
    records += res['records']
    media[s] = eval_report.write_media(scfg, res, out_dir, videos, lambda out, b: step_labels(policy, out, b),
                                       RADII[0])
    a = results['splits'][s]['radius']
    if results['splits'][s]['sampler_failures']:
      log(f'warning: {results["splits"][s]["sampler_failures"]} {s} episodes were rejected by the env '
          f'(invalid samples); they are left out of the means (see episodes.jsonl "error")')
    log(f'{policy.name} {s}: ' + '  '.join(f'r={r} SR {100 * m["success"]:.1f} SPL {100 * m["spl"]:.1f}'
                                           for r, m in a.items())
        + f'  ({res["timing"]["rollout_s"]:.1f}s rollout, {res["timing"]["compile_s"]:.1f}s compile)')
    if summaries and s in summaries_lib.SUMMARY_SPLITS:
      sm = results['summaries'][s] = summaries_lib.trajectory_summaries(policy, s, summaries, scfg, seed)
      log(f'{policy.name} {s} summaries: BLEU-4 {100 * sm["bleu4"]:.1f}, landmarks named '
          + ('n/a' if sm['landmark_share'] is None else f'{100 * sm["landmark_share"]:.1f}%')
          + f' of {sm["landmarks"]} ({sm["episodes"]} expert trajectories)')
  eval_report.write_results(out_dir, results, records, media, RADII[0])
  return results
