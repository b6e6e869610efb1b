"""One MJCF template whose static geom slots the (batched) scene arrays fill in.

Axis legend: B worlds, G static scene geoms (floors [R], walls [W], furniture [O*K], in
`sim.scenes` order), G1 = G + 1 model geoms (the robot's capsule is geom G, last).

Model layout (ids are stable, tests and the renderer rely on them):
- geoms 0..G-1 sit on the world body, one per scene slot, with the slot's fixed type
  (`scenes.geom_types`); floors and ellipsoids are visual only (contype = conaffinity = 0),
  walls and furniture boxes are contype 1 / conaffinity 0, so they collide with the robot
  only, never with each other. Contacts are frictionless (condim 1): the robot slides.
  Their solref is direct (stiffness 1/dt^2, damping 1/dt): a penetration is removed in
  one step and the normal velocity into the obstacle cancelled (deadbeat), so a few
  long substeps stop the robot at the surface.
- body 1 "robot": slide x, slide y, hinge yaw (qpos = x, y, yaw), velocity actuators on
  the three joints; collision capsule of radius cfg.robot_radius from 0.05 m above the
  floor (never touching it) to just below the camera; geom group ROBOT_GROUP so a ray
  caster can leave it out (`mujoco.mj_ray(..., bodyexclude=ROBOT_BODY)`).
- camera "eye" at cfg.camera_height looking along the robot's +x, fovy = cfg.fov_deg
  (frames are square, so that is also the horizontal field of view).
- one dummy material (unused by the geoms, which keep their own rgba): `mjx.ray` indexes
  `mat_rgba`, which must not be empty.

Physics runs on a second, small MJX model of the same template (`put_contact_model`):
the scene slots are replaced by K = cfg.contact_slots contact boxes (geoms 0..K-1 on the
world body, robot capsule geom K) that `sim.physics` fills with the obstacles nearest
the robot at every substep. MJX has no broad phase and its kinematics transforms every
geom every step, so K boxes instead of G scene geoms are ~17x less work per substep
(CPU, `small` preset: 94 scene geoms, 76 of them colliding, K = 4).
The full model (`template_model`, `scene_to_mjmodel`, `put_template`) keeps every slot:
it is the CPU reference (MuJoCo's own broad phase over all walls and furniture; parity
in tests/world/test_physics.py), the ray-casting reference and the per-world geometry
that `sim.physics` reads its obstacles from.

Per-world geometry: MJX reads `geom_pos/size/quat/rgba` as traced arrays in kinematics,
collision (boxes are built from `geom_size` at trace time) and ray casting; the derived
`geom_rbound` and `geom_aabb` are only used by MJX's optional broad phase, which this
template leaves off, but `world_fields` recomputes them anyway (as MuJoCo's compiler
does, see tests/world/test_physics.py) so nothing stale survives.
"""
from __future__ import annotations

import copy
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from sim import scenes as scenes_lib
from sim.config import SimConfig
from sim.scenes import Scene

ROBOT_BODY = 1
ROBOT_GROUP = 3
CONTACT_GROUP = 4          # contact boxes (invisible, contact model only)
SOLVER_ITERATIONS = 8       # Newton iterations (nv = 3, <= K frictionless rows: converges in a few)
LS_ITERATIONS = 8
CAPSULE_BOTTOM = 0.05       # metres between the floor and the capsule's lowest point
VEL_GAIN = 100.0            # kv of the velocity actuators (unused by step_primitive)
WORLD_FIELDS = ('geom_pos', 'geom_size', 'geom_quat', 'geom_rgba', 'geom_rbound', 'geom_aabb')

_TEMPLATE = """<mujoco model="navid_apartment">
  <compiler angle="radian"/>
  <option timestep="{timestep}" integrator="Euler" gravity="0 0 0" cone="pyramidal"
          iterations="{iterations}" ls_iterations="{ls_iterations}"/>
  <default>
    <geom condim="1" solref="{solref}" solimp="0.95 0.99 0.001" contype="0" conaffinity="0"/>
  </default>
  <asset><material name="dummy" rgba="1 1 1 1"/></asset>
  <worldbody>
{geoms}
    <body name="robot" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <geom name="robot" type="capsule" size="{radius}" fromto="0 0 {cap_lo} 0 0 {cap_hi}"
            mass="5" group="{group}" contype="0" conaffinity="1" rgba="0.2 0.2 0.2 1"/>
      <camera name="eye" pos="0 0 {camera_height}" xyaxes="0 -1 0 0 0 1" fovy="{fov}"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="vx" joint="x" kv="{kv}"/>
    <velocity name="vy" joint="y" kv="{kv}"/>
    <velocity name="vyaw" joint="yaw" kv="{kv}"/>
  </actuator>
</mujoco>
"""
_TYPE_NAMES = {scenes_lib.BOX: 'box', scenes_lib.ELLIPSOID: 'ellipsoid'}


