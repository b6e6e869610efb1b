"""The optimiser of every model trained here: the learning-rate schedule (linear warm-up, then
cosine), global-norm clipping and AdamW with weight decay on the >= 2-D leaves, frozen subtrees
(`TrainConfig.train_vision`), and `TrainConfig.flat_optimizer`'s variant over two flat vectors
instead of leaf by leaf (the same updates in fewer, larger kernels).

`navid_jax.train_state` builds the state and the step from these.
"""
from __future__ import annotations

import typing
from typing import Any

import jax
import jax.numpy as jnp
import optax

if typing.TYPE_CHECKING:
  from navid_jax.train_state import TrainConfig


def lr_schedule(tcfg: TrainConfig, total_steps=None) -> optax.Schedule:
  """Linear warm-up 0 -> lr over warmup_steps, then cosine to lr * end_lr_frac at total_steps
  (constant after). warmup_steps >= total_steps: warm-up only, then lr. `total_steps`
  (default tcfg's) may be a traced scalar: the compiled train step takes it as an argument,
  so a longer run (a DAgger round, a resumed run with more steps) reuses the compile."""
  peak, end, warm = tcfg.lr, tcfg.lr * tcfg.end_lr_frac, tcfg.warmup_steps
  total = tcfg.total_steps if total_steps is None else total_steps

  def schedule(count):
    count = jnp.asarray(count, jnp.float32)
    decay = jnp.asarray(total, jnp.float32) - warm
    warm_lr = peak * jnp.minimum(count, warm) / max(warm, 1)
    frac = jnp.clip((count - warm) / jnp.maximum(decay, 1.0), 0.0, 1.0)
    cos_lr = end + (peak - end) * 0.5 * (1.0 + jnp.cos(jnp.pi * frac))
    return jnp.where(count < warm, warm_lr, jnp.where(decay > 0, cos_lr, peak))
  return schedule


def frozen_keys(tcfg: TrainConfig, params: dict) -> tuple[str, ...]:
  return () if tcfg.train_vision else tuple(k for k in ('vision',) if k in params)


def _flat_split(tree: Any) -> tuple[jax.Array, jax.Array]:
  """The leaves of `tree` as two flat vectors: those with ndim >= 2 (AdamW's decayed ones),
  then the rest, each in leaf order. Leaves must share one dtype."""
  leaves = jax.tree.leaves(tree)
  dts = sorted({jnp.dtype(x.dtype).name for x in leaves})
  if len(dts) > 1:
    raise ValueError(f'flat_optimizer needs leaves of one dtype, got {dts}')
  dt = jnp.dtype(dts[0]) if dts else jnp.float32
  cat = lambda xs: jnp.concatenate([x.reshape(-1) for x in xs]) if xs else jnp.zeros((0,), dt)
  return cat([x for x in leaves if x.ndim >= 2]), cat([x for x in leaves if x.ndim < 2])


def _flat_merge(like: Any, flat: tuple[jax.Array, jax.Array]) -> Any:
  """Inverse of `_flat_split`: the two vectors back into the structure and shapes of `like`."""
  leaves, treedef = jax.tree.flatten(like)
  at, out = [0, 0], []
  for x in leaves:
    g = 0 if x.ndim >= 2 else 1
    out.append(flat[g][at[g]:at[g] + x.size].reshape(x.shape))
    at[g] += x.size
  return jax.tree.unflatten(treedef, out)


def flat_groups(inner: optax.GradientTransformation) -> optax.GradientTransformation:
  """`inner` applied to the pair (decayed leaves, other leaves) of `_flat_split` instead of the
  tree: its mask, if any, is a pair of bools. Updates come back in the tree's layout."""
  def init(params):
    return inner.init(_flat_split(params))

  def update(updates, state, params=None):
    u, state = inner.update(_flat_split(updates), state, None if params is None else _flat_split(params))
    return _flat_merge(updates, u), state

  return optax.GradientTransformation(init, update)


def make_optimizer(tcfg: TrainConfig, params: dict, total_steps=None) -> optax.GradientTransformation:
  """Global-norm clipping then AdamW (decay on leaves with ndim >= 2 only); subtrees frozen
  by the config get zero updates and no optimiser state. Clipping sees trainable grads only.
  total_steps: the schedule's end (default tcfg's; may be traced, see `lr_schedule`).
  tcfg.flat_optimizer: the same, over two flat vectors (`flat_groups`)."""
  def chain(mask):
    return optax.chain(
        optax.clip_by_global_norm(tcfg.grad_clip) if tcfg.grad_clip > 0 else optax.identity(),
        optax.adamw(lr_schedule(tcfg, total_steps), b1=tcfg.b1, b2=tcfg.b2, weight_decay=tcfg.weight_decay,
                    mask=mask))
  if tcfg.flat_optimizer:
    inner = flat_groups(chain((True, False)))
  else:
    inner = chain(lambda p: jax.tree.map(lambda x: x.ndim >= 2, p))
  frozen = frozen_keys(tcfg, params)
  if not frozen:
    return inner
  labels = lambda p: {k: jax.tree.map(lambda _: 'frozen' if k in frozen else 'train', v)
                      for k, v in p.items()}
  return optax.multi_transform({'train': inner, 'frozen': optax.set_to_zero()}, labels)
