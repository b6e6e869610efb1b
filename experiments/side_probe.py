"""Is the side of the expert's turn in the frames? A probe on a run's stored oracle data
(`python -m experiments.side_probe`).

At every query step whose expert label is a turn (left or right), a small CNN sees the current
frame (and, with `--frames K`, the K-1 frames before it, stacked on the channels) and predicts
the side. Nothing else goes in: no instruction, no previous action. It trains on the
trajectories of some scenes and is scored on the trajectories of the others (held-out scenes,
as `val_unseen` is), so a held-out accuracy well above the majority side says the frames tell
the side in houses it has not seen; one near it says they do not, at this resolution and
with this much data.

The held-out turns are scored in two groups: *continued* turns, whose previous executed
primitive was a turn (a policy that copies its last side gets most of these right), and
*first* turns, whose previous primitive was not a turn (or that come at step 0): there
the last action says nothing, and the side must come from the frames or the instruction.
`copy_prev` is that copying rule's accuracy on the continued turns. Training mirrors each
sample with probability 1/2 (frames flipped left-right, side swapped: the same world seen
in a mirror), so the probe has no preferred side of its own.

With `--features RUN_DIR` the probe reads a trained NaVid-JAX checkpoint's own view of the
current frame instead of the pixels: the frame's grid tokens as they enter the LLM
(`model.encode_frames`: vision tower, grid pooling, projector; without the instruction-queried
token and the previous-primitive embedding, so neither the text nor the last action can leak
in: the frame head's input), side by side or (`--pool mean`) their mean, through a linear
read-out. Beside the pixel probe it
says whether the side is lost in the vision tower or after it, in the LLM.

With `--tower PRESET` the probe is that preset's own vision tower, trained from scratch on the
side alone (patch features pooled to the current frame's grid, side by side or their mean, a
linear read-out): beside the CNN it says whether our tower can learn the side from these pixels
with this much data when nothing else competes for it.

  python -m experiments.side_probe --data RUN/data [--preset tiny] [--holdout-scenes 12]
      [--frames 1] [--steps 1500] [--batch 128] [--seed 0] [--out FILE.json]
  python -m experiments.side_probe --data RUN/data --features RUN [--checkpoint latest] [--pool mean]
  python -m experiments.side_probe --data RUN/data --tower PRESET [--set vision.stem=conv] [--pool mean]
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from experiments import run_tool
from navid_jax import actions, data, pooling, vision
from navid_jax import model as model_lib
from navid_jax.config import get_config, override
from sim.config import get_sim_config


class Linear(nn.Module):
  """Features [N,F] -> side logits [N,2]."""

  @nn.compact
  def __call__(self, x):
    return nn.Dense(2)(x)


class TowerProbe(nn.Module):
  """uint8 frames [N,H,W,3] -> side logits [N,2] through a NaVid-JAX vision tower of `cfg`
  (from scratch), its patch features pooled to the current frame's grid
  (`pooling.grid_pool` to cfg.current_grid, as `model.encode_frames`), then side by side or
  their mean (`model.pool_grid`), then one linear layer: the frame head's path without the
  LLM's projector (a linear map, which the read-out absorbs)."""
  cfg: Any
  pool: str = 'mean'

  @nn.compact
  def __call__(self, x):
    v = self.cfg.vision
    feats = vision.VisionTransformer(v, name='tower')(vision.normalize_images(x), False)[:, 1:]
    grid = pooling.grid_pool(feats, v.grid, self.cfg.current_grid)
    return nn.Dense(2)(model_lib.pool_grid(grid, self.pool))


class Probe(nn.Module):
  """uint8 frames [N,H,W,3K] -> side logits [N,2] (0 left, 1 right)."""
  channels: tuple[int, ...] = (32, 64, 64)

  @nn.compact
  def __call__(self, x):
    x = x.astype(jnp.float32) / 255.0 - 0.5
    for ch in self.channels:
      x = nn.relu(nn.Conv(ch, (3, 3), strides=(2, 2))(x))
    x = nn.relu(nn.Dense(64)(x.reshape(x.shape[0], -1)))
    return nn.Dense(2)(x)


