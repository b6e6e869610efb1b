"""The training job behind `python -m experiments.train` (and the DAgger rounds' training).

Stages, each resumable from the run directory:
  1. tokenizer: BPE trained on the train split's text only (instructions, prompts, answers,
     scene QA), saved as run_dir/tokenizer.json;
  2. oracle collection on device into run_dir/data (atomic, idempotent shards);
  3. training on packed trajectories (AdamW, warm-up + cosine), with co-training branches
     (instruction reasoning, scene QA) by ratio, evaluation on fixed val_unseen episodes
     with the incremental agent every `eval_every` steps, orbax checkpoints (best by SPL).
Metrics go to run_dir/log.jsonl and, as TensorBoard scalars (train/loss, train/answer_acc
(token accuracy on answer tokens), train/lr, train/grad_norm, train/tok_per_s, eval/sr
and its 95% Wilson interval eval/sr_lo, eval/sr_hi, eval/spl, eval/ne, eval/os, ...), to event
files in run_dir (`navid_jax.tblog`).
"""
from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import numpy as np

from experiments import batches, pipeline, plots
from navid_jax import actions, data, sequence, tblog, train_state, vision_warmup
from navid_jax import agent as agent_lib
from navid_jax.config import NaVidConfig, get_config, replace_nested
from navid_jax.tokenizer import Tokenizer, train_bpe
from sim import episodes as ep_lib
from sim import metrics as metrics_lib
from sim.config import SimConfig, get_sim_config


BRANCH_DRAWS = ('subset', 'window')


