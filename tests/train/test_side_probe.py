"""experiments.side_probe: the frames-only turn-side probe finds a side that the frames show,
finds none in frames that do not, splits held-out turns into first and continued ones, and
names bad arguments."""
import argparse

import numpy as np
import pytest

from experiments import side_probe
from navid_jax import actions
from navid_jax.data import Dataset

HW, T = 16, 10


def make_data(root, n_eps, show_side: bool, seed=0):
  """Oracle-like trajectories `train:i` of random primitives; with `show_side` each frame whose
  next primitive is a turn has a bright bar on the side it turns to (else noise only)."""
  rng = np.random.default_rng(seed)
  prims = rng.integers(1, 4, (n_eps, T)).astype(np.int32)
  prims[:, -1] = actions.STOP
  frames = rng.integers(0, 60, (n_eps, T, HW, HW, 3)).astype(np.uint8)
  if show_side:
    frames[..., :, :4, :] += np.where(prims == actions.LEFT, 180, 0).astype(np.uint8)[..., None, None, None]
    frames[..., :, -4:, :] += np.where(prims == actions.RIGHT, 180, 0).astype(np.uint8)[..., None, None, None]
  ds = Dataset(root)
  ds.append_shard('oracle-0', {
      'frames': frames, 'primitives': prims, 'length': np.full(n_eps, T, np.int32),
      'instruction': ['go'] * n_eps, 'instr_ids': [[5, 6]] * n_eps,
      'episode_id': [f'train:{i}' for i in range(n_eps)], 'split': 'train', 'round': 0})
  return ds


def args(root, **kw):
  base = dict(data=str(root), preset='tiny', holdout_scenes=12, frames=1, steps=150, batch=64, seed=0, out='',
              features='', checkpoint='latest', pool='flat', tower='', set=[])
  return argparse.Namespace(**dict(base, **kw))


def test_turn_samples_match_the_labels(tmp_path):
  ds = make_data(tmp_path / 'd', 4, show_side=False)
  smp = side_probe.turn_samples(ds, k=2, num_scenes=3)
  tr = ds.trajectory(1)
  kinds = actions.kinds_of(tr['action'])
  ts = np.nonzero(tr['query'] & np.isin(kinds, (actions.LEFT, actions.RIGHT)))[0]
  rows = np.nonzero(smp['scene'] == 1)[0]  # episode 1 -> scene 1 of 3
  assert len(rows) == len(ts) and smp['x'].shape[1:] == (HW, HW, 6)
  for r, t in zip(rows, ts):
    assert smp['side'][r] == int(kinds[t] == actions.RIGHT)
    np.testing.assert_array_equal(smp['x'][r, ..., 3:], tr['frames'][t])
    prev = tr['primitives'][t - 1] if t else actions.STOP
    assert smp['prev_turn'][r] == (prev in (actions.LEFT, actions.RIGHT))


def test_probe_reads_a_visible_side_and_not_an_invisible_one(tmp_path):
  make_data(tmp_path / 'a', 122, show_side=True)
  seen = side_probe.run(args(tmp_path / 'a'), log=lambda *_: None)
  assert seen['heldout']['acc'] > 0.9 and seen['heldout_first']['acc'] > 0.9
  assert seen['heldout']['n'] == seen['heldout_first']['n'] + seen['heldout_continued']['n'] > 50
  ds = make_data(tmp_path / 'b', 122, show_side=False, seed=1)
  blind = side_probe.run(args(tmp_path / 'b'), log=lambda *_: None)
  assert blind['heldout']['acc'] < 0.7
  smp = side_probe.turn_samples(ds, 1, 61)
  cont = smp['prev_turn'] & (smp['scene'] < 12)
  assert blind['copy_prev_heldout_continued'] == pytest.approx((smp['prev_side'] == smp['side'])[cont].mean())


def test_bad_arguments_are_named(tmp_path):
  with pytest.raises(ValueError, match='--frames 0'):
    side_probe.run(args(tmp_path, frames=0))
  with pytest.raises(ValueError, match='--holdout-scenes 61'):
    side_probe.run(args(tmp_path, holdout_scenes=61))
  with pytest.raises(FileNotFoundError, match='no dataset'):
    side_probe.run(args(tmp_path / 'missing'))


TOWER = ['vision.image_size=16', 'current_grid=2']  # tiny's tower on 16 px: a 2 x 2 patch grid


def test_tower_probe_learns_a_visible_side_and_not_an_invisible_one(tmp_path):
  make_data(tmp_path / 'a', 122, show_side=True)
  seen = side_probe.run(args(tmp_path / 'a', tower='tiny', set=TOWER, steps=200), log=lambda *_: None)
  assert seen['input'] == 'tower:tiny:flat ' + ' '.join(TOWER)
  assert seen['heldout']['acc'] > 0.9
  make_data(tmp_path / 'b', 122, show_side=False, seed=1)
  blind = side_probe.run(args(tmp_path / 'b', tower='tiny', set=TOWER, steps=200, pool='mean'),
                         log=lambda *_: None)
  assert blind['heldout']['acc'] < 0.7


def test_tower_probe_bad_arguments_are_named(tmp_path):
  make_data(tmp_path / 'd', 20, show_side=False)  # scenes 12-19 train
  with pytest.raises(ValueError, match='exclude each other'):
    side_probe.run(args(tmp_path / 'd', tower='tiny', features='runs/x'))
  with pytest.raises(ValueError, match='--frames 2: --tower'):
    side_probe.run(args(tmp_path / 'd', tower='tiny', set=TOWER, frames=2))
  with pytest.raises(ValueError, match='takes 32 px frames'):
    side_probe.run(args(tmp_path / 'd', tower='tiny'))
  with pytest.raises(ValueError, match='only with --tower'):
    side_probe.run(args(tmp_path / 'd', set=['current_grid=2']))
  with pytest.raises(ValueError, match='unknown preset'):
    side_probe.run(args(tmp_path / 'd', tower='huge'))
