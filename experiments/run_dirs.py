"""Loading a run directory for evaluation: the checkpoint a name picks (`resolve_step`), the
sim config that renders the model's frames (`sim_config_for`), and the policies of a NaVid
run (`load_agent`) and of a seq2seq-rgb run (`load_seq2seq`). Missing pieces raise
FileNotFoundError, unreadable or mismatched ones ValueError, each naming the path and what
was expected."""
from __future__ import annotations

import dataclasses
import json
import os

import jax
import numpy as np

from experiments import training
from experiments.evaluation import Policy, seq2seq_policy
from navid_jax import agent as agent_lib
from navid_jax import seq2seq as s2s_lib
from navid_jax import train_state
from navid_jax.config import NaVidConfig
from sim import config as sim_config
from sim.config import SimConfig


def sim_config_for(model_cfg: NaVidConfig | None, preset: str | None, max_steps: int | None) -> SimConfig:
  """The sim config to evaluate in: `preset` (training.SIM_PRESET key) or, if None, the sim
  preset whose image size is the model's ('tiny' without a model, for baselines);
  max_steps overrides the step cap."""
  size = None if model_cfg is None else (
      model_cfg.image_size if isinstance(model_cfg, s2s_lib.Seq2SeqConfig) else model_cfg.vision.image_size)
  if preset is None and size is None:
    preset = 'tiny'
  if preset is None:
    names = [n for n, c in sim_config.PRESETS.items() if c.image_size == size]
    if not names:
      raise ValueError(f'no sim preset renders {size} px frames (the model image size); '
                       f'sim presets: { {n: c.image_size for n, c in sim_config.PRESETS.items()} }')
    scfg = sim_config.PRESETS[names[0]]
  else:
    if preset not in training.SIM_PRESET:
      raise ValueError(f'unknown preset {preset!r}; expected one of {sorted(training.SIM_PRESET)}')
    scfg = sim_config.get_sim_config(training.SIM_PRESET[preset])
  if max_steps is not None:
    if max_steps < 1:
      raise ValueError(f'max_steps must be >= 1, got {max_steps}')
    scfg = dataclasses.replace(scfg, max_steps=int(max_steps))
  if size is not None and scfg.image_size != size:
    raise ValueError(f'sim renders {scfg.image_size} px frames but the model expects {size} px '
                     f'(its image size); pick the --preset the model was trained with')
  return scfg


def resolve_step(run_dir: str, checkpoint: str | int, writer: str = 'python -m experiments.train') -> int:
  """'best' | 'latest' | a step number -> a committed step of run_dir (clear errors)."""
  path = os.path.abspath(os.fspath(run_dir))
  ckpts = os.path.join(path, train_state.CKPT_SUBDIR)
  want = f'{ckpts}/<step>/ written by {writer}'
  if not os.path.isdir(path):
    raise FileNotFoundError(f'run directory {path!r} does not exist; expected a training run '
                            f'directory holding {want}')
  try:
    steps = train_state.all_steps(path)
  except Exception as e:  # orbax on a garbled directory
    raise ValueError(f'checkpoints in {ckpts!r} are unreadable ({type(e).__name__}: {str(e)[:300]}); '
                     f'expected {want}') from e
  if not steps:
    raise FileNotFoundError(f'no committed checkpoint in {ckpts!r}; expected {want}')
  if checkpoint == 'latest':
    return steps[-1]
  if checkpoint == 'best':
    s = train_state.best_step(path)
    if s is None:
      raise FileNotFoundError(f'no checkpoint in {ckpts!r} was saved with evaluation metrics, so '
                              f'there is no best one (steps {steps}); use --checkpoint latest or a step')
    return s
  try:
    s = int(checkpoint)
  except (TypeError, ValueError):
    raise ValueError(f"checkpoint {checkpoint!r} invalid; expected 'best', 'latest' or a step "
                     f'number among {steps}') from None
  if s not in steps:
    raise FileNotFoundError(f'no committed checkpoint at step {s} in {ckpts!r}; have steps {steps}')
  return s


def _read(read, what: str, expected: str):
  """read(); a missing file stays FileNotFoundError, anything else unreadable becomes a
  ValueError naming `what` and `expected`."""
  try:
    return read()
  except FileNotFoundError:
    raise
  except Exception as e:
    raise ValueError(f'{what} unreadable ({type(e).__name__}: {str(e)[:300]}); expected {expected}') from e