def _slot_names(cfg: SimConfig) -> list[str]:
  return ([f'floor{i}' for i in range(cfg.max_rooms)] + [f'wall{i}' for i in range(cfg.max_walls)]
          + [f'obj{o}_{k}' for o in range(cfg.max_objects) for k in range(cfg.geoms_per_object)])


def _colliding(cfg: SimConfig) -> np.ndarray:
  """bool[G]: which static slots collide with the robot (wall and furniture boxes)."""
  types = scenes_lib.geom_types(cfg)
  is_floor = np.arange(cfg.num_geoms) < cfg.max_rooms
  return (types == scenes_lib.BOX) & ~is_floor


def mjcf_xml(cfg: SimConfig, scene=None, contacts_only: bool = False) -> str:
  """The MJCF text: the template with every slot disabled, or filled from one numpy scene;
  contacts_only: the contact model's (K parked contact boxes instead of the scene slots)."""
  scenes_lib.check_config(cfg)
  if cfg.camera_height - cfg.robot_radius - 0.02 <= CAPSULE_BOTTOM + cfg.robot_radius:
    raise ValueError(f'camera_height {cfg.camera_height} too low for robot_radius {cfg.robot_radius}')
  G, types, coll = cfg.num_geoms, scenes_lib.geom_types(cfg), _colliding(cfg)
  if scene is None:
    pos = np.tile([0.0, 0.0, scenes_lib.DISABLED_Z], (G, 1))
    size, yaw, rgba = np.full((G, 3), 0.05), np.zeros(G), np.tile([0.5, 0.5, 0.5, 1.0], (G, 1))
  else:
    s = scenes_lib.scene_to_numpy(scene)
    if s.geom_pos.shape != (G, 3):
      raise ValueError(f'scene geom_pos has shape {s.geom_pos.shape}, expected ({G}, 3) for this cfg '
                       '(an unbatched scene of the same config)')
    if not np.array_equal(s.geom_type, types):
      raise ValueError(f'scene geom_type {s.geom_type.tolist()} differs from the template slot types '
                       f'{types.tolist()} (sim.scenes.geom_types(cfg)); expected a scene of sample_scene')
    pos, size, yaw, rgba = s.geom_pos, s.geom_size, s.geom_yaw, s.geom_rgba
  f = lambda v: ' '.join(f'{float(x):.9g}' for x in np.atleast_1d(v))
  lines = []
  for g, name in enumerate([] if contacts_only else _slot_names(cfg)):
    quat = [np.cos(yaw[g] / 2), 0.0, 0.0, np.sin(yaw[g] / 2)]
    con = 'contype="1"' if coll[g] else ''
    lines.append(f'    <geom name="{name}" type="{_TYPE_NAMES[int(types[g])]}" pos="{f(pos[g])}" '
                 f'size="{f(size[g])}" quat="{f(quat)}" rgba="{f(rgba[g])}" {con}/>')
  if contacts_only:
    lines = [f'    <geom name="contact{k}" type="box" pos="0 0 {scenes_lib.DISABLED_Z}" '
             f'size="0.05 0.05 0.05" group="{CONTACT_GROUP}" rgba="0 0 0 0" contype="1"/>'
             for k in range(cfg.contact_slots)]
  return _TEMPLATE.format(
      timestep=cfg.timestep, iterations=SOLVER_ITERATIONS, ls_iterations=LS_ITERATIONS,
      solref=f'{-1.0 / cfg.timestep ** 2:.9g} {-1.0 / cfg.timestep:.9g}', geoms='\n'.join(lines),
      radius=cfg.robot_radius,
      cap_lo=CAPSULE_BOTTOM + cfg.robot_radius, cap_hi=cfg.camera_height - cfg.robot_radius - 0.02,
      group=ROBOT_GROUP, camera_height=cfg.camera_height, fov=cfg.fov_deg, kv=VEL_GAIN)


