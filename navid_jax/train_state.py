"""Training state: the training config and presets, the jit-able train step (AdamW of
`navid_jax.optim`), and orbax
checkpoints of a run directory (resumable, kill-safe, best-by-SPL kept).

A `TrainState` is a pytree of arrays only (donate it): step int32[], params (fp32),
opt_state, rng uint32[2] (raw key data; per-step keys are `step_key(state)` =
fold_in(rng, step), so resuming never needs a mutated key).

On a device mesh (`navid_jax.sharding`): `init_train_state_sharded` (created sharded),
`jit_train_step(..., mesh)` (sharded in and out, donated), `abstract_sharded_train_state`
(the restore template: a checkpoint restores onto any mesh).

Run directory layout:
  run_dir/checkpoints/<step>/{state, extra, config, tokenizer, metrics}  (orbax items)
  run_dir/tokenizer.json      written by `open_checkpoints` when given a Tokenizer
state: the TrainState arrays; extra: the loop's JSON (data position, ...); config:
{'model', 'train'} as `config_to_dict`; tokenizer: the tokenizer's JSON file, verbatim.
Orbax writes each step into `<step>.orbax-checkpoint-tmp-*` and renames it only when
complete, so a save killed midway is never listed; the next manager opened on the
directory deletes the leftover. Kept: the newest `keep` steps plus the step with the
best `metrics[best_metric]` (SPL) among those saved with metrics.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import tempfile
import typing
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from navid_jax import model, optim, sharding
from navid_jax.config import NaVidConfig

CKPT_SUBDIR = 'checkpoints'


# ------------------------------------------------------------------------ config

@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """Optimiser and loop settings. Steps count optimiser updates."""
  lr: float = 3e-4               # peak learning rate
  warmup_steps: int = 200        # linear 0 -> lr
  total_steps: int = 5000        # cosine decay lr -> lr * end_lr_frac, ending here
  end_lr_frac: float = 0.1
  weight_decay: float = 0.05     # AdamW, on >= 2-D leaves only
  b1: float = 0.9
  b2: float = 0.95
  grad_clip: float = 1.0         # global norm; 0 = off
  batch_size: int = 16           # trajectories per step
  train_vision: bool = True      # False: params['vision'] frozen (NaVid's pretrained EVA-CLIP)
  eval_every: int = 500
  save_every: int = 500
  keep: int = 2                  # newest checkpoints kept (the best one is kept besides)
  seed: int = 0
  # The optimiser over two flat vectors (the decayed >= 2-D leaves, the rest) instead of leaf
  # by leaf: the same update (test), a few large kernels instead of several per leaf (~650
  # leaves in `base`). The optimiser state is laid out differently: a run keeps its choice.
  flat_optimizer: bool = False

  def __post_init__(self):
    checks = [('lr', self.lr > 0, '> 0'), ('warmup_steps', self.warmup_steps >= 0, '>= 0'),
              ('total_steps', self.total_steps >= 1, '>= 1'),
              ('warmup_steps', self.warmup_steps <= self.total_steps,
               f'<= total_steps {self.total_steps}'),
              ('end_lr_frac', 0 <= self.end_lr_frac <= 1, 'in [0, 1]'),
              ('weight_decay', self.weight_decay >= 0, '>= 0'), ('b1', 0 <= self.b1 < 1, 'in [0, 1)'),
              ('b2', 0 <= self.b2 < 1, 'in [0, 1)'), ('grad_clip', self.grad_clip >= 0, '>= 0'),
              ('batch_size', self.batch_size >= 1, '>= 1'), ('eval_every', self.eval_every >= 1, '>= 1'),
              ('save_every', self.save_every >= 1, '>= 1'), ('keep', self.keep >= 1, '>= 1')]
    for name, ok, want in checks:
      if not ok:
        raise ValueError(f'TrainConfig.{name}={getattr(self, name)!r} invalid; expected {want}')


TRAIN_PRESETS: dict[str, TrainConfig] = {
    # CPU, a minute or two: loss visibly falls within a few hundred steps.
    # lr 3e-3: at 1e-3 the tiny model is still at its length prior after 80 steps.
    'tiny': TrainConfig(lr=3e-3, warmup_steps=10, total_steps=150, end_lr_frac=0.1, weight_decay=0.0,
                        b2=0.99, batch_size=4, eval_every=75, save_every=75, keep=2),
    # One H100: 0.15 s a step with 8 branches a row, 0.167 s with 24 (the run preset's,
    # 2026-12-14). Batch 16 needed 61 GB for the step (the ViT and
    # Q-Former run over every row's frames, padded to the dataset's longest trajectory): over
    # the 75% of an 80 GB card that XLA takes by default; it ran on a 141 GB H200.
    'small': TrainConfig(lr=1e-3, warmup_steps=100, total_steps=2000, batch_size=8,
                         eval_every=1000, save_every=500),
    'base': TrainConfig(lr=2e-4, warmup_steps=500, total_steps=20000, batch_size=32,
                        eval_every=2000, save_every=1000),
    # LLaMA-VID / NaVid fine-tuning recipe: lr 2e-5, 3% warm-up, no decay, frozen EVA-CLIP.
    'navid_7b': TrainConfig(lr=2e-5, warmup_steps=300, total_steps=10000, end_lr_frac=0.0,
                            weight_decay=0.0, b2=0.999, batch_size=32, train_vision=False,
                            eval_every=1000, save_every=500),
}


def get_train_config(name: str = 'tiny', **overrides) -> TrainConfig:
  """Train preset by name (the model preset's name), fields replaced by `overrides`."""
  if name not in TRAIN_PRESETS:
    raise ValueError(f'unknown train preset {name!r}; expected one of {sorted(TRAIN_PRESETS)}')
  return dataclasses.replace(TRAIN_PRESETS[name], **overrides)


def config_to_dict(cfg: Any) -> dict:
  """Nested frozen dataclass -> JSON-able dict (tuples become lists)."""
  if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
    raise TypeError(f'config_to_dict expects a dataclass instance, got {type(cfg).__name__}')
  return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_from_dict(cls: type, d: dict, _path: str = '') -> Any:
  """Inverse of `config_to_dict`. Unknown fields raise (naming them and the known ones);
  missing fields take their defaults, so configs saved before a field existed still load."""
  where = _path or cls.__name__
  if not isinstance(d, dict):
    raise TypeError(f'{where}: expected a dict for {cls.__name__}, got {type(d).__name__} {d!r:.80}')
  fields = {f.name: f for f in dataclasses.fields(cls)}
  unknown = sorted(set(d) - set(fields))
  if unknown:
    raise ValueError(f'{where}: unknown field(s) {unknown} for {cls.__name__}; '
                     f'expected some of {sorted(fields)}')
  hints = typing.get_type_hints(cls)
  kw = {}
  for name, raw in d.items():
    tp, here = hints[name], f'{where}.{name}'
    if dataclasses.is_dataclass(tp):
      kw[name] = config_from_dict(tp, raw, here)
    elif tp is bool:
      if not isinstance(raw, bool):
        raise TypeError(f'{here}: expected bool, got {raw!r}')
      kw[name] = raw
    elif tp is int:
      if isinstance(raw, bool) or not isinstance(raw, (int, float)) or raw != int(raw):
        raise TypeError(f'{here}: expected int, got {raw!r}')
      kw[name] = int(raw)
    elif tp is float:
      if isinstance(raw, bool) or not isinstance(raw, (int, float)):
        raise TypeError(f'{here}: expected float, got {raw!r}')
      kw[name] = float(raw)
    elif tp is str:
      if not isinstance(raw, str):
        raise TypeError(f'{here}: expected str, got {raw!r}')
      kw[name] = raw
    else:  # tuples and other containers: JSON lists back to tuples
      kw[name] = tuple(raw) if isinstance(raw, list) else raw
  return cls(**kw)


# --------------------------------------------------------------------- state, step

class TrainState(NamedTuple):
  """step int32[]; params (fp32 tree); opt_state (optax tree); rng uint32[2] key data."""
  step: jax.Array
  params: dict
  opt_state: Any
  rng: jax.Array


def init_train_state(key: jax.Array, model_cfg: NaVidConfig, tcfg: TrainConfig) -> TrainState:
  """Fresh state at step 0: random params from `key`, the rng from a split of it.
  Jitted: one compile instead of hundreds of eager initialiser ops."""
  return _init_train_state(key, model_cfg, tcfg)


@functools.partial(jax.jit, static_argnums=(1, 2))
def _init_train_state(key: jax.Array, model_cfg: NaVidConfig, tcfg: TrainConfig) -> TrainState:
  kp, kr = jax.random.split(key)
  params = model.init_params(kp, model_cfg)
  opt_state = optim.make_optimizer(tcfg, params).init(params)
  return TrainState(jnp.zeros((), jnp.int32), params, opt_state, jax.random.key_data(kr))


def abstract_train_state(model_cfg: NaVidConfig, tcfg: TrainConfig) -> TrainState:
  """ShapeDtypeStructs of `init_train_state` (no sharding: restores as numpy)."""
  return jax.eval_shape(lambda k: _init_train_state(k, model_cfg, tcfg), jax.random.key(0))


def step_key(state: TrainState) -> jax.Array:
  """The PRNG key of this step: fold_in(rng, step)."""
  return jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)


