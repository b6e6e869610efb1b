"""Vision warm-up (navid_jax.vision_warmup): samples, and that the ViT learns what the frames tell."""
import numpy as np
import pytest

import jax

from navid_jax import actions, config, data, vision, vision_warmup

CFG = config.get_config('tiny')


def _dataset(path, n=40, t=20, seed=0):
  """Trajectories of runs of forward / left / right primitives ending in STOP, each frame
  coloured by the primitive executed from it: the action's kind is visible, its amount not."""
  rng = np.random.default_rng(seed)
  prims = np.zeros((n, t), np.int32)
  lengths = rng.integers(10, t + 1, n)
  for b, ln in enumerate(lengths):
    s = 0
    while s < ln - 1:
      run = int(rng.integers(1, 5))
      prims[b, s:min(s + run, ln - 1)] = rng.integers(1, 4)
      s += run
  colours = np.array([[0, 0, 0], [220, 30, 30], [30, 220, 30], [30, 30, 220]], np.uint8)
  frames = colours[prims][:, :, None, None, :] * np.ones((1, 1, 32, 32, 1), np.uint8)
  frames = np.clip(frames.astype(np.int16) + rng.integers(-20, 20, frames.shape), 0, 255).astype(np.uint8)
  ds = data.Dataset(path, CFG.actions)
  texts = [f'walk {b}' for b in range(n)]
  ds.append_shard('oracle-0000000-%07d' % n, dict(frames=frames, primitives=prims, length=lengths, instruction=texts,
                                                  instr_ids=[[5, 6]] * n, round=0))
  return ds


def test_samples_hold_the_query_steps_with_clamped_context(tmp_path):
  ds = _dataset(str(tmp_path / 'd'), n=3)
  qs = vision_warmup.QuerySamples(ds, [0, 2], context=3)
  want = [(j, s, int(ds.trajectory(i)['action'][s])) for j, i in enumerate([0, 2])
          for s in np.nonzero(ds.trajectory(i)['query'])[0]]
  assert list(zip(qs.traj.tolist(), qs.step.tolist(), qs.labels.tolist())) == want
  frames, labels = qs.batch(np.array([0, len(qs) - 1]))
  assert frames.shape == (2, 3, 32, 32, 3) and labels.tolist() == [want[0][2], want[-1][2]]
  tr = ds.trajectory(0)
  np.testing.assert_array_equal(frames[0], tr['frames'][[0, 0, 0]])  # step 0: t-2, t-1 clamp to 0
  t_last = want[-1][1]
  np.testing.assert_array_equal(frames[1], ds.trajectory(2)['frames'][[t_last - 2, t_last - 1, t_last]])


def test_warm_up_learns_what_the_frames_show(tmp_path):
  ds = _dataset(str(tmp_path / 'd'))
  vp = vision.init_vision(jax.random.key(0), CFG.vision)
  logs = []
  new, m = vision_warmup.warm_up(vp, CFG.vision, ds, len(actions.all_actions(CFG.actions)),
                                 vision_warmup.WarmupConfig(steps=150, batch=32, lr=3e-3), log=logs.append)
  assert m['steps'] == 150 and m['val_samples'] > 20 and len(logs) >= 10
  # the kind (stop / forward / left / right) is in the colour: far above the majority label
  assert m['val_acc'] > m['val_prior'] + 0.2, m
  assert m['train_acc'] > m['val_prior'] + 0.2, m
  assert jax.tree.structure(new) == jax.tree.structure(vp)
  assert any(not np.allclose(a, b) for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(vp)))


def test_bad_config_is_named():
  with pytest.raises(ValueError, match='batch=0'):
    vision_warmup.WarmupConfig(steps=1, batch=0)
  with pytest.raises(ValueError, match='lr=0'):
    vision_warmup.WarmupConfig(lr=0.0)
