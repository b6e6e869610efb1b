"""DAgger rounds on top of a trained run (`python -m experiments.dagger`).

Round r (1-based): the current agent drives new train-split episodes (batched on the
device in one `lax.scan`, `pipeline.rollout_agent`); at each query the expert's action is
executed with probability beta_r = beta * decay^(r-1) (VLN-CE: 0.75) and the agent's
otherwise; every visited query state is labelled with the expert's merged action toward
the next unreached waypoint. The samples join the dataset (aggregation, shards
`dagger{r}-{start}-{end}`, idempotent), training continues from the last checkpoint for
`steps_per_round` more steps, and the round ends with an evaluation on val_unseen
(`training.run`). Progress lives in run_dir/dagger.json (atomic), so a killed round
restarts cleanly: committed shards are skipped, training resumes from its checkpoint.
Each finished round also appends dagger/* scalars (SR, SPL, NE, OS, beta, samples) to a
TensorBoard event file in the run directory, beside training's train/* and eval/*.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import numpy as np

from experiments import pipeline, training
from navid_jax import data, tblog, train_state


@dataclasses.dataclass(frozen=True)
class DaggerConfig:
  rounds: int = 2
  episodes_per_round: int = 16
  beta: float = 0.75            # expert probability in round 1
  beta_decay: float = 0.75      # beta_r = beta * beta_decay^(r-1): 0.75^r, VLN-CE's p^i (IL.DAGGER.p
                                # 0.75). At 0.5 (the default until 2026-12-22) the `tiny` agent
                                # collapsed into turning in place by round 7 (experiments/RESULTS.md)
  steps_per_round: int = 50     # training steps added per round

  def __post_init__(self):
    if self.rounds < 1 or self.episodes_per_round < 1 or self.steps_per_round < 0:
      raise ValueError(f'rounds, episodes_per_round must be >= 1 and steps_per_round >= 0, got {self}')
    if not (0 <= self.beta <= 1 and 0 <= self.beta_decay <= 1):
      raise ValueError(f'beta {self.beta} and beta_decay {self.beta_decay} must lie in [0, 1]')


DAGGER_PRESETS = {
    'tiny': DaggerConfig(),
    # One H100, one ~9 min call after `train --preset small`: 2 rounds of 256 episodes.
    'small': DaggerConfig(rounds=2, episodes_per_round=256, steps_per_round=250),
    'base': DaggerConfig(rounds=3, episodes_per_round=512, steps_per_round=1000),
}

DAGGER_SCALARS = ('round', 'beta', 'samples_added', 'dataset_samples', 'sr', 'spl', 'ne', 'os')


def load_progress(run_dir: str) -> list[dict]:
  path = os.path.join(run_dir, 'dagger.json')
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return json.load(f)['rounds']


def beta_of(dc: DaggerConfig, r: int) -> float:
  return dc.beta * dc.beta_decay ** (r - 1)


def collect_round(job: training.Job, dc: DaggerConfig, r: int, ds: data.Dataset, log=print) -> int:
  """Roll out the latest checkpoint's agent on round r's episodes; returns samples added."""
  train_state.check_resume_layout(job.run_dir, job.train)
  restored = train_state.restore_latest(job.run_dir, train_state.abstract_train_state(job.model, job.train))
  if restored is None:
    raise FileNotFoundError(f'no checkpoint in {job.run_dir!r}: train first (python -m experiments.train '
                            f'--run-dir {job.run_dir})')
  state, _ = restored
  tok = train_state.load_tokenizer(job.run_dir)
  ag = training.job_agent(job, tok)
  beta = beta_of(dc, r)
  first = job.run.train_episodes + (r - 1) * dc.episodes_per_round
  added = 0
  todo = range(first, first + dc.episodes_per_round)
  for idx in training.missing_chunks(ds, f'dagger{r}', todo, job.run.collect_batch):
    sid = f'dagger{r}-{idx[0]:07d}-{idx[-1] + 1:07d}'
    start = idx[0]
    w = pipeline.worlds('train', idx, job.sim, job.run.seed, qa=True)
    t0 = time.time()
    roll = pipeline.rollout_agent(ag, state.params, w, job.sim, jax.random.key(1000 * r + start), beta,
                                  mesh=training.job_mesh(job))
    valid = roll['valid']
    query = roll['queried'] & valid
    action = np.where(query, roll['labels'], -1).astype(np.int32)
    ids = [tok.encode_instruction(t, job.model.max_instruction_len) for t in w.texts]
    ds.append_shard(sid, dict(frames=roll['frames'], primitives=roll['primitives'], length=valid.sum(1),
                              action=action, query=query, instruction=w.texts, instr_ids=ids, qa=w.qa,
                              round=r, split='train', episode_id=[f'train:{i}' for i in idx],
                              **training.leg_fields(w, roll)))
    added += int(query.sum())
    sr = float(np.mean(roll['metrics']['success']))
    log(f'round {r}: {sid} {len(idx)} episodes (beta {beta:.2f}), {int(query.sum())} labelled '
        f'query states, agent-in-the-loop SR {sr:.2f}, {time.time() - t0:.1f}s')
  return added


def run(job: training.Job, dc: DaggerConfig, log=print) -> list[dict]:
  """All rounds; resumable. Returns the per-round records (also in dagger.json / dagger.md)."""
  done = {rec['round']: rec for rec in load_progress(job.run_dir)}
  ds = data.Dataset(os.path.join(job.run_dir, 'data'), job.model.actions)
  ds.cleanup()
  base_steps = job.train.total_steps
  started = time.time()  # run.time_limit_s counts from here, over all rounds
  records = [done[r] for r in sorted(done)]
  for r in range(1, dc.rounds + 1):
    if r in done:
      continue
    collect_round(job, dc, r, ds, log)
    rjob = dataclasses.replace(job, train=dataclasses.replace(
        job.train, total_steps=base_steps + r * dc.steps_per_round))
    result = training.run(rjob, log, started)
    if 'stopped_at_step' in result:  # run.time_limit_s: round r resumes on the next call
      log(f'round {r}: stopped by the time limit at step {result["stopped_at_step"]}')
      return records
    ds.refresh()
    added = sum(rec['num_samples'] for rec in ds.shards if rec['id'].startswith(f'dagger{r}-'))
    rec = dict(round=r, beta=beta_of(dc, r), samples_added=added,
               dataset_trajectories=ds.num_trajectories, dataset_samples=ds.num_samples,
               train_steps=rjob.train.total_steps,
               **{k: result[k] for k in ('sr', 'sr_lo', 'sr_hi', 'spl', 'ne', 'os')})
    records.append(rec)
    data.write_json_atomic(os.path.join(job.run_dir, 'dagger.json'), {'rounds': records}, indent=1)
    with tblog.EventWriter(job.run_dir, '.dagger') as tb:  # per round, at its last training step
      tb.scalars(rec['train_steps'], {f'dagger/{k}': float(rec[k]) for k in DAGGER_SCALARS})
    with open(os.path.join(job.run_dir, 'dagger.md'), 'w') as f:
      f.write(format_table(records))
    log(f'round {r} done: ' + ' '.join(f'{k} {v:.3g}' if isinstance(v, float) else f'{k} {v}'
                                       for k, v in rec.items()))
  return records


def format_table(records: list[dict]) -> str:
  """dagger.md: a row per round; SR with its 95% Wilson interval (not in the records of
  rounds run before it was kept)."""
  head = '| round | beta | samples added | dataset samples | train steps | SR [95% CI] | SPL | NE | OS |\n'
  head += '|---|---|---|---|---|---|---|---|---|\n'
  ci = lambda r: f" [{r['sr_lo']:.3f}, {r['sr_hi']:.3f}]" if 'sr_lo' in r else ''
  return head + ''.join(
      f"| {r['round']} | {r['beta']:.2f} | {r['samples_added']} | {r['dataset_samples']} | {r['train_steps']} "
      f"| {r['sr']:.3f}{ci(r)} | {r['spl']:.3f} | {r['ne']:.2f} | {r['os']:.3f} |\n" for r in records)