def turn_samples(ds: data.Dataset, k: int, num_scenes: int) -> dict:
  """Every turn query of the dataset's `train`-split trajectories: the K frames ending at it
  [N,H,W,3K] (zeros before step 0), the side (0 left, 1 right), whether the previous executed
  primitive was a turn and its side, and the scene id (episode index mod `num_scenes`)."""
  xs, side, prev_turn, prev_side, scene = [], [], [], [], []
  for i in range(len(ds)):
    tr = ds.trajectory(i)
    split, _, idx = str(tr['episode_id']).partition(':')
    if split != 'train' or not idx.isdigit():
      continue  # DAgger rows and other splits: not oracle data of a known scene
    kinds = actions.kinds_of(tr['action'], ds.action_cfg)
    fr, prims = tr['frames'], tr['primitives']
    for t in np.nonzero(tr['query'] & np.isin(kinds, (actions.LEFT, actions.RIGHT)))[0]:
      stack = [fr[t - j] if t - j >= 0 else np.zeros_like(fr[0]) for j in range(k - 1, -1, -1)]
      xs.append(np.concatenate(stack, -1))
      side.append(int(kinds[t] == actions.RIGHT))
      p = int(prims[t - 1]) if t > 0 else actions.STOP
      prev_turn.append(p in (actions.LEFT, actions.RIGHT))
      prev_side.append(int(p == actions.RIGHT))
      scene.append(int(idx) % num_scenes)
  if not xs:
    raise ValueError(f'no turn queries of oracle train trajectories in {ds.root!r}')
  return dict(x=np.stack(xs), side=np.array(side, np.int32), prev_turn=np.array(prev_turn),
              prev_side=np.array(prev_side, np.int32), scene=np.array(scene, np.int32))


def mirror(x: jax.Array, side: jax.Array, flip: jax.Array):
  """Flip the frames [N,H,W,C] left-right and swap the side where `flip` [N]."""
  return jnp.where(flip[:, None, None, None], x[:, :, ::-1], x), jnp.where(flip, 1 - side, side)


def train_probe(x, side, steps: int, batch: int, seed: int, lr: float = 1e-3, log=None,
                model: nn.Module | None = None, augment: bool = True):
  """Fit `model` (default `Probe`) on (x, side), with `augment` each sample mirrored with
  probability 1/2 (frames only: features cannot be flipped); returns (model, params)."""
  model = Probe() if model is None else model
  key = jax.random.PRNGKey(seed)
  params = model.init(key, jnp.zeros((1,) + x.shape[1:], x.dtype))
  opt = optax.adamw(optax.cosine_decay_schedule(lr, steps), weight_decay=1e-4)
  ost = opt.init(params)

  @jax.jit
  def step(params, ost, xb, yb, key):
    if augment:
      xb, yb = mirror(xb, yb, jax.random.bernoulli(key, 0.5, yb.shape))
    def loss(p):
      return optax.softmax_cross_entropy_with_integer_labels(model.apply(p, xb), yb).mean()
    l, g = jax.value_and_grad(loss)(params)
    up, ost = opt.update(g, ost, params)
    return optax.apply_updates(params, up), ost, l

  rng = np.random.default_rng(seed)
  for s in range(steps):
    j = rng.integers(0, len(x), batch)
    key, sub = jax.random.split(key)
    params, ost, l = step(params, ost, jnp.asarray(x[j]), jnp.asarray(side[j]), sub)
    if log and (s % 250 == 0 or s == steps - 1):
      log(f'step {s}: loss {float(l):.4f}')
  return model, params


def predict(model, params, x, batch: int = 512) -> np.ndarray:
  f = jax.jit(lambda xb: jnp.argmax(model.apply(params, xb), -1))
  return np.concatenate([np.asarray(f(jnp.asarray(x[s:s + batch]))) for s in range(0, len(x), batch)])