@dataclasses.dataclass(frozen=True)
class RunConfig:
  """What the job does, beyond the model (NaVidConfig), sim (SimConfig) and optimiser (TrainConfig)."""
  train_episodes: int = 32       # oracle trajectories collected from the train split
  collect_batch: int = 16        # worlds per on-device collection call
  eval_episodes: int = 8         # fixed val_unseen episodes for evaluation on the way
  eval_split: str = 'val_unseen'
  pack_len: int = 1536           # tokens per packed sequence (static shape)
  max_branches: int = 4          # query branches per pack
  reasoning_ratio: float = 0.1   # share of packs that are instruction reasoning
  qa_ratio: float = 0.1          # share of packs that are scene QA
  progress_ratio: float = 0.0    # share of packs that are instruction progress: at query steps
                                 # of a trajectory, "which part of the instruction are you
                                 # carrying out now?" answered with the current leg's clause
                                 # (`sim.instructions.r2r_clauses`; trajectories collected
                                 # before 2026-12-22 have no legs and give action packs)
  cotrain_start: int = 0         # training step from which reasoning/QA packs are mixed in
                                 # (0: from the start, as the paper; experiments/RESULTS.md)
  vocab_size: int = 0            # tokenizer size; 0 = the LLM's vocab_size
  log_every: int = 10
  seed: int = 0
  mesh: str = ''                 # '' = one device; 'data=4,fsdp=2': sharded (navid_jax.sharding)
  eval_agreement: bool = True    # evaluations also roll out with the expert driving (beta 1)
                                 # and report the agent's agreement with its labels
  agree_train_episodes: int = 0  # with eval_agreement: also on the first N train episodes
                                 # (agree_train: does it fit its data, apart from generalising)
  decision_weight: float = 1.0   # relative loss weight of an action answer's decision tokens
                                 # (kind, direction, amount: where the answers' trie branches)
                                 # against its template tokens; each branch still sums to 1
  branch_draw: str = 'subset'    # which queries of a trajectory a pack trains on: 'subset',
                                 # max_branches of them drawn uniformly (each query, the final
                                 # stop too, as likely as any other), or 'window', a run of
                                 # max_branches consecutive ones from a uniform start, the
                                 # first pack kept where they need several (the draw until
                                 # 2026-12-19: the final stop is then rarely trained on;
                                 # `python -m experiments.branch_stats` counts it)
  stop_weight: float = 1.0       # loss weight of a stop-answer branch against another branch's 1
                                 # (the stop is one query of ~25 in an episode)
  vision_warmup_steps: int = 0   # > 0: the ViT first learns the expert's action from frames
                                 # (navid_jax.vision_warmup), before the first training step
  vision_warmup_batch: int = 64
  vision_warmup_lr: float = 1e-3
  prev_dropout: float = 0.0      # with model.prev_action: chance that a training frame's
                                 # previous primitive is blanked (as at frame 0), so the
                                 # model cannot lean on copying its last action
  mirror_prob: float = 0.0       # chance that a training row is its trajectory mirrored
                                 # (mirror_trajectory: frames flipped left-right, left and
                                 # right swapped in actions, primitives and text), so the side
                                 # of a turn must be read from the frames
  time_limit_s: float = 0.0      # > 0: stop (checkpoint saved) once the job has run this long;
                                 # started again on the run dir it resumes (GPU calls of <= 10 min)

  def __post_init__(self):
    for name in ('train_episodes', 'collect_batch', 'eval_episodes', 'pack_len', 'max_branches', 'log_every'):
      if getattr(self, name) < 1:
        raise ValueError(f'RunConfig.{name}={getattr(self, name)} must be >= 1')
    self.warmup_config()  # its checks name the bad vision_warmup_* value
    if self.agree_train_episodes < 0:
      raise ValueError(f'RunConfig.agree_train_episodes={self.agree_train_episodes} must be >= 0')
    if self.branch_draw not in BRANCH_DRAWS:
      raise ValueError(f'RunConfig.branch_draw={self.branch_draw!r} unknown; expected one of {BRANCH_DRAWS}')
    if not self.stop_weight > 0:
      raise ValueError(f'RunConfig.stop_weight={self.stop_weight} must be > 0')
    if not self.decision_weight > 0:
      raise ValueError(f'RunConfig.decision_weight={self.decision_weight} must be > 0')
    if not self.time_limit_s >= 0:
      raise ValueError(f'RunConfig.time_limit_s={self.time_limit_s} must be >= 0 (0 = no limit)')
    if not 0 <= self.prev_dropout < 1:
      raise ValueError(f'RunConfig.prev_dropout={self.prev_dropout} must lie in [0, 1)')
    if not 0 <= self.mirror_prob <= 1:
      raise ValueError(f'RunConfig.mirror_prob={self.mirror_prob} must lie in [0, 1]')
    if self.cotrain_start < 0:
      raise ValueError(f'RunConfig.cotrain_start={self.cotrain_start} must be >= 0')
    for name in ('reasoning_ratio', 'qa_ratio', 'progress_ratio'):
      if not 0 <= getattr(self, name) <= 1:
        raise ValueError(f'RunConfig.{name}={getattr(self, name)} must lie in [0, 1]')
    if not self.reasoning_ratio + self.qa_ratio + self.progress_ratio <= 1:
      raise ValueError(f'reasoning_ratio + qa_ratio + progress_ratio must be at most 1, got '
                       f'{self.reasoning_ratio} + {self.qa_ratio} + {self.progress_ratio}')
    if self.eval_split not in ep_lib.SPLITS:
      raise ValueError(f'eval_split {self.eval_split!r} unknown; expected one of {ep_lib.SPLITS}')

  def warmup_config(self, seed: int = 0) -> vision_warmup.WarmupConfig:
    return vision_warmup.WarmupConfig(self.vision_warmup_steps, self.vision_warmup_batch,
                                      self.vision_warmup_lr, seed=seed)


def over_time(rc: RunConfig, started: float, step: int, total: int) -> bool:
  """run.time_limit_s is set, spent since `started`, and training is not yet done."""
  return bool(rc.time_limit_s) and time.time() - started > rc.time_limit_s and step < total


def stop_for_time(ckpt, state, pos, started: float, step: int, total: int, run_dir: str, log) -> dict:
  """Save the state now and return what a run stopped by run.time_limit_s returns."""
  train_state.save(ckpt, state, {'data_position': pos}, force=True)
  log(f'time limit: stopped after {time.time() - started:.0f} s at step {step} of {total} '
      f'(checkpoint saved; run again on {run_dir} to resume)')
  ckpt.close()
  return dict(stopped_at_step=step, total_steps=total)


