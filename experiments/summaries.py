"""Trajectory summaries, the paper's instruction reasoning (`python -m experiments.evaluate
--summaries N`, NaVid runs only; run per split of SUMMARY_SPLITS by
`experiments.evaluation.run_evaluation`): for episodes 0..N-1 of a split, the expert's
trajectory (`pipeline.collect_oracle`, the frames training's reasoning branch sees) is
described by the model under REASON_PROMPT (`describe_trajectories`: greedy, KV cache),
beside the reference instruction: corpus BLEU-4 (`navid_jax.bleu`) and the share of the
reference route's landmarks (`sim.instructions.named_objects`) the text names (by
category; and with its colour). `markdown_section` and `html_section` are their parts of
results.md and report.html.

Axis legend: B trajectories, F frames (padded), H = W image size, S packed sequence length.
"""
from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from experiments import pipeline
from navid_jax import agent as agent_lib
from navid_jax import bleu, llm, model, sequence
from navid_jax.config import NaVidConfig
from sim import instructions as instr_lib
from sim import scenes as scenes_lib
from sim.config import SimConfig

if TYPE_CHECKING:  # evaluation imports this module
  from experiments import evaluation

SUMMARY_SPLITS = ('val_seen', 'val_unseen', 'val_unseen_rxr')   # objectnav's is a template, not a route


def reasoning_meta(tp: sequence.Template, tok, lengths, f_pad: int, max_answer: int
                   ) -> tuple[sequence.TokenMeta, np.ndarray]:
  """One packed sequence per trajectory of lengths[b] frames, as training's reasoning branch
  (`pipeline.trajectory_branches`): history frames 0..n-2, current frame n-1, REASON_PROMPT,
  then max_answer answer slots that decoding fills; all padded to the longest possible
  (f_pad frames). Returns (meta [B,S], index of each first answer slot i32[B])."""
  prompt = tp.text_prompt(tok, sequence.REASON_PROMPT)
  length = sequence.packed_length(tp, [(f_pad - 1, len(prompt), max_answer)])
  metas, a0 = [], []
  for b, n in enumerate(lengths):
    if not 1 <= int(n) <= f_pad:
      raise ValueError(f'trajectory {b} has length {int(n)}; expected 1..{f_pad} (its frames)')
    last = int(n) - 1
    metas.append(sequence.pack_trajectory(tp, [(last, prompt, [tp.pad_id] * max_answer)], length))
    a0.append(tp.hist_pos(last) + tp.branch_len(len(prompt), 0))
  return sequence.stack(metas), np.asarray(a0, np.int32)


@functools.lru_cache(maxsize=None)
def _describe_fn(cfg: NaVidConfig, max_answer: int, eos: int, pad: int, vocab: int):
  """jit of run(params, meta, frames, ids, msk, a0) -> greedy answer ids i32[B,max_answer]."""
  dt, c = cfg.compute_dtype, cfg.history_capacity

  def run(params, meta, frames, ids, msk, a0, prev):
    hist, cur = model.encode_episode(params, cfg, frames, ids, msk, prev)
    emb = model.sequence_embeds(params, cfg, meta, hist, cur)
    b, n = meta.ids.shape
    write = jnp.where(meta.kind != sequence.PAD, jnp.arange(n)[None], -1)
    cache = llm.init_cache(cfg.llm, b, n, dt)
    # Prefill: every token, the answer slots' placeholders too (no earlier token sees them).
    _, hidden, cache = llm.forward(params['llm'], cfg.llm, emb, meta.pos, sequence.attention_mask(meta, meta, c),
                                   cache, write, dtype=dt, return_logits=False)
    lg = llm.logits_from_hidden(params['llm'], cfg.llm, jnp.take_along_axis(hidden, (a0 - 1)[:, None, None], 1))

    def forward(i, tok, real, cache):
      slot = (a0 + i)[:, None]
      q = sequence.TokenMeta(*[jnp.take_along_axis(jnp.asarray(x), slot, 1) for x in meta])
      # The token overwrites its placeholder's keys/values, then attends (mask: meta's rules).
      _, h, cache = llm.forward(params['llm'], cfg.llm, llm.embed(params['llm'], tok[:, None], dt), q.pos,
                                sequence.attention_mask(q, meta, c), cache, slot, dtype=dt, return_logits=False)
      return cache, llm.logits_from_hidden(params['llm'], cfg.llm, h)[:, 0]

    pick = lambda lg, _: jnp.argmax(jnp.where(jnp.arange(lg.shape[-1]) < vocab, lg, -jnp.inf),
                                    -1).astype(jnp.int32)   # real ids only
    toks, _ = agent_lib.decode(lg[:, 0], forward, cache, max_answer, jnp.zeros((b,), bool), eos, pad,
                               pick, jax.random.key(0))
    return toks
  return jax.jit(run)


