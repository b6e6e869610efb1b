"""The robot base in MJX: action primitives -> substeps with contact and sliding.

Axis legend: B worlds (vmap at the call site), N = cfg.substeps MJX steps per primitive,
Q = 3 joint coordinates (x, y, yaw) of the robot (`sim.mjcf`: slide x, slide y, hinge z).

A primitive is velocity control at the ideal-servo limit: at each of the N substeps the
commanded base velocity (forward_m / (N dt) along the heading, or +-turn / (N dt) about
z, or zero) is written into qvel (and ctrl, for the velocity actuators) and MuJoCo steps
(Euler). In free space that moves the base by exactly forward_m or turn_deg, so poses
stay on the lattice the geodesic expert plans on; against a wall or a piece of furniture
the (frictionless, soft) contact removes the velocity's normal part and the base slides
along the obstacle with the tangential part, stopping a few millimetres into the contact.
After the N substeps qvel is zeroed and yaw is wrapped into (-pi, pi].

Bad input, explicitly:
- primitive ids outside [0, NUM_PRIMITIVES) are rejected: the step is a no-op (no motion,
  like STOP, but `sim.env` does not end the episode on it; it counts it in num_invalid).
  `check_primitive` raises ValueError for a concrete bad id on the host.
- a non-finite pose is never stepped: the data comes back unchanged, and a step whose
  result is non-finite (e.g. a solver blow-up) is undone (pose kept, qvel zero).
  `check_pose` raises ValueError for a concrete non-finite pose on the host.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from sim import config as config_lib
from sim.config import SimConfig


def check_primitive(primitive) -> None:
  """Raises ValueError if a concrete primitive id (scalar or array) is out of range."""
  p = np.asarray(primitive)
  bad = (p < 0) | (p >= config_lib.NUM_PRIMITIVES)
  if bad.any():
    raise ValueError(f'primitive id {p[bad].ravel()[:4].tolist()} out of range; expected '
                     f'0 <= id < {config_lib.NUM_PRIMITIVES} (STOP, FORWARD, LEFT, RIGHT)')


def check_pose(pose) -> None:
  """Raises ValueError if a concrete pose f32[...,3] (x, y, yaw) is not finite."""
  p = np.asarray(pose)
  if p.shape[-1:] != (3,):
    raise ValueError(f'pose must have a trailing axis of 3 (x, y, yaw), got shape {p.shape}')
  if not np.isfinite(p).all():
    raise ValueError(f'pose must be finite, got {p.reshape(-1, 3)[~np.isfinite(p.reshape(-1, 3)).all(-1)][:2].tolist()}')


def valid_primitive(primitive: jax.Array) -> jax.Array:
  """bool[...]: primitive id within [0, NUM_PRIMITIVES)."""
  return (primitive >= 0) & (primitive < config_lib.NUM_PRIMITIVES)


def command(pose: jax.Array, primitive: jax.Array, cfg: SimConfig) -> jax.Array:
  """Commanded joint velocity f32[Q] for one primitive (zero for STOP and invalid ids)."""
  duration = cfg.substeps * cfg.timestep
  v = cfg.forward_m / duration
  w = np.deg2rad(cfg.turn_deg) / duration
  c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
  table = jnp.stack([jnp.zeros(3), jnp.stack([v * c, v * s, 0.0]),
                     jnp.array([0.0, 0.0, w]), jnp.array([0.0, 0.0, -w])])  # [4,Q]
  ok = valid_primitive(primitive)
  return jnp.where(ok, table[jnp.clip(primitive, 0, config_lib.NUM_PRIMITIVES - 1)], 0.0)


def wrap_angle(a: jax.Array) -> jax.Array:
  """Angle into (-pi, pi] (0 stays exactly 0)."""
  return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def pose_of(data: mjx.Data) -> jax.Array:
  """f32[3] robot pose (x, y, yaw) of one world's data."""
  return data.qpos[:3]


def make_data(mx: mjx.Model, pose: jax.Array) -> mjx.Data:
  """MJX data of one world with the robot at pose f32[3] (x, y, yaw), at rest."""
  d = mjx.make_data(mx)
  return d.replace(qpos=d.qpos.at[:3].set(jnp.asarray(pose, d.qpos.dtype)))


def set_pose(data: mjx.Data, pose: jax.Array) -> mjx.Data:
  """The same data with the robot teleported to pose f32[3], at rest."""
  return data.replace(qpos=data.qpos.at[:3].set(pose.astype(data.qpos.dtype)),
                      qvel=jnp.zeros_like(data.qvel))


def step_primitive(mx: mjx.Model, data: mjx.Data, primitive: jax.Array, cfg: SimConfig) -> mjx.Data:
  """Runs one primitive (i32 scalar: STOP, FORWARD, LEFT, RIGHT) as cfg.substeps MJX steps.

  mx is one world's model (`mjcf.world_model`, or a batched model under vmap with
  `mjcf.batched_mjx_model`'s in_axes), data that world's mjx.Data. Returns the new data
  with qvel zero. Invalid ids and non-finite poses are handled as in the module docstring.
  jit-, vmap- and scan-friendly (no host callbacks, fixed shapes).
  """
  primitive = jnp.asarray(primitive, jnp.int32)
  start = data.qpos[:3]
  finite = jnp.isfinite(start).all()
  cmd = command(jnp.where(finite, start, 0.0), primitive, cfg)
  moving = finite & jnp.any(cmd != 0)
  cmd_full = data.qvel.at[:3].set(cmd)

  def substep(d, _):
    d = d.replace(qvel=cmd_full, ctrl=cmd.astype(d.ctrl.dtype))
    return mjx.step(mx, d), None

  stepped, _ = jax.lax.scan(substep, data, None, length=cfg.substeps)
  new = stepped.qpos[:3]
  ok = moving & jnp.isfinite(new).all()
  pose = jnp.where(ok, jnp.stack([new[0], new[1], wrap_angle(new[2])]), start)
  out = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), stepped, data)
  return out.replace(qpos=out.qpos.at[:3].set(pose), qvel=jnp.zeros_like(out.qvel),
                     ctrl=jnp.zeros_like(out.ctrl))


def rollout(mx: mjx.Model, data: mjx.Data, primitives: jax.Array, cfg: SimConfig):
  """Runs primitives i32[T] in order under lax.scan. Returns (data, poses f32[T,3])."""
  def body(d, p):
    d = step_primitive(mx, d, p, cfg)
    return d, d.qpos[:3]
  return jax.lax.scan(body, data, primitives)