def train_step(state: TrainState, batch: model.Batch, model_cfg: NaVidConfig,
               tcfg: TrainConfig, grad_shardings: Any = None, total_steps=None) -> tuple[TrainState, dict]:
  """One AdamW update on `batch`. Jit with static_argnums=(2, 3), donate_argnums=(0,).
  `grad_shardings` (the params' shardings, on a mesh): gradients are reduce-scattered to
  them instead of all-reduced whole.

  metrics: loss, token_acc, branches (from model.loss_fn), grad_norm (trainable leaves,
  before clipping), lr (of this update), finite (bool). A non-finite loss or gradient
  leaves the state unchanged (step not advanced); the loop must raise on finite=False.
  total_steps: the schedule's end (default tcfg's; traced in `jit_train_step`)."""
  (loss, metrics), grads = jax.value_and_grad(model.loss_fn, has_aux=True)(
      state.params, model_cfg, batch)
  if grad_shardings is not None:
    grads = jax.lax.with_sharding_constraint(grads, grad_shardings)
  return apply_gradients(state, loss, grads, metrics, tcfg, optim.frozen_keys(tcfg, state.params), total_steps)


def apply_gradients(state: TrainState, loss: jax.Array, grads: Any, metrics: dict, tcfg: TrainConfig,
                    frozen: tuple[str, ...] = (), total_steps=None) -> tuple[TrainState, dict]:
  """The AdamW update of `optim.make_optimizer` (shared by every model trained here): the state
  advanced one step, or unchanged if the loss or the gradient norm (over leaves not in
  `frozen`) is non-finite; metrics + grad_norm, lr, finite."""
  grad_norm = optax.tree.norm({k: v for k, v in grads.items() if k not in frozen})
  finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
  updates, opt_state = optim.make_optimizer(tcfg, state.params, total_steps).update(grads, state.opt_state, state.params)
  new = TrainState(state.step + 1, optax.apply_updates(state.params, updates), opt_state, state.rng)
  # cond, not a where per leaf: the same result, a fraction of the XLA compile time.
  new = jax.lax.cond(finite, lambda: new, lambda: state)
  return new, dict(metrics, grad_norm=grad_norm, lr=optim.lr_schedule(tcfg, total_steps)(state.step), finite=finite)