def _restore_params(path: str, step: int, template, where: str):
  """Params of a committed step (ValueError naming `where` if unreadable or non-finite)."""
  try:
    state, _ = train_state.restore(path, step, template)
  except Exception as e:
    raise ValueError(f'{where}: state could not be restored ({type(e).__name__}: {str(e)[:300]}); '
                     f'expected an orbax TrainState of its saved config') from e
  bad = [jax.tree_util.keystr(p) for p, x in jax.tree_util.tree_leaves_with_path(state.params)
         if not np.all(np.isfinite(x))]
  if bad:
    raise ValueError(f'{where}: non-finite parameters in {bad[:4]}; expected finite weights')
  return jax.device_put(state.params)


def load_agent(run_dir: str, checkpoint: str | int = 'best', preset: str | None = None,
               max_steps: int | None = None, decode: str = 'candidates',
               stop_bias: float = 0.0, temperature: float = 0.0) -> tuple[Policy, SimConfig]:
  """(agent Policy, sim config) from a run directory: the checkpoint's params, its saved
  model config and tokenizer (`stop_bias`, `temperature`: `agent.AgentConfig`'s). Missing pieces
  raise FileNotFoundError, unreadable or mismatched ones ValueError, each naming the path
  and what was expected."""
  path = os.path.abspath(os.fspath(run_dir))
  if os.path.exists(os.path.join(path, s2s_lib.RUN_FILE)):
    raise ValueError(f'{path!r} is a seq2seq-rgb run directory ({s2s_lib.RUN_FILE}); evaluate it with '
                     f'--baseline seq2seq-rgb --run-dir {path} (load_seq2seq)')
  step = resolve_step(path, checkpoint)
  where = f'checkpoint step {step} in {os.path.join(path, train_state.CKPT_SUBDIR)!r}'
  mcfg, tcfg, tok = _read(
      lambda: (*train_state.load_run_config(path, step), train_state.load_tokenizer(path, step)),
      f'{where}: saved config or tokenizer', 'the JSON items written by train_state.save')
  scfg = sim_config_for(mcfg, preset, max_steps)
  acfg = agent_lib.AgentConfig(decode=decode, max_steps=scfg.max_steps, stop_bias=stop_bias,
                               temperature=temperature)  # refused before restoring
  params = _restore_params(path, step, train_state.abstract_train_state(mcfg, tcfg), where)
  ag = training.agent_for(mcfg, tok, acfg)  # shared with training's own: one compile per config
  src = dict(run_dir=path, step=step, checkpoint=str(checkpoint), decode=decode)
  src.update({k: v for k, v in (('stop_bias', stop_bias), ('temperature', temperature)) if v})
  return Policy(f'navid@{step}', 'agent', ag, params, source=src), scfg


def load_seq2seq(run_dir: str, checkpoint: str | int = 'best', preset: str | None = None,
                 max_steps: int | None = None) -> tuple[Policy, SimConfig]:
  """(seq2seq-rgb Policy, sim config) from a `python -m experiments.train_seq2seq` run
  directory: its seq2seq.json configs, the checkpoint's params and tokenizer. Errors as
  `load_agent`."""
  path = os.path.abspath(os.fspath(run_dir))
  writer = 'python -m experiments.train_seq2seq'
  marker = os.path.join(path, s2s_lib.RUN_FILE)
  if os.path.isdir(path) and not os.path.exists(marker):
    raise FileNotFoundError(f'{marker!r} does not exist: {path!r} is not a seq2seq-rgb run directory; '
                            f'expected one written by {writer} --run-dir DIR')
  step = resolve_step(path, checkpoint, writer)
  where = f'checkpoint step {step} in {os.path.join(path, train_state.CKPT_SUBDIR)!r}'
  def read():
    with open(marker, encoding='utf-8') as f:
      blob = json.load(f)
    return (train_state.config_from_dict(s2s_lib.Seq2SeqConfig, blob['model']),
            train_state.config_from_dict(train_state.TrainConfig, blob['train']),
            train_state.load_tokenizer(path, step))
  cfg, tcfg, tok = _read(read, f'{marker!r} or the tokenizer of {where}', f'the JSON written by {writer}')
  scfg = sim_config_for(cfg, preset, max_steps)
  params = _restore_params(path, step, s2s_lib.abstract_train_state(cfg, tcfg), where)
  return seq2seq_policy(cfg, tok, params, dict(run_dir=path, step=step, checkpoint=str(checkpoint))), scfg
