"""Second render backend: MJX's Warp batch renderer over the same `Scene` arrays.

Axis legend: B worlds, H rows, W columns, P = H*W pixels, G scene geom slots,
N geoms of the MjModel (scene slots plus whatever else the model holds, e.g. the robot).

The Warp renderer reads geometry from the model (geom_size, geom_rgba; batched per world)
and poses from the data (geom_xpos, geom_xmat, cam_xpos, cam_xmat), so we write the
scene arrays and the robot camera pose straight into those fields: no kinematics runs.
Outputs follow `sim.render` conventions: depth is distance along the ray (Warp returns
planar depth; we divide by the cosine to the optical axis), geom_id is the scene slot.
Needs `warp-lang` (1.18 was tested; CPU and CUDA). Not differentiable, not vmappable
beyond the world batch fixed at context creation (a Warp restriction).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sim import render as jax_render
from sim.config import SimConfig
from sim.scenes import Scene


def warp_available() -> bool:
  """True if MJX's Warp backend imports (warp-lang installed)."""
  try:
    import mujoco.mjx.warp as mjxw  # pylint: disable=g-import-not-at-top
  except ImportError:
    return False
  return bool(mjxw.WARP_INSTALLED)


class WarpRenderer(NamedTuple):
  """What `render_warp` needs besides the per-step arrays; build with `make_warp_renderer`."""
  mx: Any                 # mjx.Model (impl='warp') of the template MjModel
  ctx: Any                # RenderContextPytree for `nworld` worlds, one camera
  template: Any           # the host mujoco.MjModel (Data is made from it per call)
  geom_adr: np.ndarray    # i32[G] MjModel geom id of each scene slot
  slot_of_geom: np.ndarray  # i32[N] scene slot of each MjModel geom, -1 if none
  cam_id: int
  nworld: int
  size: int


def make_warp_renderer(template: mujoco.MjModel, geom_adr: np.ndarray, cfg: SimConfig,
                       nworld: int, cam_id: int = 0, geom_groups=(0, 1, 2)) -> WarpRenderer:
  """Context for rendering `nworld` worlds from `template` (any one scene's MjModel).

  geom_adr: i32[G] MjModel geom id of each scene slot (the scene -> model map).
  cam_id: the robot camera; its pose is overwritten per world, its fovy must be cfg.fov_deg.
  geom_groups: geom groups drawn (put the robot's own geoms in another group to hide them).
  """
  from mujoco import mjx  # pylint: disable=g-import-not-at-top
  if not warp_available():
    raise RuntimeError('render_warp needs warp-lang (pip install "warp-lang==1.18.*")')
  geom_adr = np.asarray(geom_adr, np.int32)
  if geom_adr.shape != (cfg.num_geoms,) or geom_adr.min() < 0 or geom_adr.max() >= template.ngeom:
    raise ValueError(f'geom_adr must be i32[{cfg.num_geoms}] of ids in [0, {template.ngeom}), '
                     f'got shape {geom_adr.shape}')
  if not 0 <= cam_id < template.ncam:
    raise ValueError(f'cam_id {cam_id} out of range: the template has {template.ncam} cameras')
  if abs(template.cam_fovy[cam_id] - cfg.fov_deg) > 1e-6:
    raise ValueError(f'camera {cam_id} has fovy {template.cam_fovy[cam_id]}, expected '
                     f'cfg.fov_deg = {cfg.fov_deg}')
  mx = mjx.put_model(template, impl='warp')
  n = cfg.image_size
  ctx = mjx.create_render_context(
      mjm=template, nworld=nworld, cam_res=(n, n), render_rgb=True, render_depth=True,
      render_seg=True, use_textures=False, use_shadows=False,
      enabled_geom_groups=list(geom_groups), cam_active=[i == cam_id for i in range(template.ncam)])
  slot_of_geom = np.full(template.ngeom, -1, np.int32)
  slot_of_geom[geom_adr] = np.arange(len(geom_adr))
  return WarpRenderer(mx, ctx, template, geom_adr, slot_of_geom, cam_id, nworld, n)