def describe_trajectories(params, cfg: NaVidConfig, tok, frames_BFHW3: np.ndarray, lengths_B,
                          max_answer: int | None = None, qformer_text: str = sequence.REASON_PROMPT,
                          primitives_BF: np.ndarray | None = None) -> tuple[list[str], np.ndarray]:
  """The NaVid model's instruction for each trajectory (frames uint8 [B,F,H,W,3], the first
  lengths[b] real): greedy decoding under REASON_PROMPT with a KV cache, at most max_answer
  tokens (default 4 x max_answer_len, where training cuts its answers). The Q-Former reads
  `qformer_text` (the prompt: the reference instruction is what is to be written).
  primitives_BF (the executed primitives) are needed with cfg.prev_action.
  Returns (texts, answer ids i32[B,max_answer], pad after </s>)."""
  tp = sequence.Template.build(tok, cfg)
  la = int(max_answer or 4 * cfg.max_answer_len)
  frames = np.asarray(frames_BFHW3)
  b, f = frames.shape[:2]
  meta, a0 = reasoning_meta(tp, tok, lengths_B, f, la)
  if int(meta.pos.max()) >= cfg.llm.max_len:
    raise ValueError(f'{f} frames need positions up to {int(meta.pos.max())}, beyond llm.max_len={cfg.llm.max_len}')
  ins = tok.encode_instruction(qformer_text, cfg.max_instruction_len)
  ids = np.zeros((b, cfg.max_instruction_len), np.int32)
  ids[:, :len(ins)] = ins
  msk = np.arange(cfg.max_instruction_len)[None].repeat(b, 0) < len(ins)
  fn = _describe_fn(cfg, la, tp.eos_id, tp.pad_id, tok.vocab_size)
  if cfg.prev_action and primitives_BF is None:
    raise ValueError('model.prev_action=True: describe_trajectories needs primitives_BF')
  prev = None if not cfg.prev_action else jnp.asarray(model.prev_primitives(primitives_BF))
  toks = np.asarray(fn(params, jax.tree.map(jnp.asarray, meta), jnp.asarray(frames), ids, msk, a0, prev))
  texts = []
  for row in toks.tolist():
    texts.append(tok.decode(agent_lib.until_eos(row, tp.eos_id)).strip())
  return texts, toks


def route_landmarks(scene, episode) -> list[tuple[str, str]]:
  """(colour, category) of each landmark the reference route names (passed objects, then
  the goal; `sim.instructions.named_objects`), each once."""
  out: list[tuple[str, str]] = []
  for o in instr_lib.named_objects(scene, episode):
    name = (scenes_lib.COLOUR_NAMES[int(scene.obj_colour[o])], scenes_lib.CATEGORIES[int(scene.obj_category[o])])
    if name not in out:
      out.append(name)
  return out


def landmarks_named(text: str, landmarks: list[tuple[str, str]]) -> tuple[list[bool], list[bool]]:
  """Per landmark: does the text name its category, and 'colour category' as a phrase
  (whole words, case-insensitive)?"""
  words = f' {" ".join(bleu.tokenize(text))} '
  has = lambda phrase: f' {" ".join(bleu.tokenize(phrase))} ' in words
  return [has(cat) for _, cat in landmarks], [has(f'{col} {cat}') for col, cat in landmarks]