def jit_train_step(model_cfg: NaVidConfig, tcfg: TrainConfig, mesh: jax.sharding.Mesh | None = None,
                   rules: sharding.ShardingRules = sharding.ShardingRules()):
  """`train_step` jitted for these configs, donating the state: f(state, batch).
  With `mesh`: state in and out sharded by `rules` (`state_shardings`), the batch split
  over every device (`sharding.shard_batch`), metrics replicated."""
  total = jnp.int32(tcfg.total_steps)
  key_cfg = step_config(tcfg)
  if mesh is None:
    f = jax.jit(train_step, static_argnums=(2, 3), donate_argnums=(0,))
    return lambda state, batch: f(state, batch, model_cfg, key_cfg, None, total)
  step = _sharded_step(model_cfg, key_cfg, mesh, rules)
  return lambda state, batch: step(state, batch, total)


def step_config(tcfg: TrainConfig) -> TrainConfig:
  """tcfg with the fields the compiled step does not read set to fixed values (total_steps
  is its traced argument; eval/save cadence, keep and seed belong to the loop), so runs
  that differ only in them share one compile."""
  return dataclasses.replace(tcfg, total_steps=max(tcfg.warmup_steps, 1), eval_every=1, save_every=1,
                             keep=1, seed=0)


@functools.lru_cache(maxsize=None)
def _sharded_step(model_cfg: NaVidConfig, tcfg: TrainConfig, mesh: jax.sharding.Mesh,
                  rules: sharding.ShardingRules):
  st = state_shardings(model_cfg, tcfg, mesh, rules)
  return jax.jit(lambda state, batch, total: train_step(state, batch, model_cfg, tcfg, st.params, total),
                 in_shardings=(st, sharding.batch_sharding(mesh), sharding.replicated(mesh)),
                 out_shardings=(st, sharding.replicated(mesh)), donate_argnums=(0,))