def result_line(result: dict) -> str:
  """The entry points' last line: the final evaluation, or where the time limit stopped it."""
  if 'stopped_at_step' in result:
    return (f"stopped at step {result['stopped_at_step']} of {result['total_steps']} by run.time_limit_s; "
            'run the same command again to resume')
  return 'final evaluation: ' + json.dumps(result)


RUN_PRESETS = {
    # The embedded default: about 5 minutes on a 2-core CPU.
    'tiny': RunConfig(train_episodes=16, collect_batch=16, eval_episodes=4, pack_len=1280, max_branches=3),
    # One GPU: 2048 oracle episodes (71k query samples; ~50 s with its compile), then
    # 2000 steps of 8 packs x up to 24 branches (~5 passes). Measured on an H100
    # (2026-12-14): a row is padded to pack_len whatever it holds, so 24 branches instead
    # of 8 cost 0.167 s a step instead of 0.15 and carry about 3x the query samples
    # (110k real tokens/s against 70k); an evaluation of 128 episodes with the agreement
    # rollouts ~170 s the first time (most of it compiles). A 10-minute GPU call fits
    # ~2500 steps: run.time_limit_s stops it cleanly, the next call resumes.
    # pack_len fits a 400-frame DAgger trajectory's history (7 + 399 x 5) plus a branch;
    # branches that do not fit a row are left for another draw (`make_packs`).
    'small': RunConfig(train_episodes=2048, collect_batch=256, eval_episodes=128, pack_len=2560,
                       max_branches=24, log_every=50),
    'base': RunConfig(train_episodes=8192, collect_batch=256, eval_episodes=256, pack_len=4096,
                      max_branches=8, log_every=50),
}
SIM_PRESET = {'tiny': 'tiny', 'small': 'small', 'base': 'base', 'navid_7b': 'base'}
# Model fields a job preset sets beyond the model preset: bf16 compute for the GPU presets.
JOB_MODEL = {'small': dict(dtype='bfloat16'), 'base': dict(dtype='bfloat16')}


@dataclasses.dataclass(frozen=True)
class Job:
  run_dir: str
  model: NaVidConfig
  sim: SimConfig
  train: train_state.TrainConfig
  run: RunConfig


def make_job(preset: str, run_dir: str, **overrides) -> Job:
  """Presets by name; overrides keyed 'model', 'sim', 'train', 'run' (dicts of fields,
  a dict for a section: model=dict(llm=dict(max_len=4096)))."""
  if preset not in RUN_PRESETS:
    raise ValueError(f'unknown preset {preset!r}; expected one of {sorted(RUN_PRESETS)}')
  sections = {'model': get_config(preset, **JOB_MODEL.get(preset, {})), 'sim': get_sim_config(SIM_PRESET[preset]),
              'train': train_state.get_train_config(preset), 'run': RUN_PRESETS[preset]}
  for k, v in overrides.items():
    if k not in sections:
      raise ValueError(f'override section {k!r} unknown; expected one of {sorted(sections)}')
    sections[k] = replace_nested(sections[k], v)
  return Job(run_dir, **sections)


# ---- stage 1: tokenizer ----------------------------------------------------------------

def tokenizer_texts(w: pipeline.Worlds, cfg: NaVidConfig, progress: bool = False) -> list[str]:
  """The BPE's training text (with `progress`, the progress pack's prompt too; off, the
  tokenizer of runs without that pack is as it was before the pack existed)."""
  texts = list(w.texts) + [sequence.NAV_PROMPT, sequence.REASON_PROMPT, sequence.QA_PROMPT, 'USER: ASSISTANT:']
  texts += [sequence.PROGRESS_PROMPT] if progress else []
  texts += [actions.format_action(a, cfg.actions) for a in actions.all_actions(cfg.actions)] * 20
  for pairs in w.qa:
    texts += [f'{q} {a}' for q, a in pairs]
  return texts


def get_tokenizer(job: Job, w: pipeline.Worlds) -> Tokenizer:
  path = os.path.join(job.run_dir, 'tokenizer.json')
  if os.path.exists(path):
    return Tokenizer.load(path)
  tok = train_bpe(tokenizer_texts(w, job.model, job.run.progress_ratio > 0),
                  job.run.vocab_size or job.model.llm.vocab_size)
  tok.save(path)
  return tok


