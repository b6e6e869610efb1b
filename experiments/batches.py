"""Stage 3 of the training job: the host-side batches of packed trajectories.

A stored trajectory becomes one pack of branches (`traj_branches`: action branches, or by ratio
an instruction-reasoning, scene-QA or progress pack), optionally mirrored
(`mirror_trajectory`); a batch row is one pack of its branches with its frames, previous
primitives and frame-head labels (`rows_batch`). `experiments.training.run` calls
`build_batch` every step (DAgger's training rounds too); the analysis tools (`row_loss`,
`branch_stats`, `progress_eval`) build their rows with these functions.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from experiments import pipeline
from navid_jax import actions, data, model, sequence
from sim import instructions

if TYPE_CHECKING:
  from experiments.training import Job


def traj_branches(job: Job, tok, tp, traj: dict, rng: np.random.Generator,
                  step: int | None = None, answers: list | None = None) -> tuple[list[int], list]:
  """Branches of one pack of a stored trajectory: up to max_branches action branches drawn
  by run.branch_draw (answer ids and relative token weights from `answers`, the
  `answer_table` of the run, computed here when None; stop answers weighted by
  run.stop_weight), or (by ratio) an
  instruction-reasoning or a scene-QA pack; before training step run.cotrain_start, action
  branches only (`step` None: no such gate)."""
  cfg, rc = job.model, job.run
  ins = tok.encode_instruction(traj['instruction'], cfg.max_instruction_len)
  last = int(traj['length']) - 1
  held_back = step is not None and step < rc.cotrain_start
  reason, qa, progress = (0.0, 0.0, 0.0) if held_back else (rc.reasoning_ratio, rc.qa_ratio, rc.progress_ratio)
  u = rng.random()
  if u < reason:
    return ins, [(last, tp.text_prompt(tok, sequence.REASON_PROMPT), tok.encode(traj['instruction'], add_eos=True))]
  if u < reason + qa and traj.get('qa'):
    q, a = traj['qa'][rng.integers(len(traj['qa']))]
    return ins, [(last, tp.text_prompt(tok, sequence.QA_PROMPT.format(instruction=q)), tok.encode(a, add_eos=True))]
  qs = np.nonzero(traj['query'][:last + 1])[0]
  if reason + qa <= u < reason + qa + progress and traj.get('clauses'):
    return ins, progress_branches(tok, tp, traj, ins, qs, rc.max_branches, rng)
  prompt = tp.nav_prompt(ins)
  if rc.branch_draw == 'window':
    start = int(rng.integers(max(1, len(qs) - rc.max_branches + 1)))
    qs = qs[start:start + rc.max_branches]
  elif len(qs) > rc.max_branches:
    qs = np.sort(rng.choice(qs, rc.max_branches, replace=False))
  answers = answer_table(tok, cfg.actions, rc.decision_weight) if answers is None else answers
  labels = [int(traj['action'][t]) for t in qs]
  if any(not 0 <= a < len(answers) for a in labels):
    raise ValueError(f'stored action labels {labels} outside 0..{len(answers) - 1}')
  return ins, [(int(t), prompt, *answers[a], rc.stop_weight if a == actions.STOP_INDEX else 1.0) for t, a in zip(qs, labels)]


def progress_branches(tok, tp, traj: dict, ins: list[int], qs: np.ndarray, max_branches: int,
                      rng: np.random.Generator) -> list[tuple]:
  """The progress pack's branches: up to max_branches of the query steps `qs` drawn
  uniformly, each asked which part of the instruction the robot is carrying out and
  answered with the clause of the leg the expert is on there (the trajectory's `leg`
  and `clauses` fields, `leg_fields`)."""
  clauses = traj['clauses'].split('\n')
  legs = np.asarray(traj['leg'])
  if len(qs) > max_branches:
    qs = np.sort(rng.choice(qs, max_branches, replace=False))
  bad = [int(legs[t]) for t in qs if not 0 <= int(legs[t]) < len(clauses)]
  if bad:
    raise ValueError(f'stored legs {bad} outside the {len(clauses)} clauses of {traj["instruction"]!r}')
  prompt = tp.progress_prompt(tok, ins)
  return [(int(t), prompt, tok.encode(clauses[int(legs[t])], add_eos=True)) for t in qs]


def answer_table(tok, acfg, decision_weight: float = 1.0) -> list[tuple[list[int], list[float]]]:
  """Per action index (`actions.all_actions` order): (answer ids, relative per-token loss
  weights): decision_weight on the tokens where the candidate answers' trie branches
  (`actions.candidate_siblings`: the tokens the agent's 'trie' score counts: stop/move/turn,
  left/right, the amount), 1 on the tokens the ones before them fix ('The next action is',
  'cm', '.', </s>). decision_weight 1: every answer token weighs the same."""
  ids, mask, _ = actions.candidate_batch(tok, acfg)
  choice = actions.candidate_siblings(ids, mask)[..., 1] >= 0       # [A, L]: a real alternative
  return [([int(x) for x in ids[a][mask[a]]], [decision_weight if c else 1.0 for c in choice[a][mask[a]]])
          for a in range(ids.shape[0])]


def frame_pad(job: Job, ds: data.Dataset) -> int:
  """Frames per batch row: the dataset's longest trajectory rounded up to 8 (at most the
  sim's step cap). Frames past a row's last query are never referenced, so this only cuts
  the vision work on padding; it changes when a DAgger round adds longer trajectories."""
  longest = max((int(rec['max_len']) for rec in ds.shards), default=job.sim.max_steps)
  return min(job.sim.max_steps, -(-longest // 8) * 8)


def mirror_trajectory(traj: dict, acfg) -> dict:
  """The trajectory of the mirrored world: frames flipped left-right, LEFT and RIGHT swapped in
  the executed primitives and in the action labels (`actions.mirror_table`, counts kept), and
  in the instruction, QA and clause texts (`sim.instructions.mirror_text`). The rendered view
  is a centred pinhole camera, so the flipped frames are what the mirrored house shows; the
  expert's labels there are the swapped ones. Legs and lengths are unchanged."""
  out = dict(traj)
  out['frames'] = np.ascontiguousarray(np.asarray(traj['frames'])[:, :, ::-1])
  out['primitives'] = actions.mirror_primitives(traj['primitives'])
  act = np.asarray(traj['action'])
  out['action'] = np.where(act >= 0, actions.mirror_table(acfg)[np.clip(act, 0, None)], act).astype(act.dtype)
  out['instruction'] = instructions.mirror_text(traj['instruction'])
  if traj.get('qa'):
    out['qa'] = [(instructions.mirror_text(q), instructions.mirror_text(a)) for q, a in traj['qa']]
  clauses = traj.get('clauses')
  if clauses:  # the dataset's form: one '\n'-joined string (split where used)
    out['clauses'] = (instructions.mirror_text(clauses) if isinstance(clauses, str)
                      else [instructions.mirror_text(c) for c in clauses])
  out.pop('instr_ids', None)  # ids of the unmirrored text: re-encoded from 'instruction' where used
  out.pop('instr_len', None)
  return out


