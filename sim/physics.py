"""The robot base in MJX: action primitives -> substeps with contact and sliding.

Axis legend: B worlds (vmap at the call site), N = cfg.substeps moving MJX steps per
primitive (N + 1 steps with the settling one),
Q = 3 joint coordinates (x, y, yaw) of the robot (`sim.mjcf`: slide x, slide y, hinge z),
S colliding scene slots (wall and furniture boxes), K = cfg.contact_slots contact boxes.

A primitive is velocity control at the ideal-servo limit: at each of the N moving
substeps the commanded base velocity (forward_m / (N dt) along the heading, or
+-turn / (N dt) about z, or zero) is written into qvel (and ctrl, for the velocity
actuators) and MuJoCo steps (Euler); one settling substep with zero velocity follows.
In free space that moves the base by exactly forward_m or turn_deg, so poses stay on
the lattice the geodesic expert plans on; against a wall or a piece of furniture the
(frictionless, deadbeat, `sim.mjcf`) contact removes the velocity's normal part and the
base slides along the obstacle with the tangential part. A contact is found only at the
start of a substep, so the base can end a moving substep up to forward_m / N inside an
obstacle; the next substep (at the latest the settling one) pushes it back out.
After the N + 1 substeps qvel is zeroed and yaw is wrapped into (-pi, pi].

Contacts: the substeps run on the small contact model (`sim.mjcf.put_contact_model`).
Before every substep `with_contacts` copies the K colliding scene boxes whose floor
footprints are nearest the robot (and overlap its height) into its K contact boxes;
boxes beyond `contact_reach` are parked instead. The robot moves at most forward_m / N
per substep, so only a box within that reach can be touched: with K >= the number of
boxes within reach the contacts are those of CPU MuJoCo over the whole scene (sampled
`small` apartments, random free positions: over 4 boxes within 0.3 m at < 0.1% of them,
at most 9). More than K within reach drops the farthest, which the nearer ones shadow
and the next substep picks again.

Bad input, explicitly:
- primitive ids outside [0, NUM_PRIMITIVES) are rejected: the step is a no-op (no motion,
  like STOP, but `sim.env` does not end the episode on it; it counts it in num_invalid).
  `check_primitive` raises ValueError for a concrete bad id on the host.
- a non-finite pose does not move: the step runs (fixed shapes) and its result is dropped,
  the pose comes back unchanged; a step whose result is non-finite (e.g. a solver blow-up)
  is undone too (pose kept, qvel zero).
  `check_pose` raises ValueError for a concrete non-finite pose on the host.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from sim import config as config_lib
from sim import mjcf
from sim import scenes as scenes_lib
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


def substep_velocities(cmd: jax.Array, cfg: SimConfig) -> jax.Array:
  """The qvel schedule of one primitive: f32[N+1,Q], cmd for N moving substeps, then 0."""
  cmd = jnp.asarray(cmd, jnp.float32)
  return jnp.concatenate([jnp.broadcast_to(cmd, (cfg.substeps, 3)), jnp.zeros((1, 3))], 0)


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


def contact_reach(cfg: SimConfig) -> float:
  """Footprint distance (m) from the robot centre within which a box can be touched in one
  substep: radius + one substep's travel + 2 cm slack (contact softness, rounding)."""
  return cfg.robot_radius + cfg.forward_m / cfg.substeps + 0.02