# ---- stage 2: oracle collection --------------------------------------------------------

def covered(ds: data.Dataset, prefix: str) -> set[int]:
  """Episode indices already in shards named `{prefix}-{start}-{end}` (end exclusive)."""
  out: set[int] = set()
  for rec in ds.shards:
    parts = rec['id'].rsplit('-', 2)
    if len(parts) == 3 and parts[0] == prefix:
      out.update(range(int(parts[1]), int(parts[2])))
  return out


def missing_chunks(ds: data.Dataset, prefix: str, indices: range, size: int) -> list[list[int]]:
  """Runs of not yet collected indices, cut into chunks of at most `size` (so a restart
  with another batch size never collects an episode twice)."""
  have = covered(ds, prefix)
  todo = [i for i in indices if i not in have]
  chunks: list[list[int]] = []
  for i in todo:
    if chunks and chunks[-1][-1] == i - 1 and len(chunks[-1]) < size:
      chunks[-1].append(i)
    else:
      chunks.append([i])
  return chunks


def job_mesh(job: Job):
  """The job's device mesh (`RunConfig.mesh`), or None for one device."""
  from navid_jax import sharding
  return sharding.make_mesh(job.run.mesh) if job.run.mesh else None


def collect(job: Job, ds: data.Dataset, tok: Tokenizer, log=print) -> None:
  """Oracle trajectories for train episodes 0..train_episodes-1, in shards of collect_batch."""
  for idx in missing_chunks(ds, 'oracle', range(job.run.train_episodes), job.run.collect_batch):
    sid = f'oracle-{idx[0]:07d}-{idx[-1] + 1:07d}'
    w = pipeline.worlds('train', idx, job.sim, job.run.seed, qa=True)
    t0 = time.time()
    d = pipeline.collect_oracle(w, job.sim, mesh=job_mesh(job))
    ids = [tok.encode_instruction(t, job.model.max_instruction_len) for t in w.texts]
    ds.append_shard(sid, dict(frames=d['frames'], primitives=d['primitives'], length=d['lengths'],
                              instruction=w.texts, instr_ids=ids, qa=w.qa, round=0, split='train',
                              episode_id=[f'train:{i}' for i in idx], **leg_fields(w, d)))
    sr = float(np.mean(d['metrics']['success']))
    log(f'collected {sid}: {len(idx)} oracle episodes, expert SR {sr:.2f}, {time.time() - t0:.1f}s')


def leg_fields(w: pipeline.Worlds, roll: dict) -> dict:
  """A shard's fields for the progress pack: `leg` int8[N,T] (the route leg the expert is on
  at each step, -1 after the trajectory's end, T its longest) and `clauses` (per trajectory
  the instruction's clause of each leg, joined by newlines; '' for texts of other styles)."""
  valid = np.asarray(roll['valid'])
  t = int(valid.sum(1).max())
  leg = np.where(valid, np.asarray(roll['legs']), -1)[:, :t].astype(np.int8)
  clauses = [list(c) for c in (w.clauses or [[] for _ in w.texts])]
  if any('\n' in c for cs in clauses for c in cs):
    raise ValueError('an instruction clause holds a newline, the separator of the clauses field')
  return dict(leg=leg, clauses=['\n'.join(cs) for cs in clauses])


# ---- evaluation ------------------------------------------------------------------------

_AGENTS: dict = {}


def agent_for(cfg: NaVidConfig, tok, agent_cfg) -> agent_lib.Agent:
  """One Agent per (config, agent config, tokenizer encoding of what the agent uses), so its
  compiled rollouts are reused across evaluations and resumed runs in one process."""
  probe = [sequence.NAV_PROMPT, 'USER: ASSISTANT:'] + [
      actions.format_action(a, cfg.actions) for a in actions.all_actions(cfg.actions)]
  key = (cfg, agent_cfg, tok.kind, tok.vocab_size, tuple(tuple(tok.encode(t)) for t in probe))
  if key not in _AGENTS:
    _AGENTS[key] = agent_lib.Agent(cfg, tok, agent_cfg)
  return _AGENTS[key]


