"""The functional env: reset(scene, episode) -> state, step(state, primitive) -> state,
observe(state) -> uint8[H,W,3]. One world per call; batch with jax.vmap (`make_batched`).

Axis legend: B worlds, T = cfg.max_steps primitive steps, T1 = T + 1 track slots,
H = W = cfg.image_size pixels.

The state carries the robot pose, not an mjx.Data: between primitives the base is at
rest (qvel = 0), so each step rebuilds the data from the pose (cheap zeros) and runs
`physics.step_primitive` in the world's own geometry (`mjcf.world_model`). That keeps the
state small for thousands of worlds and makes it trivially serialisable.

Episode rules (VLN-CE): an episode ends at STOP or after cfg.max_steps primitives; a
step on a finished episode is a no-op. The track holds every position, start first, for
`sim.metrics` (track_len valid rows).

Bad input, explicitly:
- out-of-range primitive ids are no-ops (no motion, no STOP) that still count a step and
  are counted in num_invalid; called eagerly with a concrete id, `step` raises ValueError.
- a non-finite start pose (or an episode with valid=False) is rejected: `reset` raises
  ValueError when called eagerly with concrete values; under jit the state comes back
  done=True, error=True, pose zeroed, so it is never stepped or rendered at NaN.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from sim import config as config_lib
from sim import mjcf, physics
from sim.config import SimConfig
from sim.scenes import Scene


class EnvState(NamedTuple):
  """One world's env state (a batch has a leading B axis on every leaf).

  scene Scene; episode: the `sim.episodes.Episode` it was reset with (any pytree with
  start f32[3], goal f32[2], waypoints f32[Wp,2], n_waypoints i32); pose f32[3] (x, y,
  yaw); t i32 primitives taken; done bool; stopped bool (ended by STOP); error bool
  (rejected start); num_invalid i32; track f32[T1,2] positions, row 0 the start;
  track_len i32 valid rows (t + 1); path_length f32 metres travelled.
  """
  scene: Scene
  episode: Any
  pose: jax.Array
  t: jax.Array
  done: jax.Array
  stopped: jax.Array
  error: jax.Array
  num_invalid: jax.Array
  track: jax.Array
  track_len: jax.Array
  path_length: jax.Array


def _concrete(x) -> bool:
  return not isinstance(x, jax.core.Tracer)


def reset(scene: Scene, episode, cfg: SimConfig) -> EnvState:
  """Start state of one world at episode.start. See the module docstring for bad input."""
  start = jnp.asarray(episode.start, jnp.float32)
  if start.shape != (3,):
    raise ValueError(f'episode.start must be f32[3] (x, y, yaw) for one world, got shape {start.shape}; '
                     'vmap reset for a batch')
  valid = jnp.asarray(getattr(episode, 'valid', True), bool)
  if _concrete(start):
    physics.check_pose(start)
  if _concrete(valid) and not bool(valid):
    raise ValueError('episode.valid is False: the episode sampler found no valid episode; '
                     'expected a valid episode')
  error = ~jnp.all(jnp.isfinite(start)) | ~valid
  pose = jnp.where(error, 0.0, start)
  track = jnp.zeros((cfg.max_steps + 1, 2), jnp.float32).at[0].set(pose[:2])
  return EnvState(scene=scene, episode=episode, pose=pose, t=jnp.int32(0), done=error,
                  stopped=jnp.array(False), error=error, num_invalid=jnp.int32(0), track=track,
                  track_len=jnp.int32(1), path_length=jnp.float32(0.0))


def move(scene: Scene, pose: jax.Array, primitive: jax.Array, cfg: SimConfig, mx=None) -> jax.Array:
  """Pose f32[3] after one primitive in the scene's geometry (physics only, no episode)."""
  mx = mjcf.put_template(cfg) if mx is None else mx
  world = mjcf.world_model(mx, scene)
  data = physics.step_primitive(world, physics.make_data(world, pose), primitive, cfg)
  return physics.pose_of(data).astype(jnp.float32)