@functools.lru_cache(maxsize=16)
def _template_model(cfg: SimConfig) -> mujoco.MjModel:
  return mujoco.MjModel.from_xml_string(mjcf_xml(cfg))


def template_model(cfg: SimConfig) -> mujoco.MjModel:
  """CPU model of the template (all scene slots disabled, robot at the origin); a fresh
  copy each call (compiled once per cfg)."""
  return copy.copy(_template_model(cfg))


def scene_to_mjmodel(scene: Scene, cfg: SimConfig) -> mujoco.MjModel:
  """CPU model of one (unbatched, numpy or jax) scene, compiled by MuJoCo from the filled
  template so every derived field (rbound, aabb, ...) is MuJoCo's own."""
  return mujoco.MjModel.from_xml_string(mjcf_xml(cfg, scene))


def yaw_to_quat(yaw: jax.Array) -> jax.Array:
  """f32[...] yaw about +z -> f32[...,4] MuJoCo quaternion (w, x, y, z)."""
  z = jnp.zeros_like(yaw)
  return jnp.stack([jnp.cos(yaw / 2), z, z, jnp.sin(yaw / 2)], -1)


def colliding_slots(cfg: SimConfig) -> np.ndarray:
  """i32[N]: the scene slots that block the robot (wall and furniture boxes)."""
  return np.flatnonzero(_colliding(cfg))


def world_fields(mx: mjx.Model, scene: Scene) -> dict:
  """Per-world model fields of one scene: {name: f32[G1,...]} for WORLD_FIELDS (the
  robot's row G is the template's). rbound/aabb as MuJoCo's compiler derives them."""
  G = scene.geom_pos.shape[0]
  size = scene.geom_size.astype(jnp.float32)
  is_box = scene.geom_type == scenes_lib.BOX
  rbound = jnp.where(is_box, jnp.linalg.norm(size, axis=-1), jnp.max(size, -1))
  aabb = jnp.concatenate([jnp.zeros_like(size), size], -1)                      # local centre, half
  new = {'geom_pos': scene.geom_pos, 'geom_size': size, 'geom_quat': yaw_to_quat(scene.geom_yaw),
         'geom_rgba': scene.geom_rgba, 'geom_rbound': rbound, 'geom_aabb': aabb}
  return {k: getattr(mx, k).at[:G].set(v.astype(getattr(mx, k).dtype)) for k, v in new.items()}


def world_model(mx: mjx.Model, scene: Scene) -> mjx.Model:
  """The template MJX model with one scene's geometry and colour (use inside vmap)."""
  return mx.tree_replace(world_fields(mx, scene))


def put_template(cfg: SimConfig) -> mjx.Model:
  """The MJX template model (JAX implementation), shared by all worlds."""
  return mjx.put_model(template_model(cfg), impl='jax')


@functools.lru_cache(maxsize=16)
def contact_mjmodel(cfg: SimConfig) -> mujoco.MjModel:
  """CPU model of the contact template (K contact boxes, then the robot); do not mutate."""
  return mujoco.MjModel.from_xml_string(mjcf_xml(cfg, contacts_only=True))


def put_contact_model(cfg: SimConfig) -> mjx.Model:
  """The MJX model physics steps: geoms 0..K-1 the contact boxes (parked), geom K the robot."""
  return mjx.put_model(contact_mjmodel(cfg), impl='jax')


def batched_mjx_model(scenes: Scene, cfg: SimConfig, mx: mjx.Model | None = None):
  """MJX model for a batch of scenes (leading B axis on every Scene field).

  Returns (mx_B, in_axes): mx_B is the template with WORLD_FIELDS replaced by [B,...]
  arrays, in_axes the matching vmap spec (0 on those fields, None elsewhere), e.g.
  `jax.vmap(physics.step_primitive, in_axes=(in_axes, 0, 0, None))(mx_B, data_B, prim_B, cfg)`.
  """
  mx = put_template(cfg) if mx is None else mx
  fields = jax.vmap(lambda s: world_fields(mx, s))(scenes)
  in_axes = jax.tree_util.tree_map(lambda _: None, mx).tree_replace({k: 0 for k in fields})
  return mx.tree_replace(fields), in_axes
