"""A checkpoint's teacher-forced loss on its run's stored training rows, as they are and
mirrored (`python -m experiments.row_loss`).

The first `--rows` trajectories of the run's dataset, packed as training packs them
(`batches.traj_branches` and `rows_batch`, with the preset's run settings and the `--set`
overrides of the training command: the branch draw, `run.max_branches`; action packs only), go
through the model twice: unmirrored (`run.mirror_prob` 0) and every row mirrored
(`batches.mirror_trajectory`, `run.mirror_prob` 1). For each: the mean cross-entropy and
argmax accuracy over all answer tokens, and over the *side* tokens alone (the token that says
left or right in a turn answer). A model that reads the side has side-token CE well under
ln 2 = 0.693; one that holds both sides at even odds sits at ln 2. A model that treats the
mirrored world as the real one (mirror-equivariant) has about the same figures in both.
Three more views take the rows apart, the labels kept: `frames` (only the frames flipped),
`text` (only the instruction's sides swapped) and `prev` (only the previous primitives the
model is shown swapped). Where the model reads the side from an input, contradicting that
input alone raises the side token's loss.

  python -m experiments.row_loss --run-dir RUN --checkpoint latest [--preset tiny] \\
      [--rows 64] [--batch 8] [--set run.max_branches=12 ...] [--out FILE.json]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from experiments import batches, run_dirs, run_tool, training
from navid_jax import actions, data, llm, model
from navid_jax.config import override


def side_tokens(ag) -> list[int]:
  """The token ids where the 'turn left ...' and 'turn right ...' answers first differ."""
  ids, mask = np.asarray(ag.cand_ids), np.asarray(ag.cand_mask)
  acts = actions.all_actions(ag.cfg.actions)
  left = next(i for i, a in enumerate(acts) if a.kind == actions.LEFT)
  right = next(i for i, a in enumerate(acts) if a.kind == actions.RIGHT)
  n = min(mask[left].sum(), mask[right].sum())
  j = next(j for j in range(n) if ids[left, j] != ids[right, j])
  return [int(ids[left, j]), int(ids[right, j])]


VIEWS = ('real', 'mirrored', 'frames', 'text', 'prev')


def view_of(traj: dict, view: str, acfg) -> dict:
  """The stored trajectory as `view` shows it: 'real' as stored; 'mirrored' all of it
  (`batches.mirror_trajectory`); 'frames' only its frames flipped left-right; 'text' only its
  instruction's sides swapped; 'prev' only its executed primitives swapped, which the model
  sees as each frame's previous primitive (`model.prev_action`) (the labels kept in all three)."""
  if view == 'real':
    return traj
  if view == 'mirrored':
    return batches.mirror_trajectory(traj, acfg)
  mir = batches.mirror_trajectory(traj, acfg)
  out = dict(traj)
  if view == 'frames':
    out['frames'] = mir['frames']
  elif view == 'text':
    out['instruction'] = mir['instruction']
    out.pop('instr_ids', None), out.pop('instr_len', None)
  elif view == 'prev':
    out['primitives'] = mir['primitives']
  else:
    raise ValueError(f'view {view!r} unknown; expected one of {VIEWS}')
  return out


def parse(argv: list[str]) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog='python -m experiments.row_loss', description=__doc__.split('\n\n')[0])
  p.add_argument('--run-dir', required=True)
  p.add_argument('--checkpoint', default='latest', help="'best', 'latest' or a step number")
  p.add_argument('--preset', default='tiny', choices=sorted(training.RUN_PRESETS),
                 help="the run settings' preset (with --set: the training command's)")
  p.add_argument('--set', nargs='*', default=[], metavar='SECTION.FIELD=VALUE',
                 help="run settings of the training command (e.g. run.max_branches=12); 'model' and "
                      "'train' come from the checkpoint")
  p.add_argument('--rows', type=int, default=64, help='the first N trajectories of the dataset')
  p.add_argument('--batch', type=int, default=8, help='rows a forward pass')
  p.add_argument('--out', default=None, help='write the figures as JSON here')
  a = p.parse_args(argv)
  for name in ('rows', 'batch'):
    if getattr(a, name) < 1:
      p.error(f'--{name} {getattr(a, name)}: expected at least 1')
  return a