def build_batch(job: Job, tok, tp, ds: data.Dataset, indices, step: int,
                f_pad: int | None = None, answers: list | None = None) -> tuple[model.Batch, int]:
  """(batch of packed sequences as numpy arrays, real tokens in it), built on the host (the
  caller places it: `jax.device_put` or `sharding.shard_batch`); frames padded to f_pad
  (default the sim's step cap; `run` uses `frame_pad`). With run.mirror_prob, each row is
  its trajectory mirrored (`mirror_trajectory`) with that chance. `answers`: the run's
  `answer_table` (computed here when None; a training loop passes it once)."""
  if answers is None:
    answers = answer_table(tok, job.model.actions, job.run.decision_weight)
  rows, rngs = [], []
  for j, i in enumerate(indices):
    rng = np.random.default_rng([job.train.seed, step, j])
    traj = ds.trajectory(int(i))
    if job.run.mirror_prob > 0 and rng.random() < job.run.mirror_prob:  # no draw at 0: runs replay
      traj = mirror_trajectory(traj, job.model.actions)
    ins, br = traj_branches(job, tok, tp, traj, rng, step, answers)
    rows.append((traj, ins, br))
    rngs.append(rng)
  return rows_batch(job, tp, rows, f_pad, rngs)


def row_pack(job: Job, tp, branches: list, rng: np.random.Generator | None = None) -> sequence.TokenMeta:
  """The one pack a batch row trains on: where the branches need several packs
  (`pipeline.make_packs`: run.pack_len, run.max_branches), with run.branch_draw 'subset' and
  `rng` a random one, so that no branch is likelier kept than another; else the first (the
  'window' draw's rule, which keeps the earliest queries)."""
  packs = pipeline.make_packs(branches, tp, job.run.pack_len, job.run.max_branches, job.model.max_answer_len * 4)
  if rng is not None and len(packs) > 1 and job.run.branch_draw == 'subset':
    return packs[int(rng.integers(len(packs)))]
  return packs[0]


