"""The functional env: reset/step/observe batched, episode rules, bad input, frames.

Axis legend: B worlds, T primitives, H/W pixels. One jitted batched rollout serves the
episode-rule tests (one compile).
"""
import os
import pathlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from sim import env, scenes
from sim.config import FORWARD, LEFT, RIGHT, STOP, get_sim_config

CFG = get_sim_config('tiny', max_steps=12)
T = 16


class Ep(NamedTuple):
  """The fields of `sim.episodes.Episode` the env reads."""
  start: jax.Array
  goal: jax.Array
  waypoints: jax.Array
  n_waypoints: jax.Array
  valid: jax.Array


def episode(start, valid=True):
  return Ep(jnp.asarray(start, jnp.float32), jnp.zeros(2), jnp.zeros((CFG.max_waypoints, 2)),
            jnp.int32(1), jnp.asarray(valid))


def centre(s, r):
  b = np.asarray(s.room_box[r])
  return [(b[0] + b[2]) / 2, (b[1] + b[3]) / 2]


# name: (start yaw or NaN, primitives)
CASES = {
    'forward_cap': (0.0, [FORWARD] * T),
    'stop': (0.5, [FORWARD, LEFT, RIGHT, STOP] + [FORWARD] * (T - 4)),
    'invalid': (1.0, [5, -3, FORWARD, LEFT] + [RIGHT] * (T - 4)),
    'nan_start': (np.nan, [FORWARD] * T),
}
NAMES = list(CASES)


@pytest.fixture(scope='module')
def benv():
  return env.make_batched(CFG)


@pytest.fixture(scope='module')
def run(benv):
  keys = jax.random.split(jax.random.PRNGKey(11), len(NAMES))
  sc = jax.jit(jax.vmap(lambda k: scenes.sample_scene(k, CFG)))(keys)
  eps = [episode(centre(jax.tree.map(lambda x: x[i], sc), 0) + [CASES[n][0]]) for i, n in enumerate(NAMES)]
  eps = jax.tree.map(lambda *x: jnp.stack(x), *eps)
  s0 = benv.reset(sc, eps)
  prims = jnp.asarray([CASES[n][1] for n in NAMES], jnp.int32)
  s1, poses = benv.rollout(s0, prims)
  return dict(s0=jax.device_get(s0), s1=jax.device_get(s1), poses=np.asarray(poses), prims=np.asarray(prims),
              state0=s0)


def world(state, name):
  return jax.tree.map(lambda x: x[NAMES.index(name)], state)


def test_reset(run):
  s = world(run['s0'], 'forward_cap')
  assert s.t == 0 and not s.done and not s.error and s.track_len == 1
  np.testing.assert_allclose(s.track[0], s.pose[:2])
  assert s.track.shape == (CFG.max_steps + 1, 2)


def test_step_cap_and_track(run):
  s = world(run['s1'], 'forward_cap')
  assert s.done and not s.stopped and s.t == CFG.max_steps and s.track_len == CFG.max_steps + 1
  poses = run['poses'][NAMES.index('forward_cap')]
  np.testing.assert_allclose(s.track[1:], poses[:CFG.max_steps, :2], atol=1e-6)
  np.testing.assert_allclose(poses[CFG.max_steps:], poses[CFG.max_steps - 1:CFG.max_steps].repeat(T - CFG.max_steps, 0), atol=0)   # no-op when done
  steps = np.linalg.norm(np.diff(s.track, axis=0), axis=-1)
  np.testing.assert_allclose(s.path_length, steps.sum(), rtol=1e-5)
  assert (steps <= CFG.forward_m + 1e-4).all()


def test_stop_ends_episode(run):
  s = world(run['s1'], 'stop')
  assert s.done and s.stopped and s.t == 4 and s.track_len == 5
  poses = run['poses'][NAMES.index('stop')]
  np.testing.assert_allclose(poses[3:], poses[2:3].repeat(T - 3, 0), atol=0)
  np.testing.assert_allclose(poses[2, 2], 0.5, atol=1e-5)        # left then right


def test_invalid_primitives_are_counted_no_ops(run):
  s = world(run['s1'], 'invalid')
  poses = run['poses'][NAMES.index('invalid')]
  start = world(run['s0'], 'invalid').pose
  np.testing.assert_allclose(poses[:2], np.stack([start, start]), atol=0)
  assert s.num_invalid == 2 and not s.stopped and s.done and s.t == CFG.max_steps
  with pytest.raises(ValueError, match='out of range'):
    env.step(world(run['state0'], 'invalid'), 9, CFG)


def test_nan_start_rejected(run):
  s = world(run['s0'], 'nan_start')
  assert s.error and s.done and np.isfinite(s.pose).all()
  assert world(run['s1'], 'nan_start').t == 0
  sc = jax.tree.map(lambda x: x[0], run['s0'].scene)
  with pytest.raises(ValueError, match='finite'):
    env.reset(sc, episode([1.0, np.nan, 0.0]), CFG)
  with pytest.raises(ValueError, match='valid'):
    env.reset(sc, episode([1.0, 1.0, 0.0], valid=False), CFG)


def test_observe_frames(benv, run, tmp_path):
  pytest.importorskip('sim.render')
  rgb = np.asarray(benv.observe(run['state0']))
  n = CFG.image_size
  assert rgb.shape == (len(NAMES), n, n, 3) and rgb.dtype == np.uint8
  assert rgb[0].std() > 5, 'a frame inside an apartment has structure'
  out = pathlib.Path(os.environ.get('NAVID_TEST_IMAGES', tmp_path))
  out.mkdir(parents=True, exist_ok=True)
  Image.fromarray(np.concatenate(list(rgb), 1)).resize((len(NAMES) * 128, 128), Image.NEAREST).save(out / 'frames.png')
  s = world(run['s1'], 'forward_cap')
  Image.fromarray(scenes.topdown_image(s.scene, CFG, tracks=[s.track[:s.track_len]])).save(out / 'track.png')


def test_reset_split_with_real_episodes():
  """reset over `sim.episodes` Episodes (the real sampler), batched and jitted."""
  pytest.importorskip('sim.episodes')
  cfg = get_sim_config('tiny')
  s = jax.device_get(jax.jit(jax.vmap(lambda i: env.reset_split('train', i, cfg)))(jnp.arange(3)))
  assert (~s.error).all() and (~s.done).all() and np.isfinite(s.pose).all()
  np.testing.assert_allclose(s.pose, np.asarray(s.episode.start), atol=0)
  assert s.track.shape == (3, cfg.max_steps + 1, 2)
  m = jax.device_get(jax.jit(jax.vmap(lambda st: env.episode_metrics(st, cfg)))(s))
  np.testing.assert_allclose(m['ne'], s.episode.geodesic, atol=0.15)    # at the start: NE = d0
  assert (m['success'] == 0).all() and (m['tl'] == 0).all()
