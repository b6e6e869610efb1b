"""Train the RGB-Seq2Seq baseline (`navid_jax.seq2seq`): `python -m experiments.train_seq2seq
[--preset tiny|small|base] [--run-dir DIR] [--data-from NAVID_RUN_DIR] [--set section.field=value ...]`.

The same data as NaVid's training: the oracle trajectories (round-0 shards) of a NaVid run
directory and its tokenizer (--data-from), or, without it, collected into DIR/data exactly
as `python -m experiments.train` does (`training.get_tokenizer`, `training.collect`: the
preset's train episodes and seed). Labels: the expert primitive stored at every step.
DAgger shards hold labels at query steps only, so they are left out. The same optimiser
and loop rules (train_state's AdamW, warm-up + cosine, the train preset; a non-finite loss
stops the run), evaluation on run.eval_split every train.eval_every steps through the
evaluator's rollout (`evaluation.policy_metrics`), orbax checkpoints kept best by SPL.
Sections: seq2seq (Seq2SeqConfig), sim, train, run. Started again on DIR, it resumes.
Evaluate: `python -m experiments.evaluate --baseline seq2seq-rgb --run-dir DIR`.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import enable_compile_cache, evaluation, pipeline, plots, training
from navid_jax import data, train_state
from navid_jax import seq2seq as s2s
from navid_jax.config import ActionConfig, get_config, override
from navid_jax.tokenizer import Tokenizer
from sim.config import SimConfig


@dataclasses.dataclass(frozen=True)
class Job:
  preset: str
  run_dir: str
  seq2seq: s2s.Seq2SeqConfig
  sim: SimConfig
  train: train_state.TrainConfig
  run: training.RunConfig
  data_from: str = ''       # a NaVid run directory whose data/ and tokenizer.json to use


def make_job(preset: str, run_dir: str, data_from: str = '', sets: list[str] = ()) -> Job:
  """The preset's seq2seq, sim, train and run configs (`training.make_job`'s), then `sets`."""
  if preset not in s2s.PRESETS or preset not in training.RUN_PRESETS:
    raise ValueError(f'unknown preset {preset!r}; expected one of {sorted(set(s2s.PRESETS) & set(training.RUN_PRESETS))}')
  nj = training.make_job(preset, run_dir)
  job = Job(preset, run_dir, s2s.get_config(preset), nj.sim, nj.train, nj.run, data_from)
  job = override(job, list(sets))
  if job.sim.image_size != job.seq2seq.image_size:
    raise ValueError(f'sim renders {job.sim.image_size} px frames but seq2seq.image_size is '
                     f'{job.seq2seq.image_size}; set both alike')
  return job


def _navid_job(job: Job) -> training.Job:
  return training.Job(job.run_dir, get_config(job.preset), job.sim, job.train, job.run)


def prepare_data(job: Job, log=print) -> tuple[Tokenizer, data.Dataset]:
  """(tokenizer, dataset): --data-from's, or collected into run_dir as experiments.train does."""
  if job.data_from:
    src = os.path.abspath(job.data_from)
    index, tok_path = os.path.join(src, 'data', 'index.json'), os.path.join(src, 'tokenizer.json')
    for p in (index, tok_path):
      if not os.path.exists(p):
        raise FileNotFoundError(f'{p!r} does not exist; --data-from expects a NaVid run directory '
                                f'(python -m experiments.train) with data/ and tokenizer.json')
    with open(index, encoding='utf-8') as f:
      acfg = ActionConfig(**json.load(f)['actions'])
    return Tokenizer.load(tok_path), data.Dataset(os.path.join(src, 'data'), acfg)
  nj = _navid_job(job)
  w = pipeline.worlds('train', list(range(min(job.run.train_episodes, 256))), job.sim, job.run.seed, qa=True)
  tok = training.get_tokenizer(nj, w)
  ds = data.Dataset(os.path.join(job.run_dir, 'data'), nj.model.actions)
  ds.cleanup()
  training.collect(nj, ds, tok, log)
  return tok, ds


def oracle_indices(ds: data.Dataset) -> tuple[np.ndarray, int]:
  """(indices of the trajectories in round-0 shards, their longest length)."""
  idx, start, longest = [], 0, 0
  for rec in ds.shards:
    if rec['rounds'] == [0]:
      idx += range(start, start + rec['num_trajectories'])
      longest = max(longest, rec['max_len'])
    start += rec['num_trajectories']
  return np.asarray(idx, np.int64), longest