def job_agent(job: Job, tok) -> agent_lib.Agent:
  """The agent a job evaluates and collects DAgger data with: its model, its sim's step cap."""
  return agent_for(job.model, tok, agent_lib.AgentConfig(max_steps=job.sim.max_steps))


def evaluate(job: Job, tok, params, w: pipeline.Worlds, key, agent_cfg=None, mesh=None,
             w_train: pipeline.Worlds | None = None) -> dict:
  """SR/SPL/NE/OS/TL/nDTW at the sim's success radius of the agent driving the worlds
  (`pipeline.rollout_agent` with beta 0, metrics only, no frames copied to the host); with
  run.eval_agreement also `agree` / `agree_prior` / `agree_prev_prior` / `agree_stop` /
  `agree_false_stop` / `agree_kind` / `agree_turn_side` (`pipeline.expert_agreement` of a rollout on the same worlds with the expert driving,
  beta 1: the same compiled rollout), and given `w_train` (training episodes)
  `agree_train` / `agree_train_prior` / `agree_train_prev_prior` the same way on those."""
  ag = agent_for(job.model, tok, agent_cfg) if agent_cfg is not None else job_agent(job, tok)
  roll = pipeline.rollout_agent(ag, params, w, job.sim, key, beta=0.0, mesh=mesh, keep_frames=False)
  m = {k: float(np.mean(np.asarray(v, np.float64))) for k, v in roll['metrics'].items()}
  # SR's 95% Wilson interval: at a few % over 128 episodes it is ~8 points wide, and the
  # best of several such evaluations (the best checkpoint) tends to be the top of its noise.
  lo, hi = metrics_lib.success_interval(roll['metrics']['success'])
  res = dict(sr=m['success'], sr_lo=lo, sr_hi=hi, spl=m['spl'], ne=m['ne'], os=m['oracle_success'], tl=m['tl'],
             ndtw=m['ndtw'], episodes=len(w.texts), steps=float(np.mean(roll['steps'])),
             **action_shares(roll['model_actions'][roll['queried']], job.model.actions))
  if job.run.eval_agreement:
    roll = pipeline.rollout_agent(ag, params, w, job.sim, jax.random.fold_in(key, 1), beta=1.0,
                                  mesh=mesh, keep_frames=False)
    res.update(pipeline.expert_agreement(roll, job.model.actions))
    if w_train is not None:
      roll = pipeline.rollout_agent(ag, params, w_train, job.sim, jax.random.fold_in(key, 2), beta=1.0,
                                    mesh=mesh, keep_frames=False)
      res.update({k.replace('agree', 'agree_train'): v for k, v in pipeline.expert_agreement(roll, job.model.actions).items()})
  return res


def action_shares(chosen: np.ndarray, acfg) -> dict[str, float]:
  """Shares of stop / forward / turn among the agent's chosen action indices (the
  symptom of an agent that always stops or never does)."""
  chosen = np.asarray(chosen, np.int64)
  kinds = actions.kinds_of(chosen[chosen >= 0], acfg)
  n = max(len(kinds), 1)
  return dict(act_stop=float(np.sum(kinds == actions.STOP)) / n,
              act_forward=float(np.sum(kinds == actions.FORWARD)) / n,
              act_turn=float(np.sum((kinds == actions.LEFT) | (kinds == actions.RIGHT))) / n)


# ---- curves ------------------------------------------------------------------------------

TB_TRAIN = ('loss', 'answer_acc', 'lr', 'grad_norm', 'tok_per_s', 'host_ms', 'wait_ms', 'answer_loss', 'frame_loss',
            'frame_acc')
TB_EVAL = ('sr', 'sr_lo', 'sr_hi', 'spl', 'ne', 'os', 'tl', 'ndtw', 'steps', 'act_stop', 'act_forward', 'act_turn',
           'agree', 'agree_prior', 'agree_prev_prior', 'agree_stop', 'agree_false_stop', 'agree_train', 'agree_train_prior',
           'agree_train_prev_prior', 'agree_train_stop', 'agree_train_false_stop')


