"""What training packs hold, by action kind: `python -m experiments.branch_stats --run-dir DIR
[--preset tiny] [--set section.field=value ...] [--draws 4] [--out F.json]`.

For the run's stored dataset (DIR/data, DIR/tokenizer.json) and its config (the preset and
overrides the run was started with), each trajectory's action branches are drawn `--draws`
times as training draws them (`batches.traj_branches`, then `batches.row_pack`), and the
share of stop / forward / left / right answers is counted three ways: among the query
labels of the data, among the drawn branches, and among the branches a row keeps (what
the loss sees). A kind kept much rarer than it is labelled is one the model barely learns:
before 2026-12-19 the final stop of a trajectory was kept at 0.0% against 4.4% of labels
in the `tiny` runs with 12 branches a row (`experiments/RESULTS.md`). Host only: no model.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from experiments import batches, training
from navid_jax import actions, data, sequence, train_state
from navid_jax.config import override, replace_nested

KINDS = ('stop', 'forward', 'left', 'right')


def branch_shares(job: training.Job, tok, trajs, draws: int = 4, seed: int = 0) -> dict:
  """Shares of each action kind among the labels of `trajs`' queries, the drawn branches
  and the kept ones (co-training packs excluded: run.reasoning_ratio and qa_ratio are
  taken as 0), with the mean branches drawn and kept per row and packs per draw."""
  if draws < 1:
    raise ValueError(f'draws must be >= 1, got {draws}')
  job = replace_nested(job, {'run': dict(reasoning_ratio=0.0, qa_ratio=0.0)})
  tp = sequence.Template.build(tok, job.model)
  answers = batches.answer_table(tok, job.model.actions, job.run.decision_weight)
  kind_of = lambda idx: actions.kinds_of(idx, job.model.actions)
  counts = {w: np.zeros(len(KINDS)) for w in ('labels', 'drawn', 'kept')}
  rows = drawn = kept = packs = 0
  for i, traj in enumerate(trajs):
    q = np.nonzero(np.asarray(traj['query'])[:int(traj['length'])])[0]
    counts['labels'] += np.bincount(kind_of(np.asarray(traj['action'])[q]), minlength=len(KINDS))
    for d in range(draws):
      rng = np.random.default_rng([seed, i, d])
      _, br = batches.traj_branches(job, tok, tp, traj, rng, answers=answers)
      label = {int(b[0]): int(traj['action'][b[0]]) for b in br}
      pack = batches.row_pack(job, tp, br, rng)
      ts = np.unique(pack.frame[pack.kind == sequence.BRANCH]).astype(int)
      counts['drawn'] += np.bincount(kind_of(list(label.values())), minlength=len(KINDS))
      counts['kept'] += np.bincount(kind_of([label[t] for t in ts]), minlength=len(KINDS))
      rows, drawn, kept = rows + 1, drawn + len(br), kept + len(ts)
      packs += len(training.pipeline.make_packs(br, tp, job.run.pack_len, job.run.max_branches,
                                                job.model.max_answer_len * 4))
  if not rows:
    raise ValueError('branch_shares needs at least one trajectory')
  out = {w: {k: float(c[j] / max(c.sum(), 1)) for j, k in enumerate(KINDS)} for w, c in counts.items()}
  out.update(rows=rows, drawn_per_row=drawn / rows, kept_per_row=kept / rows, packs_per_draw=packs / rows,
             branch_draw=job.run.branch_draw)
  return out


def main(argv: list[str]) -> None:
  p = argparse.ArgumentParser(prog='python -m experiments.branch_stats', description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--run-dir', required=True)
  p.add_argument('--preset', default='tiny', choices=sorted(training.RUN_PRESETS))
  p.add_argument('--set', nargs='*', default=[], metavar='SECTION.FIELD=VALUE')
  p.add_argument('--draws', type=int, default=4, help='draws per trajectory')
  p.add_argument('--out', default=None, help='JSON file for the result')
  a = p.parse_args(argv)
  for need in ('data', 'tokenizer.json'):
    if not os.path.exists(os.path.join(a.run_dir, need)):
      raise SystemExit(f'{a.run_dir!r} has no {need}: give the run directory of a run that collected data')
  job = override(training.make_job(a.preset, a.run_dir), a.set)
  ds = data.Dataset(os.path.join(a.run_dir, 'data'))
  tok = train_state.load_tokenizer(a.run_dir)
  res = {}
  for draw in training.BRANCH_DRAWS:
    res[draw] = branch_shares(replace_nested(job, {'run': dict(branch_draw=draw)}), tok,
                              (ds.trajectory(i) for i in range(ds.num_trajectories)), a.draws)
  print(f'{ds.num_trajectories} trajectories x {a.draws} draws; run.max_branches {job.run.max_branches}, '
        f'run.pack_len {job.run.pack_len}, run.stop_weight {job.run.stop_weight}')
  print(f"{'':>16}" + ''.join(f'{k:>9}' for k in KINDS) + f"{'per row':>10}")
  print(f"{'labels':>16}" + ''.join(f"{res['subset']['labels'][k]:9.4f}" for k in KINDS))
  for draw, r in res.items():
    for w in ('drawn', 'kept'):
      print(f'{draw + " " + w:>16}' + ''.join(f'{r[w][k]:9.4f}' for k in KINDS) + f"{r[w + '_per_row']:10.2f}")
  if a.out:
    with open(a.out, 'w') as f:
      json.dump(res, f, indent=1)


if __name__ == '__main__':
  main(sys.argv[1:])