# ------------------------------------------------------------- sharded state (a mesh)

def _check_shardable(tcfg: TrainConfig) -> None:
  """Every sharded state goes through here: the flat optimiser's state has no sharding rule."""
  if tcfg.flat_optimizer:
    raise ValueError('TrainConfig.flat_optimizer=True runs on one device only (its flat state has '
                     'no sharding rule); set it False to train on a mesh')


def state_shardings(model_cfg: NaVidConfig, tcfg: TrainConfig, mesh: jax.sharding.Mesh,
                    rules: sharding.ShardingRules = sharding.ShardingRules()) -> TrainState:
  """NamedShardings of every TrainState leaf by the parameter rules (optimiser moments
  follow their parameter's name, so they shard alike)."""
  _check_shardable(tcfg)
  return sharding.tree_shardings(abstract_train_state(model_cfg, tcfg), mesh, rules)


def init_train_state_sharded(key: jax.Array, model_cfg: NaVidConfig, tcfg: TrainConfig,
                             mesh: jax.sharding.Mesh,
                             rules: sharding.ShardingRules = sharding.ShardingRules()) -> TrainState:
  """`init_train_state` created directly sharded on `mesh` (jit with out_shardings from
  eval_shape): no device ever holds the whole state. Same values as the unsharded init."""
  _check_shardable(tcfg)
  return sharding.sharded_init(lambda k: _init_train_state(k, model_cfg, tcfg), mesh, key, rules=rules)


def abstract_sharded_train_state(model_cfg: NaVidConfig, tcfg: TrainConfig, mesh: jax.sharding.Mesh,
                                 rules: sharding.ShardingRules = sharding.ShardingRules()) -> TrainState:
  """ShapeDtypeStructs with the rules' shardings on `mesh`: the template that `restore`
  fills sharded, onto any mesh (whatever mesh the checkpoint was saved from)."""
  _check_shardable(tcfg)
  return sharding.abstract_with_shardings(abstract_train_state(model_cfg, tcfg), mesh, rules)


# ------------------------------------------------------------------ checkpoints

@dataclasses.dataclass
class Checkpoints:
  """An open run directory: the orbax manager and the run's JSON items saved with every step."""
  manager: ocp.CheckpointManager
  run_dir: str
  config_json: dict          # {'model': ..., 'train': ...}
  tokenizer_json: dict | None
  best_metric: str

  def close(self) -> None:
    self.manager.close()


def _ckpt_dir(run_dir: str | os.PathLike) -> str:
  return os.path.join(os.path.abspath(os.fspath(run_dir)), CKPT_SUBDIR)


def open_checkpoints(run_dir: str | os.PathLike, model_cfg: NaVidConfig, tcfg: TrainConfig,
                     tokenizer: Any = None, best_metric: str = 'spl') -> Checkpoints:
  """Open (creating) run_dir for saving. `tokenizer`: a Tokenizer, the path of its JSON
  file, or None. Leftover temporaries of killed saves are deleted here."""
  if tokenizer is None:
    tok_json = None
  else:
    path = tokenizer if isinstance(tokenizer, (str, os.PathLike)) else None
    if path is None:  # a Tokenizer: its own atomic JSON writer, read back
      path = os.path.join(os.path.abspath(os.fspath(run_dir)), 'tokenizer.json')
      os.makedirs(os.path.dirname(path), exist_ok=True)
      tokenizer.save(path)
    with open(path, encoding='utf-8') as f:
      tok_json = json.load(f)
  pp = ocp.checkpoint_managers
  policy = pp.AnyPreservationPolicy([
      pp.LatestN(tcfg.keep),
      pp.BestN(get_metric_fn=lambda m: float(m.get(best_metric, -math.inf)), n=1,
               keep_checkpoints_without_metrics=False)])
  # best_fn makes orbax write the metrics item (read back by the policy after a restart).
  options = ocp.CheckpointManagerOptions(
      enable_async_checkpointing=False, preservation_policy=policy, create=True,
      best_fn=lambda m: float(m.get(best_metric, -math.inf)), best_mode='max',
      cleanup_tmp_directories=True)
  mgr = ocp.CheckpointManager(_ckpt_dir(run_dir), options=options)
  cfg_json = {'model': config_to_dict(model_cfg), 'train': config_to_dict(tcfg)}
  return Checkpoints(mgr, os.fspath(run_dir), cfg_json, tok_json, best_metric)