def checkpoint_features(run_dir: str, checkpoint, frames_NHW3: np.ndarray, batch: int = 256,
                        pool: str = 'flat') -> np.ndarray:
  """The checkpoint's current-frame grid tokens, the frame head's input (`model.encode_frames`
  with_grid: no instruction-queried token, no previous-primitive embedding), pooled by
  `model.pool_grid` ('flat' [N, Ng*D], 'mean' [N, D]), fp32."""
  from experiments import run_dirs
  policy, _ = run_dirs.load_agent(run_dir, checkpoint)
  cfg, params = policy.agent.cfg, policy.params
  if tuple(frames_NHW3.shape[1:]) != (cfg.vision.image_size, cfg.vision.image_size, 3):
    raise ValueError(f'frames of {frames_NHW3.shape[1:]} do not fit the checkpoint\'s '
                     f'{cfg.vision.image_size} px vision tower')
  L = cfg.max_instruction_len  # a one-token instruction: the context token it feeds is not read
  ids, mask = jnp.ones((1, L), jnp.int32), jnp.arange(L)[None] < 1

  @jax.jit
  def f(fr):
    n = fr.shape[0]
    grid = model_lib.encode_frames(params, cfg, fr, jnp.repeat(ids, n, 0), jnp.repeat(mask, n, 0),
                                   jnp.full((n,), -1, jnp.int32), with_grid=True)[2]
    return model_lib.pool_grid(grid, pool)

  out = []
  for s in range(0, len(frames_NHW3), batch):
    chunk = frames_NHW3[s:s + batch]
    pad = batch - len(chunk)  # one compiled shape
    out.append(np.asarray(f(jnp.asarray(np.pad(chunk, [(0, pad)] + [(0, 0)] * 3))))[:len(chunk)])
  return np.concatenate(out)


def _acc(pred, y, mask) -> dict:
  n = int(mask.sum())
  return dict(n=n, acc=float((pred[mask] == y[mask]).mean()) if n else None)


