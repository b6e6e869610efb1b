"""Vision warm-up: the ViT first learns to predict the expert's next action from frames.

NaVid starts from a pretrained EVA-CLIP; here the ViT starts from random weights, and a
VLM trained from scratch on the action answers sits at the answer prior (the same answer
for every frame) for a long time: the LLM will not attend to frame tokens that carry no
useful features yet, and the features get no gradient through an LLM that does not
attend to them. This stage breaks that loop before the VLM training starts. It trains
`params['vision']` with a throw-away linear head on the mean-pooled patch features of the
frames t-K+1 .. t (clamped at 0) to predict the language action (the index into
`actions.all_actions`) stored for query step t, on the dataset the VLM then trains on, with
the VLM's own compute dtype. A tenth of the trajectories is held out to report how well
frames alone predict the action (`val_acc` against `val_prior`, the majority label's share),
the same diagnostic as a standalone CNN.

Pure pieces: `init_head`, `features`, `loss_fn`; `QuerySamples` indexes a `data.Dataset`;
`warm_up` runs the stage (AdamW, warm-up + cosine, `lax`-free Python loop of jitted steps).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from navid_jax import pooling, vision
from navid_jax.config import VisionConfig

Params = Any


@dataclasses.dataclass(frozen=True)
class WarmupConfig:
  steps: int = 0           # 0: no warm-up
  batch: int = 64          # query samples per step
  lr: float = 1e-3
  context: int = 3         # frames t-K+1 .. t per sample
  grid: int = 4            # each frame's features pooled to grid x grid (at most the patch grid)
  seed: int = 0

  def __post_init__(self):
    for name, lo in (('steps', 0), ('batch', 1), ('context', 1), ('grid', 1)):
      if getattr(self, name) < lo:
        raise ValueError(f'vision warm-up {name}={getattr(self, name)} must be >= {lo}')
    if not self.lr > 0:
      raise ValueError(f'vision warm-up lr={self.lr} must be > 0')


def init_head(key: jax.Array, features: int, num_actions: int) -> Params:
  """Linear head over the K frames' pooled features (fp32)."""
  w = jax.random.normal(key, (features, num_actions), jnp.float32) / np.sqrt(features)
  return {'w': w, 'b': jnp.zeros((num_actions,), jnp.float32)}


def features(vparams: Params, vcfg: VisionConfig, frames_BKHW3: jax.Array, grid: int,
             dtype=jnp.float32) -> jax.Array:
  """Frames uint8 [B,K,H,W,3] -> [B, K*grid^2*D]: each frame's patch features (the tower's
  final norm applied) average-pooled to a grid x grid layout (left from right matters for
  a turn), the K frames side by side."""
  b, k = frames_BKHW3.shape[:2]
  x = vision.encode(vparams, vcfg, frames_BKHW3.reshape((b * k,) + frames_BKHW3.shape[2:]), dtype)
  return pooling.grid_pool(x.astype(jnp.float32), vcfg.grid, grid).reshape(b, -1)


def loss_fn(p: dict, vcfg: VisionConfig, frames_BKHW3: jax.Array, labels_B: jax.Array, grid: int,
            dtype=jnp.float32) -> tuple[jax.Array, jax.Array]:
  """(mean cross-entropy, accuracy) of the head on p = {'vision', 'head'}."""
  f = features(p['vision'], vcfg, frames_BKHW3, grid, dtype)
  logits = f @ p['head']['w'] + p['head']['b']
  ce = optax.softmax_cross_entropy_with_integer_labels(logits, labels_B)
  return ce.mean(), (jnp.argmax(logits, -1) == labels_B).mean()