def step(state: EnvState, primitive: jax.Array, cfg: SimConfig, mx=None) -> EnvState:
  """One primitive (i32: STOP, FORWARD, LEFT, RIGHT) in one world. mx: the MJX template
  (`mjcf.put_template(cfg)`), built here if None; pass it to avoid rebuilding per trace."""
  if _concrete(primitive):
    physics.check_primitive(primitive)
  primitive = jnp.asarray(primitive, jnp.int32)
  live = ~state.done
  is_stop = primitive == config_lib.STOP
  pose = jnp.where(live, move(state.scene, state.pose, primitive, cfg, mx), state.pose)
  t = state.t + live.astype(jnp.int32)
  row = jnp.minimum(t, cfg.max_steps)
  track = jnp.where(live, state.track.at[row].set(pose[:2]), state.track)
  stopped = state.stopped | (live & is_stop)
  return state._replace(
      pose=pose, t=t, done=state.done | (live & (is_stop | (t >= cfg.max_steps))), stopped=stopped,
      num_invalid=state.num_invalid + (live & ~physics.valid_primitive(primitive)).astype(jnp.int32),
      track=track, track_len=jnp.minimum(t, cfg.max_steps) + 1,
      path_length=state.path_length + jnp.linalg.norm(pose[:2] - state.pose[:2]))


def observe(state: EnvState, cfg: SimConfig) -> jax.Array:
  """What the agent sees: uint8[H,W,3] RGB from the robot camera (`sim.render`)."""
  from sim import render  # the renderer is a sibling module; imported late so physics works without it
  return render.render_rgb(state.scene, state.pose, cfg)


def rollout(state: EnvState, primitives: jax.Array, cfg: SimConfig, mx=None):
  """Steps primitives i32[T'] under lax.scan -> (state, poses f32[T',3])."""
  mx = mjcf.put_template(cfg) if mx is None else mx

  def body(s, p):
    s = step(s, p, cfg, mx)
    return s, s.pose
  return jax.lax.scan(body, state, primitives)


def reset_split(split, index, cfg: SimConfig, seed: int = 0) -> EnvState:
  """Start state of episode `index` of a split (`sim.episodes.make_episode`); vmap over index."""
  from sim import episodes
  scene, episode = episodes.make_episode(split, index, cfg, seed)
  return reset(scene, episode, cfg)


def episode_metrics(state: EnvState, cfg: SimConfig, success_radius: float | None = None) -> dict:
  """VLN-CE metrics of one world's episode so far (`sim.metrics.trajectory_metrics`):
  geodesics from the goal's distance field on the scene's occupancy grid, the reference
  from the episode's waypoints; needs a `sim.episodes.Episode` (geodesic d0 included)."""
  from sim import geodesic, metrics
  ep = state.episode
  field = geodesic.distance_field(geodesic.occupancy_grid(state.scene, cfg), ep.goal, cfg)
  return metrics.trajectory_metrics(field, state.track, state.track_len, state.stopped, ep.start[:2],
                                    ep.waypoints, ep.n_waypoints, ep.geodesic, cfg, success_radius)


class BatchedEnv(NamedTuple):
  """jit-compiled, vmapped env functions over a leading B axis (see `make_batched`)."""
  reset: Any       # (scenes_B, episodes_B) -> state_B
  step: Any        # (state_B, primitive i32[B]) -> state_B
  observe: Any     # state_B -> uint8[B,H,W,3]
  rollout: Any     # (state_B, primitives i32[B,T']) -> (state_B, poses f32[B,T',3])


def make_batched(cfg: SimConfig) -> BatchedEnv:
  """Batched env for one config: one MJX template shared by all worlds, closed over."""
  mx = mjcf.put_template(cfg)
  return BatchedEnv(
      reset=jax.jit(jax.vmap(lambda s, e: reset(s, e, cfg))),
      step=jax.jit(jax.vmap(lambda st, p: step(st, p, cfg, mx))),
      observe=jax.jit(jax.vmap(lambda st: observe(st, cfg))),
      rollout=jax.jit(jax.vmap(lambda st, ps: rollout(st, ps, cfg, mx))))