def _stats_fn(cfg):
  @jax.jit
  def stats(params, batch):
    hist, cur = model.encode_episode(params, cfg, batch.frames, batch.instr_ids, batch.instr_mask, batch.prev)
    _, hidden = model.forward_sequence(params, cfg, batch.meta, hist, cur, return_logits=False)
    tgt = jnp.asarray(batch.meta.target)
    lg = llm.logits_from_hidden(params['llm'], cfg.llm, hidden)
    ce = -jnp.take_along_axis(jax.nn.log_softmax(lg, -1), jnp.maximum(tgt, 0)[..., None], -1)[..., 0]
    return ce, jnp.argmax(lg, -1) == tgt, tgt
  return stats


def run(a: argparse.Namespace, log=print) -> dict:
  policy, scfg = run_dirs.load_agent(a.run_dir, a.checkpoint)
  ag, params = policy.agent, policy.params
  path = os.path.join(a.run_dir, 'data')
  if not os.path.isdir(path):
    raise FileNotFoundError(f'no dataset at {path!r} (written by python -m experiments.train)')
  ds = data.Dataset(path, ag.cfg.actions)
  n = len(ds)
  if a.rows > n:
    raise ValueError(f'--rows {a.rows}: the dataset at {path!r} holds {n} trajectories')
  job = override(training.make_job(a.preset, a.run_dir), a.set)
  # the checkpoint's model, not the preset's; action packs only (no co-training draw); the
  # mirroring is done here, for every row or none
  job = dataclasses.replace(job, model=ag.cfg, sim=scfg, run=dataclasses.replace(
      job.run, mirror_prob=0.0, reasoning_ratio=0.0, qa_ratio=0.0, progress_ratio=0.0))
  answers = batches.answer_table(ag.tok, ag.cfg.actions, job.run.decision_weight)
  side = side_tokens(ag)
  stats = _stats_fn(ag.cfg)
  res = dict(policy=policy.name, source=policy.source, rows=a.rows, side_tokens=side)
  for view in VIEWS:
    ce_all, ok_all, ce_side, ok_side = [], [], [], []
    for s in range(0, a.rows, a.batch):
      rows = []
      for i in range(s, min(s + a.batch, a.rows)):
        traj = ds.trajectory(i)
        traj = view_of(traj, view, ag.cfg.actions)
        rng = np.random.default_rng([job.train.seed, i])  # the same branches in both views
        ins, br = batches.traj_branches(job, ag.tok, ag.tp, traj, rng, None, answers)
        rows.append((traj, ins, br))
      batch, _ = batches.rows_batch(job, ag.tp, rows)
      ce, ok, tgt = map(np.asarray, stats(params, batch))
      real, sd = tgt >= 0, np.isin(tgt, side)
      ce_all.append(ce[real]), ok_all.append(ok[real]), ce_side.append(ce[sd]), ok_side.append(ok[sd])
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros((0,))
    ce_all, ok_all, ce_side, ok_side = map(cat, (ce_all, ok_all, ce_side, ok_side))
    mean = lambda x: float(x.mean()) if len(x) else float('nan')
    res[view] = dict(answer_ce=mean(ce_all), answer_acc=mean(ok_all), answer_tokens=int(len(ce_all)),
                     side_ce=mean(ce_side), side_acc=mean(ok_side), side_tokens=int(len(ce_side)))
    r = res[view]
    log(f'{policy.name}, {a.rows} training rows, {view}: answer tokens CE {r["answer_ce"]:.4f} acc '
        f'{r["answer_acc"]:.4f} ({r["answer_tokens"]}); side token CE {r["side_ce"]:.4f} acc '
        f'{r["side_acc"]:.4f} ({r["side_tokens"]}; ln 2 = 0.6931)')
  return res


def main(argv: list[str]) -> int:
  return run_tool(parse, run, argv)


if __name__ == '__main__':
  sys.exit(main(sys.argv[1:]))