class QuerySamples:
  """Every labelled query step of a dataset's trajectories, frames held in memory:
  `batch(rows)` -> (frames uint8 [B,K,H,W,3] of steps t-K+1..t, labels int32 [B])."""

  def __init__(self, ds, indices, context: int):
    self.context = context
    self.frames, traj, step, label = [], [], [], []
    for j, i in enumerate(indices):
      t = ds.trajectory(int(i))
      n = int(t['length'])
      self.frames.append(np.asarray(t['frames'][:n]))
      q = np.nonzero(np.asarray(t['query'][:n]))[0]
      traj += [j] * len(q)
      step += q.tolist()
      label += [int(t['action'][s]) for s in q]
    self.traj, self.step = np.asarray(traj, np.int64), np.asarray(step, np.int64)
    self.labels = np.asarray(label, np.int32)
    if len(self.labels) and self.labels.min() < 0:
      raise ValueError(f'a query step without a stored action label (min label {self.labels.min()})')

  def __len__(self) -> int:
    return len(self.labels)

  def batch(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    out = []
    for r in rows:
      fr, s = self.frames[self.traj[r]], int(self.step[r])
      out.append(fr[np.maximum(np.arange(s - self.context + 1, s + 1), 0)])
    return np.stack(out), self.labels[rows]


@functools.partial(jax.jit, static_argnames=('vcfg', 'tx', 'grid', 'dtype'))
def _step(p, opt, frames, labels, vcfg, tx, grid, dtype):
  (loss, acc), g = jax.value_and_grad(loss_fn, has_aux=True)(p, vcfg, frames, labels, grid, dtype)
  upd, opt = tx.update(g, opt, p)
  return optax.apply_updates(p, upd), opt, loss, acc


@functools.partial(jax.jit, static_argnames=('vcfg', 'grid', 'dtype'))
def _eval(p, frames, labels, vcfg, grid, dtype):
  return loss_fn(p, vcfg, frames, labels, grid, dtype)[1]


def warm_up(vparams: Params, vcfg: VisionConfig, ds, num_actions: int, wcfg: WarmupConfig,
            dtype=jnp.float32, log: Callable[[str], None] = print) -> tuple[Params, dict]:
  """Train the vision tower `wcfg.steps` steps on the dataset's query steps; returns
  (new vision params, metrics: train_acc of the last steps, val_acc / val_prior on the
  held-out tenth of the trajectories, samples)."""
  n = ds.num_trajectories
  order = np.random.default_rng(wcfg.seed).permutation(n)
  n_val = n // 10
  train = QuerySamples(ds, np.sort(order[n_val:]), wcfg.context)
  val = QuerySamples(ds, np.sort(order[:n_val]), wcfg.context) if n_val else None
  if len(train) == 0:
    raise ValueError(f'vision warm-up: no labelled query steps in {ds.root!r}')
  width = jax.tree.leaves(vparams['post_layernorm'])[0].shape[-1]
  grid = min(wcfg.grid, vcfg.grid)
  while vcfg.grid % grid:
    grid -= 1
  nf = wcfg.context * grid * grid * width
  p = {'vision': vparams, 'head': init_head(jax.random.key(wcfg.seed), nf, num_actions)}
  sched = optax.warmup_cosine_decay_schedule(0.0, wcfg.lr, max(1, wcfg.steps // 20), max(wcfg.steps, 2),
                                             wcfg.lr * 0.1)
  tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(sched, weight_decay=0.0))
  opt = tx.init(p)
  rng = np.random.default_rng(wcfg.seed + 1)
  accs = []
  for s in range(wcfg.steps):
    frames, labels = train.batch(rng.integers(0, len(train), wcfg.batch))
    p, opt, loss, acc = _step(p, opt, jnp.asarray(frames), jnp.asarray(labels), vcfg, tx, grid, jnp.dtype(dtype))
    accs.append(acc)
    if (s + 1) % max(1, wcfg.steps // 10) == 0 or s + 1 == wcfg.steps:
      log(f'vision warm-up [{s + 1}/{wcfg.steps}] loss {float(loss):.3f} acc {float(np.mean(accs[-50:])):.3f}')
  out = dict(steps=wcfg.steps, samples=len(train),
             train_acc=float(np.mean(accs[-50:])) if accs else float('nan'))
  if val is not None and len(val):
    hits = 0.0
    for lo in range(0, len(val), 256):
      rows = np.arange(lo, min(lo + 256, len(val)))
      frames, labels = val.batch(rows)
      hits += float(_eval(p, jnp.asarray(frames), jnp.asarray(labels), vcfg, grid, jnp.dtype(dtype))) * len(rows)
    counts = np.bincount(val.labels, minlength=num_actions)
    out.update(val_acc=hits / len(val), val_prior=float(counts.max() / len(val)), val_samples=len(val))
  return p['vision'], out