def save(ckpt: Checkpoints, state: TrainState, extra: dict, metrics: dict | None = None,
         force: bool = False) -> bool:
  """Save `state` at its step with `extra` (JSON: data position, ...) and, from an
  evaluation, `metrics` (must hold ckpt.best_metric to compete for best). Blocks until
  the step is committed. Returns False (nothing written) if the step was saved already."""
  step = int(jax.device_get(state.step))
  try:
    extra = json.loads(json.dumps(extra))
  except TypeError as e:
    raise TypeError(f'checkpoint extra must be JSON-serialisable (ints, dicts, ...): {e}') from None
  if metrics is not None:
    metrics = {k: float(v) for k, v in metrics.items()}
    if not math.isfinite(metrics.get(ckpt.best_metric, 0.0)):
      raise ValueError(f'metric {ckpt.best_metric}={metrics[ckpt.best_metric]} is not finite')
  if step in ckpt.manager.all_steps():
    return False
  items = dict(state=ocp.args.PyTreeSave(state._asdict()), extra=ocp.args.JsonSave(extra),
               config=ocp.args.JsonSave(ckpt.config_json))
  if ckpt.tokenizer_json is not None:
    items['tokenizer'] = ocp.args.JsonSave(ckpt.tokenizer_json)
  ok = ckpt.manager.save(step, args=ocp.args.Composite(**items), metrics=metrics or {}, force=force)
  ckpt.manager.wait_until_finished()
  return bool(ok)


def _reader(run_dir: str | os.PathLike) -> ocp.CheckpointManager | None:
  d = _ckpt_dir(run_dir)
  if not os.path.isdir(d):
    return None
  opts = ocp.CheckpointManagerOptions(read_only=True, save_interval_steps=0, create=False,
                                      enable_async_checkpointing=False)
  return ocp.CheckpointManager(d, options=opts)


def _restore_args(leaf: Any) -> ocp.RestoreArgs:
  """jax.Array or ShapeDtypeStruct with a sharding -> that sharding; else plain numpy."""
  sharding = getattr(leaf, 'sharding', None)
  if sharding is not None:
    return ocp.ArrayRestoreArgs(sharding=sharding, global_shape=leaf.shape, dtype=leaf.dtype)
  return ocp.RestoreArgs(restore_type=np.ndarray, dtype=np.dtype(leaf.dtype))


def all_steps(run_dir: str | os.PathLike) -> list[int]:
  """Committed steps of a run directory, ascending (empty if none)."""
  mgr = _reader(run_dir)
  return [] if mgr is None else sorted(mgr.all_steps())


def best_step(run_dir: str | os.PathLike, best_metric: str = 'spl') -> int | None:
  """Committed step with the highest metrics[best_metric] (None if none has metrics)."""
  mgr = _reader(run_dir)
  best = None
  for s in ([] if mgr is None else mgr.all_steps()):
    m = mgr.metrics(s)
    if m and best_metric in m and (best is None or m[best_metric] > best[0]):
      best = (m[best_metric], s)
  return None if best is None else best[1]


def restore(run_dir: str | os.PathLike, step: int, template: TrainState) -> tuple[TrainState, dict]:
  """State and extra of a committed step. `template`: a TrainState of jax.Arrays or
  ShapeDtypeStructs; leaves with a sharding restore as jax.Arrays with it (any device
  count), leaves without (e.g. `abstract_train_state`) as numpy arrays."""
  return _restore(_reader(run_dir), run_dir, step, template)


def _restore(mgr, run_dir, step: int, template: TrainState) -> tuple[TrainState, dict]:
  if mgr is None or step not in mgr.all_steps():
    raise FileNotFoundError(f'no committed checkpoint at step {step} in {_ckpt_dir(run_dir)!r}; '
                            f'have {all_steps(run_dir)}')
  item = template._asdict()
  args = ocp.args.PyTreeRestore(item=item, restore_args=jax.tree.map(_restore_args, item))
  try:
    out = mgr.restore(step, args=ocp.args.Composite(state=args, extra=ocp.args.JsonRestore()))
  except (ValueError, KeyError, TypeError) as e:
    raise ValueError(f'checkpoint step {step} of {run_dir!s} does not fit the template state '
                     f'(saved with other configs? see load_run_config): {str(e)[:500]}') from e
  return TrainState(**out['state']), dict(out['extra'])