def obstacles(mx: mjx.Model, cfg: SimConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
  """The colliding scene boxes of one world's full model (`sim.mjcf.world_model`): pos
  f32[S,3], half sizes f32[S,3], yaw quaternions f32[S,4]."""
  slots = mjcf.colliding_slots(cfg)
  return mx.geom_pos[slots], mx.geom_size[slots], mx.geom_quat[slots]


def with_contacts(cm: mjx.Model, boxes, xy: jax.Array, cfg: SimConfig) -> mjx.Model:
  """The contact model cm with its K contact boxes set to the `obstacles` boxes nearest
  the robot centre xy f32[2] (2D footprint distance; only boxes overlapping the capsule's
  height count); contact boxes without an obstacle within `contact_reach` are parked."""
  pos_S3, half_S3, quat_S4 = boxes
  c = 1.0 - 2.0 * quat_S4[:, 3] ** 2                     # yaw-only quaternions (w, 0, 0, z)
  s = 2.0 * quat_S4[:, 0] * quat_S4[:, 3]
  rel = xy[None, :] - pos_S3[:, :2]
  local = jnp.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], -1)
  e_S2 = jnp.abs(local) - half_S3[:, :2]
  dist = jnp.linalg.norm(jnp.maximum(e_S2, 0.0), axis=-1) + jnp.minimum(e_S2.max(-1), 0.0)
  overlap = ((pos_S3[:, 2] + half_S3[:, 2] >= mjcf.CAPSULE_BOTTOM)
             & (pos_S3[:, 2] - half_S3[:, 2] <= cfg.camera_height))
  dist = jnp.where(overlap, dist, jnp.inf)
  neg, k = jax.lax.top_k(-dist, cfg.contact_slots)       # nearest first, [K]
  near = -neg <= contact_reach(cfg)
  park = jnp.array([0.0, 0.0, scenes_lib.DISABLED_Z], cm.geom_pos.dtype)
  K = cfg.contact_slots
  return cm.tree_replace({
      'geom_pos': cm.geom_pos.at[:K].set(jnp.where(near[:, None], pos_S3[k], park)),
      'geom_size': cm.geom_size.at[:K].set(half_S3[k]),
      'geom_quat': cm.geom_quat.at[:K].set(quat_S4[k])})


def step_primitive(mx: mjx.Model, data: mjx.Data, primitive: jax.Array, cfg: SimConfig) -> mjx.Data:
  """Runs one primitive (i32 scalar: STOP, FORWARD, LEFT, RIGHT) as cfg.substeps + 1 MJX steps.

  mx is one world's full model (`mjcf.world_model`, or a batched model under vmap with
  `mjcf.batched_mjx_model`'s in_axes): its scene boxes are the obstacles. data is that
  world's mjx.Data (`make_data`): only qpos (in, out), qvel and ctrl (out, zero) are
  used and set; the substeps run on the contact model's own data. Invalid ids and
  non-finite poses are handled as in the module docstring. jit-, vmap- and scan-friendly
  (no host callbacks, fixed shapes).
  """
  primitive = jnp.asarray(primitive, jnp.int32)
  start = data.qpos[:3]
  finite = jnp.isfinite(start).all()
  cmd = command(jnp.where(finite, start, 0.0), primitive, cfg)
  moving = finite & jnp.any(cmd != 0)
  cm = mjcf.put_contact_model(cfg)
  boxes = obstacles(mx, cfg)
  d0 = mjx.make_data(cm)
  d0 = d0.replace(qpos=d0.qpos.at[:3].set(start.astype(d0.qpos.dtype)))

  def substep(d, v):
    d = d.replace(qvel=d.qvel.at[:3].set(v.astype(d.qvel.dtype)), ctrl=v.astype(d.ctrl.dtype))
    return mjx.step(with_contacts(cm, boxes, d.qpos[:2], cfg), d), None

  stepped, _ = jax.lax.scan(substep, d0, substep_velocities(cmd, cfg))
  new = stepped.qpos[:3]
  ok = moving & jnp.isfinite(new).all()
  pose = jnp.where(ok, jnp.stack([new[0], new[1], wrap_angle(new[2])]), start)
  return data.replace(qpos=data.qpos.at[:3].set(pose.astype(data.qpos.dtype)),
                      qvel=jnp.zeros_like(data.qvel), ctrl=jnp.zeros_like(data.ctrl))


def rollout(mx: mjx.Model, data: mjx.Data, primitives: jax.Array, cfg: SimConfig):
  """Runs primitives i32[T] in order under lax.scan. Returns (data, poses f32[T,3])."""
  def body(d, p):
    d = step_primitive(mx, d, p, cfg)
    return d, d.qpos[:3]
  return jax.lax.scan(body, data, primitives)