def run(a: argparse.Namespace, log=print) -> dict:
  if a.frames < 1:
    raise ValueError(f'--frames {a.frames} must be >= 1')
  cfg = None
  if a.tower and a.features:
    raise ValueError('--tower and --features exclude each other (train a tower, or read a checkpoint\'s)')
  if a.tower:
    if a.frames != 1:
      raise ValueError(f'--frames {a.frames}: --tower sees the current frame only (--frames 1)')
    cfg = override(get_config(a.tower), list(a.set))
  elif a.set:
    raise ValueError(f'--set {a.set}: only with --tower (model config fields)')
  scfg = get_sim_config(a.preset)
  if not 1 <= a.holdout_scenes < scfg.num_train_scenes:
    raise ValueError(f'--holdout-scenes {a.holdout_scenes} must lie in 1..{scfg.num_train_scenes - 1} '
                     f'(the {a.preset!r} simulator has {scfg.num_train_scenes} train scenes)')
  if not os.path.isfile(os.path.join(a.data, 'index.json')):
    raise FileNotFoundError(f'no dataset at {a.data!r} (its index.json is missing)')
  smp = turn_samples(data.Dataset(a.data), a.frames, scfg.num_train_scenes)
  held = smp['scene'] < a.holdout_scenes
  tr, te = ~held, held
  if not tr.any() or not te.any():
    raise ValueError(f'--holdout-scenes {a.holdout_scenes}: {int(tr.sum())} training and '
                     f'{int(te.sum())} held-out turns; both must be non-empty')
  log(f'{int(tr.sum())} training turns, {int(te.sum())} held out ({a.holdout_scenes} scenes); '
      f'frames {smp["x"].shape[1:]}')
  x, probe = smp['x'], None
  if a.tower:
    if tuple(x.shape[1:]) != (cfg.vision.image_size,) * 2 + (3,):
      raise ValueError(f'--tower {a.tower}: its vision tower takes {cfg.vision.image_size} px frames, '
                       f'the data hold {x.shape[1:3]}')
    probe = TowerProbe(cfg, a.pool)
    log(f'vision tower of {a.tower!r} from scratch ({cfg.vision.stem} stem, {a.pool} of '
        f'{cfg.current_grid}x{cfg.current_grid} grid tokens)')
  if a.features:
    if a.frames != 1:
      raise ValueError(f'--frames {a.frames}: --features reads the current frame only (--frames 1)')
    x = checkpoint_features(a.features, a.checkpoint, x, pool=a.pool)
    mu, sd = x[tr].mean(0), x[tr].std(0) + 1e-6  # standardised on the training turns
    x, probe = (x - mu) / sd, Linear()
    log(f'features of {a.features} (checkpoint {a.checkpoint}, {a.pool}): {x.shape[1]} per frame')
  model, params = train_probe(x[tr], smp['side'][tr], a.steps, a.batch, a.seed, log=log, model=probe,
                              augment=not a.features)
  y = smp['side']
  pred = predict(model, params, x)
  first, cont = ~smp['prev_turn'], smp['prev_turn']
  right_share = float(y[tr].mean())
  res = dict(data=a.data, frames=a.frames, steps=a.steps, holdout_scenes=a.holdout_scenes,
             input=(f'features:{a.features}@{a.checkpoint}:{a.pool}' if a.features else
                    ' '.join([f'tower:{a.tower}:{a.pool}', *a.set]) if a.tower else 'pixels'),
             batch=a.batch,
             train=_acc(pred, y, tr), heldout=_acc(pred, y, te),
             heldout_first=_acc(pred, y, te & first), heldout_continued=_acc(pred, y, te & cont),
             majority_heldout=float(max((y[te] == 1).mean(), (y[te] == 0).mean())),
             train_right_share=right_share,
             copy_prev_heldout_continued=_acc(smp['prev_side'], y, te & cont)['acc'])
  log(f"probe accuracy: train {res['train']['acc']:.3f}, held-out {res['heldout']['acc']:.3f} "
      f"(first turns {res['heldout_first']['acc']}, n={res['heldout_first']['n']}; continued "
      f"{res['heldout_continued']['acc']}, n={res['heldout_continued']['n']}); majority "
      f"{res['majority_heldout']:.3f}; copy-previous on continued {res['copy_prev_heldout_continued']}")
  return res


def parse(argv):
  p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--data', required=True, help='a dataset directory (RUN/data)')
  p.add_argument('--preset', default='tiny', help='simulator preset the data was collected with')
  p.add_argument('--holdout-scenes', type=int, default=12, help='scene ids 0..N-1 are held out')
  p.add_argument('--frames', type=int, default=1, help='frames the probe sees, ending at the query')
  p.add_argument('--steps', type=int, default=1500)
  p.add_argument('--batch', type=int, default=128)
  p.add_argument('--seed', type=int, default=0)
  p.add_argument('--features', default='', help="a run directory: probe its checkpoint's frame tokens")
  p.add_argument('--checkpoint', default='latest', help='with --features: step, latest or best')
  p.add_argument('--pool', default='flat', choices=('flat', 'mean'),
                 help="with --features or --tower: the grid tokens side by side or their mean (model.pool_grid)")
  p.add_argument('--tower', default='', help='a model preset: train its vision tower from scratch, '
                 'with a linear read-out, on the pixels (is the side learnable by our tower?)')
  p.add_argument('--set', nargs='*', default=[], metavar='FIELD=VALUE',
                 help='with --tower: model config overrides, e.g. vision.stem=conv')
  p.add_argument('--out', default='')
  return p.parse_args(argv)


def main(argv=None) -> int:
  return run_tool(parse, run, sys.argv[1:] if argv is None else argv)


if __name__ == '__main__':
  sys.exit(main())