def rows_batch(job: Job, tp, rows, f_pad: int | None = None, rngs=None,
               frame_labels: bool = True) -> tuple[model.Batch, int]:
  """`build_batch` from (trajectory, instruction ids, branches) per row: one pack of the
  row's branches (`row_pack`, with the row's generator from `rngs`), its frames padded to
  f_pad, the instructions padded. With `rngs` (one generator a row) and
  run.prev_dropout > 0, each frame's previous primitive is blanked with that chance;
  without them, none is. With model.loss_targets, a row with more targets is refused. With
  model.frame_aux_weight, the frame head's labels from the trajectories' action labels, unless
  not `frame_labels` (rows that are scored, not trained on, need no labels)."""
  cfg = job.model
  f_pad = f_pad or job.sim.max_steps
  metas, frames, prev, kinds = [], [], [], []
  for j, (traj, _, br) in enumerate(rows):
    metas.append(row_pack(job, tp, br, None if rngs is None else rngs[j]))
    fr = np.zeros((f_pad,) + traj['frames'].shape[1:], np.uint8)
    fr[:len(traj['frames'])] = traj['frames'][:f_pad]
    frames.append(fr)
    n = min(len(traj['frames']), f_pad)
    if cfg.prev_action:
      pv = np.full((f_pad,), -1, np.int32)  # frames past the trajectory: never referenced
      pv[:n] = model.prev_primitives(traj['primitives'][:n])
      if rngs is not None and job.run.prev_dropout > 0:
        pv[:n][rngs[j].random(n) < job.run.prev_dropout] = -1
      prev.append(pv)
    if cfg.frame_aux_weight > 0 and frame_labels:
      fk = np.full((f_pad,), -1, np.int32)
      q = np.asarray(traj['query'][:n], bool)
      fk[:n][q] = actions.kinds_of(np.asarray(traj['action'][:n])[q], cfg.actions)
      kinds.append(fk)
  iid = np.zeros((len(rows), cfg.max_instruction_len), np.int32)
  msk = np.zeros_like(iid, bool)
  for b, (_, r, _) in enumerate(rows):
    iid[b, :len(r)], msk[b, :len(r)] = r, True
  meta = sequence.stack(metas)
  model.check_loss_targets(cfg, meta)  # a bound too small for a row: said here, not a NaN step later
  return (model.Batch(meta, np.stack(frames), iid, msk, np.stack(prev) if prev else None,
                      np.stack(kinds) if kinds else None),
          int(np.sum(meta.kind != sequence.PAD)))