class Trajectories:
  """Batches of stored trajectories for the seq2seq: frames padded to T steps, instructions
  re-encoded at the model's max_instruction_len (as the evaluator encodes them)."""

  def __init__(self, ds: data.Dataset, tok: Tokenizer, cfg: s2s.Seq2SeqConfig, t_pad: int):
    self.ds, self.tok, self.cfg, self.t_pad = ds, tok, cfg, t_pad
    self._ins: dict[int, list[int]] = {}

  def batch(self, indices) -> s2s.Batch:
    g = self.ds.gather([int(i) for i in indices], pad_to=self.t_pad)
    valid = np.arange(self.t_pad)[None] < g['length'][:, None]
    lq = self.cfg.max_instruction_len
    ids, msk = np.zeros((len(indices), lq), np.int32), np.zeros((len(indices), lq), bool)
    for b, (i, text) in enumerate(zip(indices, g['instruction'])):
      ins = self._ins.setdefault(int(i), self.tok.encode_instruction(text, lq))
      ids[b, :len(ins)], msk[b, :len(ins)] = ins, True
    acts = np.where(valid, g['primitives'], 0).astype(np.int32)
    return s2s.Batch(jnp.asarray(g['frames']), jnp.asarray(ids), jnp.asarray(msk), jnp.asarray(acts),
                     jnp.asarray(valid))


def batches(eligible: np.ndarray, batch_size: int, seed: int, position: dict | None):
  """Full batches of `data.epoch_order` permutations of `eligible`; yields (indices,
  position), position = {'epoch', 'offset'} to resume after that batch."""
  pos = dict(position or {'epoch': 0, 'offset': 0})
  while True:
    order = data.epoch_order(seed, pos['epoch'], eligible)
    o = pos['offset']
    if o + batch_size > len(order) - len(order) % batch_size:
      pos = {'epoch': pos['epoch'] + 1, 'offset': 0}
      continue
    pos = {'epoch': pos['epoch'], 'offset': o + batch_size}
    yield order[o:o + batch_size], dict(pos)