def _yaw_mats(yaw: jax.Array) -> jax.Array:
  """Rotations about +z: f32[...] -> f32[...,3,3]."""
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  z, o = jnp.zeros_like(c), jnp.ones_like(c)
  return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1),
                    jnp.stack([z, z, o], -1)], -2)


def render_warp(r: WarpRenderer, scenes: Scene, poses: jax.Array, cfg: SimConfig
                ) -> jax_render.Frame:
  """Batched render with Warp: scenes [B], poses f32[B,3] -> Frame of [B,H,W,...] arrays.

  Disabled slots are moved to z = -100 (below every floor) as `sim.scenes` does.
  """
  from mujoco import mjx  # pylint: disable=g-import-not-at-top
  from mujoco.mjx._src import bvh  # pylint: disable=g-import-not-at-top
  b = poses.shape[0]
  if poses.shape != (r.nworld, 3):
    raise ValueError(f'poses must be f32[{r.nworld},3] (the context world count), got {poses.shape}')
  adr = jnp.asarray(r.geom_adr)
  # Batched Data as MJX builds it (a broadcast single Data fails Warp's batch checks).
  data = jax.vmap(lambda _: mjx.make_data(r.template, impl='warp'))(jnp.arange(b))
  pos = jnp.where(scenes.geom_enabled[..., None], scenes.geom_pos,
                  scenes.geom_pos.at[..., 2].set(-100.0))
  size = jnp.broadcast_to(r.mx.geom_size, (b,) + r.mx.geom_size.shape).at[:, adr].set(scenes.geom_size)
  rgba = jnp.broadcast_to(r.mx.geom_rgba, (b,) + r.mx.geom_rgba.shape).at[:, adr].set(scenes.geom_rgba)
  xpos = data.geom_xpos.at[:, adr].set(pos)
  xmat = data.geom_xmat.at[:, adr].set(_yaw_mats(scenes.geom_yaw))
  origin, rot = jax.vmap(lambda p: jax_render.camera_frame(p, cfg))(poses)
  data = data.replace(geom_xpos=xpos, geom_xmat=xmat,
                      cam_xpos=data.cam_xpos.at[:, r.cam_id].set(origin),
                      cam_xmat=data.cam_xmat.at[:, r.cam_id].set(rot))
  mx = r.mx.tree_replace({'geom_size': size, 'geom_rgba': rgba})
  axes = jax.tree.map(lambda _: None, r.mx).tree_replace({'geom_size': 0, 'geom_rgba': 0})
  ctx = r.ctx.pytree()

  def one(m, d):
    d = bvh.refit_bvh(m, d, ctx)
    rgb, depth, seg, _ = mjx.render_with_segmentation(m, d, ctx)
    return rgb, depth, seg

  rgb_p, depth_p, seg_p = jax.vmap(one, in_axes=(axes, 0))(mx, data)
  rgb = (mjx.get_rgb(ctx, r.cam_id, rgb_p) * 255.0).round().astype(jnp.uint8)
  planar = jax.lax.dynamic_slice_in_dim(depth_p, _adr(r, 'depth_adr'), r.size ** 2, axis=1)
  geom = mjx.get_segmentation(ctx, r.cam_id, seg_p).reshape(b, -1)
  cos_axis = -jnp.asarray(jax_render.camera_rays(cfg))[:, 2]         # [P]
  hit = geom >= 0
  depth = jnp.where(hit, planar / cos_axis, jnp.inf)
  slot = jnp.where(hit, jnp.asarray(r.slot_of_geom)[jnp.maximum(geom, 0)], -1)
  hw = (b, r.size, r.size)
  return jax_render.Frame(rgb, depth.reshape(hw), slot.reshape(hw))


def _adr(r: WarpRenderer, name: str) -> int:
  from mujoco.mjx.warp import render_context  # pylint: disable=g-import-not-at-top
  return int(getattr(render_context.get(r.ctx.pytree()), name).numpy()[r.cam_id])