def tb_scalars(rec: dict) -> dict[str, float]:
  """TensorBoard tags of a log.jsonl record: train/<k> for a progress record, eval/<k> for
  an evaluation ({'step', 'eval': {...}})."""
  if 'eval' in rec:
    return {f'eval/{k}': float(rec['eval'][k]) for k in TB_EVAL if k in rec['eval']}
  return {f'train/{k}': float(rec[k]) for k in TB_TRAIN if k in rec}


# ---- the job ---------------------------------------------------------------------------

def run(job: Job, log=print, started: float | None = None) -> dict:
  """Stages 1-3; returns the final evaluation (or, stopped by run.time_limit_s counted from
  `started`, default now, the step it stopped at). Started again on the same run_dir, resumes."""
  if job.run.mesh:  # several hosts: before the first jax computation
    from navid_jax import sharding
    sharding.initialize_distributed()
  t_job = time.time() if started is None else started
  os.makedirs(job.run_dir, exist_ok=True)
  cfg, rc, tcfg = job.model, job.run, job.train
  log_path = os.path.join(job.run_dir, 'log.jsonl')
  tb = tblog.EventWriter(job.run_dir)  # TensorBoard: a new event file per run, beside log.jsonl
  def jlog(rec):
    with open(log_path, 'a') as f:
      f.write(json.dumps(rec) + '\n')
    tb.scalars(rec['step'], tb_scalars(rec))
  # 1. tokenizer from the train split's text (the episodes we will collect).
  w_train = pipeline.worlds('train', list(range(min(rc.train_episodes, 256))), job.sim, rc.seed, qa=True)
  tok = get_tokenizer(job, w_train)
  tp = sequence.Template.build(tok, cfg)
  # The evaluation agent, built now: a config it refuses (e.g. a step cap past llm.max_len)
  # fails here, not after the collection and the training.
  job_agent(job, tok)
  # 2. oracle data.
  ds = data.Dataset(os.path.join(job.run_dir, 'data'), cfg.actions)
  ds.cleanup()
  collect(job, ds, tok, log)
  log(f'dataset: {ds.num_trajectories} trajectories, {ds.num_samples} step samples')
  # 3. train.
  w_eval = pipeline.worlds(rc.eval_split, list(range(rc.eval_episodes)), job.sim, rc.seed)
  n_fit = min(rc.agree_train_episodes, rc.train_episodes) if rc.eval_agreement else 0
  w_fit = pipeline.worlds('train', list(range(n_fit)), job.sim, rc.seed) if n_fit else None
  mesh = job_mesh(job)  # -- several devices: sharded state, step and batches when set
  if mesh is not None:
    from navid_jax import sharding
    w_eval = pipeline.place_worlds(w_eval, mesh)
    w_fit = pipeline.place_worlds(w_fit, mesh) if w_fit is not None else None
    template = train_state.abstract_sharded_train_state(cfg, tcfg, mesh)
  else:
    template = train_state.abstract_train_state(cfg, tcfg)
  train_state.check_resume_layout(job.run_dir, tcfg)
  restored = train_state.restore_latest(job.run_dir, template)
  if restored is None:
    init = train_state.init_train_state if mesh is None else (
        lambda k, c, t: train_state.init_train_state_sharded(k, c, t, mesh))
    state, pos = init(jax.random.key(tcfg.seed), cfg, tcfg), None
    if rc.vision_warmup_steps:  # fresh run only: a resumed one has its trained ViT
      vp, wm = vision_warmup.warm_up(state.params['vision'], cfg.vision, ds, len(actions.all_actions(cfg.actions)),
                                     rc.warmup_config(tcfg.seed), cfg.compute_dtype, log)
      placed = jax.tree.map(lambda new, old: jax.device_put(new, old.sharding), vp, state.params['vision'])
      state = state._replace(params={**state.params, 'vision': placed})
      log('vision warm-up: ' + ' '.join(f'{k} {v:.3g}' if isinstance(v, float) else f'{k} {v}' for k, v in wm.items()))
      jlog(dict(step=0, vision_warmup=wm))
  else:
    state, extra = restored
    pos = extra.get('data_position')
    log(f'resumed from step {int(state.step)}')
  ckpt = train_state.open_checkpoints(job.run_dir, cfg, tcfg, tok)
  step_fn = train_state.jit_train_step(cfg, tcfg, mesh)
  if mesh is not None and min(tcfg.batch_size, ds.num_trajectories) % mesh.size:
    raise ValueError(f'batch of {min(tcfg.batch_size, ds.num_trajectories)} trajectories does not split '
                     f'over the {mesh.size} devices of mesh {job.run.mesh!r}; set train.batch_size')
  it = ds.batches(tcfg.seed, min(tcfg.batch_size, ds.num_trajectories), pos)
  f_pad = batches.frame_pad(job, ds)
  result, t0, step = {}, time.time(), int(state.step)
  step0, tokens = step, 0

  answers = batches.answer_table(tok, cfg.actions, rc.decision_weight)

  def next_batch(at: int):
    idx, p = next(it)
    b, n = batches.build_batch(job, tok, tp, ds, idx, at, f_pad, answers)
    # Straight from host to its devices (no detour through device 0 and back on a mesh).
    return (jax.device_put(b) if mesh is None else sharding.shard_batch(b, mesh)), n, p

  nxt = next_batch(step) if step < tcfg.total_steps else None
  host_s = wait_s = 0.0   # since the last progress record: building batches / waiting on the device
  since = step
  while step < tcfg.total_steps:
    batch, batch_tokens, pos = nxt
    state, m = step_fn(state, batch)
    # The next batch is built on the host while the device runs this step (dispatch is async).
    th = time.perf_counter()
    nxt = next_batch(step + 1) if step + 1 < tcfg.total_steps else None
    tw = time.perf_counter()
    train_state.raise_if_non_finite(m, step)
    host_s, wait_s = host_s + tw - th, wait_s + time.perf_counter() - tw
    step += 1
    tokens += batch_tokens
    if step % rc.log_every == 0 or step == 1:
      el = time.time() - t0
      eta = el / max(step - step0, 1) * (tcfg.total_steps - step)
      # host_ms near the step time and wait_ms near 0: the host's batch building bounds the run
      n_since = step - since
      rec = dict(step=step, loss=float(m['loss']), answer_acc=float(m['token_acc']), lr=float(m['lr']),
                 grad_norm=float(m['grad_norm']), tok_per_s=round(tokens / max(el, 1e-9)),
                 sec=round(el, 1), eta_s=round(eta), host_ms=round(1e3 * host_s / n_since, 2),
                 wait_ms=round(1e3 * wait_s / n_since, 2))
      host_s = wait_s = 0.0
      since = step
      rec.update({k: float(m[k]) for k in ('answer_loss', 'frame_loss', 'frame_acc') if k in m})
      log(f'[{step}/{tcfg.total_steps}] ' + ' '.join(
          f'{k} {v:.4g}' if isinstance(v, float) else f'{k} {v}' for k, v in rec.items() if k != 'step'))
      jlog(rec)
    if step % tcfg.eval_every == 0 or step == tcfg.total_steps:
      try:
        result = evaluate(job, tok, state.params, w_eval, jax.random.key(step), mesh=mesh, w_train=w_fit)
      except BaseException:  # killed or failed while evaluating: the trained steps are kept
        train_state.save(ckpt, state, {'data_position': pos}, force=True)
        ckpt.close()
        raise
      log(f'eval step {step} on {rc.eval_split}: ' + ' '.join(f'{k} {v:.3f}' for k, v in result.items()))
      jlog(dict(step=step, eval=result))
      train_state.save(ckpt, state, {'data_position': pos}, metrics=result)
    elif step % tcfg.save_every == 0:
      train_state.save(ckpt, state, {'data_position': pos})
    if over_time(rc, t_job, step, tcfg.total_steps):
      tb.close()
      plots.training_curves(log_path, os.path.join(job.run_dir, 'curves.png'))
      return stop_for_time(ckpt, state, pos, t_job, step, tcfg.total_steps, job.run_dir, log)
  ckpt.close()
  tb.close()
  plots.training_curves(log_path, os.path.join(job.run_dir, 'curves.png'))
  if not result:  # nothing left to train (already finished): evaluate what is there
    result = evaluate(job, tok, state.params, w_eval, jax.random.key(step), mesh=mesh, w_train=w_fit)
  return result