def restore_latest(run_dir: str | os.PathLike, template: TrainState) -> tuple[TrainState, dict] | None:
  """(state, extra) of the newest committed step, or None for a fresh run directory."""
  mgr = _reader(run_dir)
  step = None if mgr is None else mgr.latest_step()
  return None if step is None else _restore(mgr, run_dir, step, template)


def restore_best(run_dir: str | os.PathLike, template: TrainState,
                 best_metric: str = 'spl') -> tuple[TrainState, dict] | None:
  """(state, extra) of `best_step`, or None."""
  s = best_step(run_dir, best_metric)
  return None if s is None else restore(run_dir, s, template)


def _json_item(run_dir: str | os.PathLike, name: str, step: int | None) -> dict:
  mgr = _reader(run_dir)
  steps = [] if mgr is None else sorted(mgr.all_steps())
  if not steps:
    raise FileNotFoundError(f'no committed checkpoint in {_ckpt_dir(run_dir)!r}')
  step = steps[-1] if step is None else step
  if step not in steps or not os.path.isdir(os.path.join(_ckpt_dir(run_dir), str(step), name)):
    raise FileNotFoundError(f'no {name!r} saved with step {step} in {_ckpt_dir(run_dir)!r} '
                            f'(committed steps {steps})')
  return mgr.restore(step, args=ocp.args.Composite(**{name: ocp.args.JsonRestore()}))[name]


def raise_if_non_finite(metrics: dict, step: int) -> None:
  """The loop's fail-fast check on `train_step` metrics (syncs with the device)."""
  if not bool(metrics['finite']):
    over = int(metrics.get('targets_over', 0))
    why = (f' (a packed row had {over} target tokens past model.loss_targets: raise it)' if over > 0 else '')
    raise FloatingPointError(f'non-finite loss {float(metrics["loss"])} or grad norm '
                             f'{float(metrics["grad_norm"])} at step {step}{why}; the state was not updated')


# TrainConfig fields that set the optimiser state's layout: a run resumes only with the ones
# its checkpoints were saved with.
STATE_LAYOUT_FIELDS = ('flat_optimizer', 'train_vision')


def check_resume_layout(run_dir: str | os.PathLike, tcfg: TrainConfig) -> None:
  """Raise ValueError naming the fields where `tcfg` differs from the train config of the
  newest checkpoint in `run_dir` in a field of STATE_LAYOUT_FIELDS; nothing for a fresh run."""
  mgr = _reader(run_dir)
  if mgr is None or mgr.latest_step() is None:
    return
  saved = config_from_dict(TrainConfig, _json_item(run_dir, 'config', None)['train'])
  diff = [f for f in STATE_LAYOUT_FIELDS if getattr(saved, f) != getattr(tcfg, f)]
  if diff:
    was = ', '.join(f'train.{f}={getattr(saved, f)}' for f in diff)
    now = ', '.join(f'train.{f}={getattr(tcfg, f)}' for f in diff)
    raise ValueError(f'{os.fspath(run_dir)!s}: its checkpoints were saved with {was}, this run asks for '
                     f'{now}; these set the optimiser state\'s layout: resume with the saved values '
                     f'or train in a new run directory')


def load_run_config(run_dir: str | os.PathLike, step: int | None = None
                    ) -> tuple[NaVidConfig, TrainConfig]:
  """(model config, train config) saved with `step` (default: newest)."""
  d = _json_item(run_dir, 'config', step)
  return (config_from_dict(NaVidConfig, d['model']), config_from_dict(TrainConfig, d['train']))


def load_tokenizer(run_dir: str | os.PathLike, step: int | None = None):
  """The Tokenizer saved with `step` (default: newest)."""
  from navid_jax.tokenizer import Tokenizer  # tokenizers / sentencepiece only when needed
  blob = _json_item(run_dir, 'tokenizer', step)
  with tempfile.TemporaryDirectory() as tmp:
    path = os.path.join(tmp, 'tokenizer.json')
    with open(path, 'w', encoding='utf-8') as f:
      json.dump(blob, f)
    return Tokenizer.load(path)