def run(job: Job, log=print) -> dict:
  """Data, then training with evaluations; returns the last evaluation (stopped by
  run.time_limit_s: the step it stopped at, as `training.run`). Resumable."""
  t_job = time.time()
  os.makedirs(job.run_dir, exist_ok=True)
  cfg, tcfg, rc = job.seq2seq, job.train, job.run
  marker = os.path.join(job.run_dir, s2s.RUN_FILE)
  if not os.path.exists(marker) and train_state.all_steps(job.run_dir):
    raise ValueError(f'{job.run_dir!r} holds checkpoints of another model (no {s2s.RUN_FILE}); '
                     f'give a new --run-dir for the seq2seq')
  tok, ds = prepare_data(job, log)
  if tok.vocab_size > cfg.vocab_size:
    raise ValueError(f'tokenizer has {tok.vocab_size} ids, more than seq2seq.vocab_size {cfg.vocab_size}')
  eligible, t_pad = oracle_indices(ds)
  if len(eligible) < 1:
    raise ValueError(f'no oracle (round-0) trajectories in {ds.root!r}')
  acts = np.zeros((len(eligible), t_pad), np.int32)   # the reference actions, for the inflection weight
  lengths = np.zeros((len(eligible),), np.int64)
  for b, i in enumerate(eligible):
    t = ds.trajectory(int(i))
    if b == 0 and t['frames'].shape[1:] != (cfg.image_size, cfg.image_size, 3):
      raise ValueError(f'frames in {ds.root!r} are {list(t["frames"].shape[1:])}, the seq2seq expects '
                       f'{[cfg.image_size, cfg.image_size, 3]} (seq2seq.image_size)')
    acts[b, :len(t['primitives'])], lengths[b] = t['primitives'], t['length']
  coef = s2s.inflection_coef(acts, np.arange(t_pad)[None] < lengths[:, None]) if cfg.inflection_weighting else 1.0
  trajs = Trajectories(ds, tok, cfg, t_pad)
  meta = dict(kind='seq2seq-rgb', preset=job.preset, model=train_state.config_to_dict(cfg),
              train=train_state.config_to_dict(tcfg), run=train_state.config_to_dict(rc),
              sim=train_state.config_to_dict(job.sim), data=ds.root, trajectories=int(len(eligible)),
              inflection_coef=coef)
  if os.path.exists(marker):
    with open(marker, encoding='utf-8') as f:
      old = json.load(f)
    if old.get('model') != meta['model']:
      raise ValueError(f'{marker!r} was written with seq2seq config {old.get("model")}, this run has '
                       f'{meta["model"]}; use a new --run-dir')
  data.write_json_atomic(marker, meta, indent=1)
  log(f'seq2seq-rgb: {len(eligible)} oracle trajectories from {ds.root} (padded to {t_pad} steps), '
      f'inflection weight {coef:.2f}')
  w_eval = pipeline.worlds(rc.eval_split, list(range(rc.eval_episodes)), job.sim, rc.seed)
  train_state.check_resume_layout(job.run_dir, tcfg)
  restored = train_state.restore_latest(job.run_dir, s2s.abstract_train_state(cfg, tcfg))
  if restored is None:
    state, pos = s2s.init_train_state(jax.random.key(tcfg.seed), cfg, tcfg), None
  else:
    state, extra = restored
    pos = extra.get('data_position')
    log(f'resumed from step {int(state.step)}')
  ckpt = train_state.open_checkpoints(job.run_dir, cfg, tcfg, tok)
  step_fn = s2s.jit_train_step(cfg, tcfg)
  bs = min(tcfg.batch_size, len(eligible))
  it = batches(eligible, bs, tcfg.seed, pos)
  log_path = os.path.join(job.run_dir, 'log.jsonl')
  result, t0, step = {}, time.time(), int(state.step)
  step0 = step
  evaluate = lambda params, k: evaluation.policy_metrics(
      evaluation.seq2seq_policy(cfg, tok, params), w_eval, job.sim, jax.random.key(k))
  while step < tcfg.total_steps:
    idx, pos = next(it)
    state, m = step_fn(state, trajs.batch(idx), coef)
    train_state.raise_if_non_finite(m, step)
    step += 1
    recs = []
    if step % rc.log_every == 0 or step == 1:
      el = time.time() - t0
      recs.append(dict(step=step, loss=float(m['loss']), action_acc=float(m['acc']), lr=float(m['lr']),
                       grad_norm=float(m['grad_norm']), sec=round(el, 1),
                       eta_s=round(el / max(step - step0, 1) * (tcfg.total_steps - step))))
      log(f'[{step}/{tcfg.total_steps}] ' + ' '.join(f'{k} {v:.4g}' for k, v in recs[-1].items() if k != 'step'))
    if step % tcfg.eval_every == 0 or step == tcfg.total_steps:
      result = evaluate(state.params, step)
      log(f'eval step {step} on {rc.eval_split}: ' + ' '.join(f'{k} {v:.3f}' for k, v in result.items()))
      recs.append(dict(step=step, eval=result))
      train_state.save(ckpt, state, {'data_position': pos}, metrics=result)
    elif step % tcfg.save_every == 0:
      train_state.save(ckpt, state, {'data_position': pos})
    if recs:
      with open(log_path, 'a') as f:
        f.write(''.join(json.dumps(r) + '\n' for r in recs))
    if training.over_time(rc, t_job, step, tcfg.total_steps):
      return training.stop_for_time(ckpt, state, pos, t_job, step, tcfg.total_steps, job.run_dir, log)
  ckpt.close()
  plots.training_curves(log_path, os.path.join(job.run_dir, 'curves.png'))
  return result or evaluate(state.params, step)


def parse(argv: list[str]) -> Job:
  p = argparse.ArgumentParser(prog='python -m experiments.train_seq2seq', description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--preset', default='tiny', choices=sorted(set(s2s.PRESETS) & set(training.RUN_PRESETS)))
  p.add_argument('--run-dir', default=None, help='default runs/seq2seq-<preset>')
  p.add_argument('--data-from', default='', help="a NaVid run directory: train on its data/ with its tokenizer")
  p.add_argument('--set', nargs='*', default=[], metavar='SECTION.FIELD=VALUE',
                 help='sections seq2seq, sim, train, run (e.g. train.total_steps=200 seq2seq.hidden=256)')
  a = p.parse_args(argv)
  return make_job(a.preset, a.run_dir or f'runs/seq2seq-{a.preset}', a.data_from, a.set)


def main(argv: list[str]) -> None:
  try:
    job = parse(argv)
  except ValueError as e:
    raise SystemExit(f'error: {e}') from None
  enable_compile_cache()
  print(f'RGB-Seq2Seq training: run dir {job.run_dir}', flush=True)
  try:
    result = run(job, log=lambda s: print(s, flush=True))
  except (FileNotFoundError, ValueError) as e:
    raise SystemExit(f'error: {e}') from None
  print(training.result_line(result))


if __name__ == '__main__':
  main(sys.argv[1:])
