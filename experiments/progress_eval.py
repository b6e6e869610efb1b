"""Does the agent know where it is along its instruction? (`python -m experiments.progress_eval`)

The progress co-training pack (`run.progress_ratio`, `experiments.training`) asks at a query
step of a trajectory "which part of the task is it carrying out now?" and answers with the
clause of the route leg the expert is on (`sim.instructions.r2r_clauses`). This tool scores
that question on oracle trajectories of a split the model did not train on: at every query
step, each clause of the episode's instruction is scored as the answer (its summed token
log-probability, one teacher-forced forward over packed branches), and the best one is the
model's pick. Reported:
  progress_acc    share of query steps whose pick is the expert's current leg;
  progress_acc_mean  the same with the pick by mean token log-probability, which does not
                  favour short clauses as the sum does (a long clause sums more terms);
  chance          the mean of 1 / (clauses of the episode) over the same steps;
  time_only       the best a rule that sees only the step number t can score on these
                  steps (for each t the commonest leg among them: fitted on the evaluated
                  steps themselves, so an upper bound for such a rule);
  by_leg          both accuracies split by the true leg (0, 1, ...).
The split's instructions must be R2R-style (train, val_seen, val_unseen). --instruction
other puts the next episode's instruction in the prompt and the Q-Former text, keeping the
episode's own clauses as the candidates: if the pick is as good with the wrong text, the
model reads the video and not the words.

  python -m experiments.progress_eval --run-dir RUN --checkpoint latest --preset tiny \
      --split val_unseen --episodes 32 [--instruction other] [--out FILE.json]
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from experiments import batches, pipeline, run_dirs, training
from navid_jax import actions, model, sequence
from navid_jax import data as data_lib
from sim import instructions


@functools.lru_cache(maxsize=None)
def _score_fn(cfg):
  """Per-branch summed log-probability of the target tokens and their count: two f32[B, max branches]."""
  def run(params, batch, n_branches):
    hist, cur = model.encode_episode(params, cfg, batch.frames, batch.instr_ids, batch.instr_mask, batch.prev)
    logits, _ = model.forward_sequence(params, cfg, batch.meta, hist, cur)
    tgt = jnp.asarray(batch.meta.target)
    logp = jax.nn.log_softmax(logits, -1)
    lp = jnp.take_along_axis(logp, jnp.maximum(tgt, 0)[..., None], -1)[..., 0] * (tgt >= 0)
    br = jnp.where(tgt >= 0, jnp.asarray(batch.meta.branch), n_branches)
    seg = jax.vmap(lambda l, b: jax.ops.segment_sum(l, b, n_branches + 1)[:n_branches])
    return seg(lp, br), seg((tgt >= 0).astype(jnp.float32), br)
  return jax.jit(run, static_argnums=2)


def candidate_branches(tok, tp, traj: dict, ins: list[int]) -> tuple[list[tuple], list[tuple[int, int]]]:
  """Every (query step, clause) pair of a trajectory as a branch, and its (t, clause index)."""
  clauses = traj['clauses'].split('\n')
  prompt = tp.progress_prompt(tok, ins)
  answers = [tok.encode(c, add_eos=True) for c in clauses]
  qs = np.nonzero(traj['query'])[0]
  keys = [(int(t), c) for t in qs for c in range(len(clauses))]
  return [(t, prompt, answers[c]) for t, c in keys], keys


def time_only_ceiling(steps: np.ndarray, legs: np.ndarray) -> float:
  """Accuracy of the best step-number-only rule, fitted on these (t, leg) pairs."""
  by_t = collections.defaultdict(collections.Counter)
  for t, g in zip(steps.tolist(), legs.tolist()):
    by_t[t][g] += 1
  return sum(c.most_common(1)[0][1] for c in by_t.values()) / max(len(steps), 1)


def evaluate(policy, job: training.Job, w: pipeline.Worlds, instruction: str = 'own',
             rows_per_call: int = 4, max_branches: int = 16) -> dict:
  """The progress accuracy of `policy` (a NaVid `load_agent` Policy) on the worlds `w`
  (R2R-style, qa=True so that they carry clauses), driven by the expert."""
  if instruction not in ('own', 'other'):
    raise ValueError(f"instruction must be 'own' or 'other', got {instruction!r}")
  if not all(w.clauses) or len(w.clauses) != len(w.texts):
    raise ValueError('progress_eval needs R2R-style episodes with clauses (pipeline.worlds(split, idx, '
                     "scfg, qa=True) on train, val_seen or val_unseen)")
  if instruction == 'other' and len(w.texts) < 2:
    raise ValueError(f"instruction 'other' needs at least 2 episodes, got {len(w.texts)}")
  ag, params = policy.agent, policy.params
  tok, cfg = ag.tok, ag.cfg
  job = dataclasses.replace(job, model=cfg, run=dataclasses.replace(job.run, max_branches=max_branches))
  tp = sequence.Template.build(tok, cfg)
  d = pipeline.collect_oracle(w, job.sim)
  fields = training.leg_fields(w, d)
  rows = []
  for b in range(len(w.texts)):
    n = int(d['lengths'][b])
    _, query = actions.merge_array(d['primitives'][b:b + 1], d['valid'][b:b + 1], cfg.actions)
    traj = dict(frames=d['frames'][b, :n], primitives=d['primitives'][b, :n], query=query[0, :n],
                leg=fields['leg'][b, :n], clauses=fields['clauses'][b])
    text = w.texts[(b + 1) % len(w.texts)] if instruction == 'other' else w.texts[b]
    ins = tok.encode_instruction(text, cfg.max_instruction_len)
    branches, keys = candidate_branches(tok, tp, traj, ins)
    packs = pipeline.make_packs(branches, tp, job.run.pack_len, max_branches, cfg.max_answer_len * 4)
    s = 0
    for p in packs:   # one row per pack: its branches in order (make_packs keeps the order)
      k = len(np.unique(p.branch[p.branch >= 0]))
      rows.append(((traj, ins, branches[s:s + k]), (b, keys[s:s + k])))
      s += k
    if s != len(branches):
      raise RuntimeError(f'packing lost branches: {s} of {len(branches)}')
  fn = _score_fn(cfg)
  scores: dict = {}
  for i in range(0, len(rows), rows_per_call):
    chunk = rows[i:i + rows_per_call]
    chunk = chunk + [chunk[-1]] * (rows_per_call - len(chunk))    # fixed shape: one compile
    batch, _ = batches.rows_batch(job, tp, [r for r, _ in chunk], frame_labels=False)  # scored: answers only
    out, cnt = (np.asarray(x) for x in fn(params, jax.device_put(batch), max_branches))
    for j, (_, (b, keys)) in enumerate(chunk):
      for k, key in enumerate(keys):
        scores[(b, *key)] = (float(out[j, k]), float(cnt[j, k]))
  picks = collections.defaultdict(dict)
  for (b, t, c), s in scores.items():
    picks[(b, t)][c] = s
  steps, legs, hits, hits_mean, inv = [], [], [], [], []
  for (b, t), by_c in sorted(picks.items()):
    true = int(fields['leg'][b, t])
    steps.append(t)
    legs.append(true)
    hits.append(max(by_c, key=lambda c: by_c[c][0]) == true)
    hits_mean.append(max(by_c, key=lambda c: by_c[c][0] / max(by_c[c][1], 1.0)) == true)
    inv.append(1.0 / len(by_c))
  steps, legs, hits, hits_mean = np.asarray(steps), np.asarray(legs), np.asarray(hits), np.asarray(hits_mean)
  return dict(progress_acc=float(hits.mean()), progress_acc_mean=float(hits_mean.mean()),
              chance=float(np.mean(inv)),
              time_only=time_only_ceiling(steps, legs), queries=int(len(hits)), episodes=len(w.texts),
              by_leg={int(g): dict(acc=float(hits[legs == g].mean()), acc_mean=float(hits_mean[legs == g].mean()),
                                   queries=int((legs == g).sum()))
                      for g in np.unique(legs)},
              instruction=instruction)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
  p.add_argument('--run-dir', required=True)
  p.add_argument('--checkpoint', default='latest', help="'best', 'latest' or a step")
  p.add_argument('--preset', default=None, help='the job preset the run was trained with (its sim)')
  p.add_argument('--split', default='val_unseen')
  p.add_argument('--episodes', type=int, default=32)
  p.add_argument('--first', type=int, default=0, help='first episode index of the split')
  p.add_argument('--instruction', default='own', choices=('own', 'other'))
  p.add_argument('--out', default='', help='write the result as JSON here')
  a = p.parse_args(argv)
  if a.episodes < 1 or a.first < 0:
    p.error(f'--episodes must be >= 1 and --first >= 0, got {a.episodes} and {a.first}')
  if instructions.instruction_style(a.split) != 'r2r':
    p.error(f'--split {a.split!r} has {instructions.instruction_style(a.split)}-style text; the '
            'progress question needs R2R-style clauses (train, val_seen, val_unseen)')
  policy, scfg = run_dirs.load_agent(a.run_dir, a.checkpoint, a.preset)
  job = dataclasses.replace(training.make_job(a.preset or 'tiny', a.run_dir), sim=scfg)
  w = pipeline.worlds(a.split, list(range(a.first, a.first + a.episodes)), scfg, job.run.seed, qa=True)
  res = dict(evaluate(policy, job, w, a.instruction), split=a.split, source=policy.source)
  print(json.dumps(res, indent=1))
  if a.out:
    data_lib.write_json_atomic(a.out, res, indent=1)
  return 0


if __name__ == '__main__':
  sys.exit(main())