def trajectory_summaries(policy: evaluation.Policy, split: str, n: int, scfg: SimConfig, seed: int = 0) -> dict:
  """The agent's instructions for the expert trajectories of episodes 0..n-1 of `split`:
  corpus BLEU-4 against the reference instructions, the share of route landmarks named
  (by category, and with colour), and per-episode entries."""
  if policy.kind != 'agent':
    raise ValueError(f'trajectory summaries need a NaVid agent (--run-dir), not the {policy.kind!r} policy')
  if n < 1:
    raise ValueError(f'summaries must be >= 1 episodes, got {n}')
  w = pipeline.worlds(split, list(range(n)), scfg, seed)
  d = pipeline.collect_oracle(w, scfg)
  ag = policy.agent
  texts, _ = describe_trajectories(policy.params, ag.cfg, ag.tok, d['frames'], d['lengths'],
                                   primitives_BF=d['primitives'])
  s_np, e_np = jax.device_get((w.scenes, w.episodes))
  entries = []
  for b in range(n):
    lms = route_landmarks(type(s_np)(*(x[b] for x in s_np)), type(e_np)(*(x[b] for x in e_np)))
    cat, col = landmarks_named(texts[b], lms)
    entries.append(dict(episode_id=f'{split}:{b}', reference=w.texts[b], generated=texts[b],
                        expert_steps=int(d['lengths'][b]),
                        bleu4=bleu.sentence_bleu([bleu.tokenize(w.texts[b])], bleu.tokenize(texts[b])),
                        landmarks=[f'{c} {k}' for c, k in lms], named=cat, named_with_colour=col))
  total = sum(len(e['landmarks']) for e in entries)
  share = lambda key: (sum(sum(e[key]) for e in entries) / total) if total else None
  return dict(episodes=n, bleu4=bleu.corpus_bleu([[bleu.tokenize(e['reference'])] for e in entries],
                                                 [bleu.tokenize(e['generated']) for e in entries]),
              landmarks=total, landmark_share=share('named'), landmark_share_with_colour=share('named_with_colour'),
              entries=entries)


def markdown_section(results: dict) -> list[str]:
  """The lines of results.md's trajectory-summary section (none without summaries)."""
  if not results.get('summaries'):
    return []
  lines = ['', '## Trajectory summaries (instruction reasoning on expert trajectories)', '',
           '| split | episodes | BLEU-4 | landmarks | named (%) | named with colour (%) |',
           '| --- | --- | --- | --- | --- | --- |']
  pct = lambda v: 'n/a' if v is None else f'{100 * v:.1f}'
  for s, sm in results['summaries'].items():
    lines.append(f'| {s} | {sm["episodes"]} | {100 * sm["bleu4"]:.2f} | {sm["landmarks"]} | '
                 f'{pct(sm["landmark_share"])} | {pct(sm["landmark_share_with_colour"])} |')
  lines += ['', 'BLEU-4: corpus BLEU (Papineni, no smoothing) of the generated instructions against the '
            'references, x100. Examples (first episode per split):', '']
  for s, sm in results['summaries'].items():
    e = sm['entries'][0]
    lines += [f'- {e["episode_id"]} reference: {e["reference"]}', f'  generated: {e["generated"] or "(empty)"}']
  return lines


def html_section(results: dict) -> list[str]:
  """The parts of report.html's trajectory-summary section (none without summaries)."""
  import html
  esc = html.escape
  if not results.get('summaries'):
    return []
  parts = ['<h2>Trajectory summaries</h2><p>The instruction the model writes for the expert\'s '
           'trajectory (REASON_PROMPT, greedy) beside the reference; corpus BLEU-4 and the share of '
           'the route\'s landmarks named.</p>']
  for s, sm in results['summaries'].items():
    share = 'n/a' if sm['landmark_share'] is None else f'{100 * sm["landmark_share"]:.1f}%'
    parts.append(f'<h3>{esc(s)}: BLEU-4 {100 * sm["bleu4"]:.2f}, landmarks named {share} of {sm["landmarks"]}'
                 '</h3><table><tr><th>episode</th><th>reference</th><th>generated</th><th>BLEU-4</th>'
                 '<th>landmarks named</th></tr>')
    for e in sm['entries']:
      named = ', '.join(f'{esc(l)} {"&#10003;" if ok else "&#10007;"}' for l, ok in zip(e['landmarks'], e['named']))
      parts.append(f'<tr><td>{esc(e["episode_id"])}</td><td>{esc(e["reference"])}</td>'
                   f'<td>{esc(e["generated"])}</td><td>{100 * e["bleu4"]:.1f}</td><td>{named}</td></tr>')
    parts.append('</table>')
  return parts
