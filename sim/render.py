"""On-device RGB, depth and segmentation by analytic ray casting, in pure JAX.

Axis legend: B worlds, H rows, W columns, P = H*W pixels (one ray each), G static geoms
(floors, walls, furniture; `sim.scenes.Scene`), X = 3 spatial axes, C = 3 colour channels.

Conventions (shared with the robot camera of `sim.mjcf` and with `mujoco.mj_ray`):
- Camera at (x, y, cfg.camera_height), optical axis horizontal along yaw (yaw 0 = +x).
  MuJoCo camera frame: x right, y up, looking along -z, i.e. MJCF
  `xyaxes="sin(yaw) -cos(yaw) 0  0 0 1"`; `fovy = cfg.fov_deg` (frames are square, so the
  horizontal field of view equals the vertical one).
- Pixel (i, j): row i from the top, column j from the left; its ray passes through the
  pixel centre, u = (j + 0.5) / W, v = (i + 0.5) / H, as MuJoCo's renderers do.
- depth: Euclidean distance along the unit ray from the camera centre (what `mj_ray`
  returns), NOT z-depth; `inf` on a miss.
- geom_id: the scene slot g in [0, G) of the first surface hit, -1 on a miss.

The kernel is one dense [G, P] computation per world: every ray against every geom in
the geom's local frame (yaw-rotated), then one (distance, slot) min-reduction over G that
XLA can fuse with its element-wise producers (on GPU: one thread per pixel looping over
geoms). Slots that are boxes in the `sim.scenes` layout (`layout_boxes`: floors, walls,
furniture box parts) take a cheaper box-only test, the rest (ellipsoids) the general
quadric one: `render` assumes scenes of that layout (as `sim.scenes` samples). Shading
(Lambert from a fixed key light, a camera headlight, ambient, distance falloff) runs on
[P] after the reduction. All fp32: depth parity with MuJoCo needs it.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sim import scenes as scenes_lib
from sim.config import SimConfig
from sim.scenes import Scene

SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
SUPPORTED_TYPES = (SPHERE, CAPSULE, ELLIPSOID, BOX)

# Shading constants: why these values is in `shade`.
KEY_LIGHT = np.array([0.45, 0.3, 0.84], np.float32) / np.linalg.norm([0.45, 0.3, 0.84])
AMBIENT, KEY, HEADLIGHT = 0.30, 0.40, 0.40
FALLOFF_M = 9.0                                         # distance where light halves
MISS_RGB = np.array([0.90, 0.90, 0.92], np.float32)     # ceiling / sky
_INF = np.float32(np.inf)
_TINY = np.float32(1e-12)


class Frame(NamedTuple):
  """One rendered view (a batch has a leading B axis)."""
  rgb: jax.Array       # uint8[H,W,3]
  depth: jax.Array     # f32[H,W] distance along the ray, inf on a miss
  geom_id: jax.Array   # i32[H,W] scene slot, -1 on a miss


def camera_rays(cfg: SimConfig) -> np.ndarray:
  """Unit ray directions in the MuJoCo camera frame (x right, y up, -z forward): f32[P,3]."""
  n = cfg.image_size
  if not 0.0 < cfg.fov_deg < 180.0:
    raise ValueError(f'fov_deg must be in (0, 180), got {cfg.fov_deg}')
  half = np.tan(np.deg2rad(cfg.fov_deg) / 2.0)
  centres = (np.arange(n, dtype=np.float64) + 0.5) / n          # [n] in (0, 1)
  x_W = (2.0 * centres - 1.0) * half                             # left -> right
  y_H = (1.0 - 2.0 * centres) * half                             # top -> bottom
  x_HW, y_HW = np.meshgrid(x_W, y_H)                             # [H,W] each
  d_P3 = np.stack([x_HW, y_HW, -np.ones_like(x_HW)], -1).reshape(-1, 3)
  return (d_P3 / np.linalg.norm(d_P3, axis=-1, keepdims=True)).astype(np.float32)


def camera_frame(pose: jax.Array, cfg: SimConfig) -> tuple[jax.Array, jax.Array]:
  """Camera centre f32[3] and camera-to-world rotation f32[3,3] (columns: x, y, z axes)."""
  pose = jnp.asarray(pose, jnp.float32)
  if pose.shape != (3,):
    raise ValueError(f'pose must be f32[3] (x, y, yaw) for one world, got shape {pose.shape}')
  c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
  zero, one = jnp.zeros_like(c), jnp.ones_like(c)
  right = jnp.stack([s, -c, zero])
  up = jnp.stack([zero, zero, one])
  back = jnp.stack([-c, -s, zero])                               # camera +z = -forward
  origin = jnp.stack([pose[0], pose[1], jnp.float32(cfg.camera_height)])
  return origin, jnp.stack([right, up, back], axis=1)


def world_rays(pose: jax.Array, cfg: SimConfig) -> tuple[jax.Array, jax.Array]:
  """Ray origin f32[3] and unit world directions f32[P,3] for one robot pose (x, y, yaw)."""
  origin, rot = camera_frame(pose, cfg)
  return origin, jnp.einsum('px,yx->py', jnp.asarray(camera_rays(cfg)), rot)


class _Geoms(NamedTuple):
  """Per-geom ray-test parameters, all [G] or [G,3], in each geom's local frame.

  Every geom is `(quadric region) ∩ (slab box)`, optionally united with one cap sphere:
  box = slab only; ellipsoid/sphere = quadric (inverse radii) clipped by its bounding
  box; capsule = infinite z-cylinder ∩ slab |z| <= half length, plus the end sphere.
  """
  cos: jax.Array        # f32[G]
  sin: jax.Array        # f32[G]
  origin: jax.Array     # f32[G,3] camera centre in the local frame
  half: jax.Array       # f32[G,3] slab half extents
  inv_r: jax.Array      # f32[G,3] quadric inverse radii (0 = unbounded axis)
  has_quad: jax.Array   # bool[G]
  is_cap: jax.Array     # bool[G] capsule (has end spheres)
  cap_r: jax.Array      # f32[G]
  cap_h: jax.Array      # f32[G] capsule half length (sphere centres at +-cap_h)
  live: jax.Array       # bool[G] enabled


def _geoms(scene: Scene, origin: jax.Array) -> _Geoms:
  t, size = scene.geom_type, scene.geom_size.astype(jnp.float32)
  if t.ndim != 1 or size.shape != (t.shape[0], 3):
    raise ValueError(f'render takes one world: geom_type [G] and geom_size [G,3], got '
                     f'{t.shape} and {size.shape}; vmap (render_batch) for a batch')
  is_box, is_sph, is_cap = t == BOX, t == SPHERE, t == CAPSULE
  r = size[:, 0]
  half = jnp.where(is_sph[:, None], r[:, None],
                   jnp.where(is_cap[:, None], jnp.stack([r, r, size[:, 1]], -1), size))
  safe = lambda v: 1.0 / jnp.maximum(v, _TINY)
  inv_r = jnp.where(is_box[:, None], 0.0, safe(half))
  inv_r = inv_r.at[:, 2].set(jnp.where(is_cap, 0.0, inv_r[:, 2]))
  c, s = jnp.cos(scene.geom_yaw), jnp.sin(scene.geom_yaw)
  rel = origin[None, :] - scene.geom_pos.astype(jnp.float32)       # [G,3]
  o_loc = jnp.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1],
                     rel[:, 2]], -1)
  return _Geoms(c, s, o_loc, half, inv_r, ~is_box, is_cap, r, size[:, 1],
                scene.geom_enabled.astype(bool))


# Layout of the ray-geom pair arrays: [G,P] (0, the min over G is a major-axis reduction)
# or [P,G] (1). Both are correct (tested with 0); a knob for tuning on a new device.
GEOM_AXIS = 0


def _col(v):
  """Per-geom values f32[G] (or [G,3] sliced) broadcastable against pair arrays."""
  return v[:, None] if GEOM_AXIS == 0 else v[None, :]


def _pix(v):
  """Per-pixel values f32[P] broadcastable against pair arrays."""
  return v[None, :] if GEOM_AXIS == 0 else v[:, None]


def _to_local(g: _Geoms, d_P3: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Ray directions in every geom's frame: three f32[G,P] (x, y, z components)."""
  dx, dy, dz = (_pix(d_P3[:, k]) for k in range(3))
  c, s = _col(g.cos), _col(g.sin)
  return c * dx + s * dy, -s * dx + c * dy, jnp.broadcast_to(dz, jnp.broadcast_shapes(c.shape, dz.shape))


def _slab(g: _Geoms, dl, o) -> tuple[jax.Array, jax.Array]:
  """Entry and exit distances of the slab box: f32[G,P] each (entry > exit: missed)."""
  near, far = -_INF, _INF
  for k in range(3):
    inv = 1.0 / jnp.where(jnp.abs(dl[k]) < _TINY, _TINY, dl[k])
    h = _col(g.half[:, k])
    t1, t2 = (-h - o[k]) * inv, (h - o[k]) * inv
    near, far = jnp.maximum(near, jnp.minimum(t1, t2)), jnp.minimum(far, jnp.maximum(t1, t2))
  return near, far


def _hit_box(g: _Geoms, d_P3: jax.Array) -> jax.Array:
  """Distance along each ray to boxes only (the floor and wall slots): f32[G,P], inf = miss."""
  dl = _to_local(g, d_P3)
  o = [_col(g.origin[:, k]) for k in range(3)]
  near, far = _slab(g, dl, o)
  return jnp.where(_col(g.live) & (near <= far) & (near >= 0.0), near, _INF)


def _hit_any(g: _Geoms, d_P3: jax.Array) -> jax.Array:
  """Distance along each ray to geoms of any supported type: f32[G,P], inf = miss."""
  dl = _to_local(g, d_P3)
  col = _col
  o = [_col(g.origin[:, k]) for k in range(3)]
  near, far = _slab(g, dl, o)
  # Quadric in scaled coordinates; disc from the closest-approach point (no cancellation).
  has_quad = col(g.has_quad)
  dq = [dl[k] * _col(g.inv_r[:, k]) for k in range(3)]
  oq = [o[k] * _col(g.inv_r[:, k]) for k in range(3)]
  a = jnp.maximum(dq[0] ** 2 + dq[1] ** 2 + dq[2] ** 2, _TINY)
  mid = -(oq[0] * dq[0] + oq[1] * dq[1] + oq[2] * dq[2]) / a
  p2 = sum((oq[k] + mid * dq[k]) ** 2 for k in range(3))
  halfw = jnp.sqrt(jnp.maximum(1.0 - p2, 0.0) / a)
  quad_ok = ~has_quad | (p2 <= 1.0)
  near_q = jnp.where(has_quad, mid - halfw, -_INF)
  enter = jnp.maximum(near, near_q)
  leave = jnp.minimum(far, jnp.where(has_quad, mid + halfw, _INF))
  t_body = jnp.where(quad_ok & (enter <= leave) & (enter >= 0.0), enter, _INF)
  # Capsule end sphere: the one on the side where the ray enters the infinite cylinder
  # (inside the cylinder the ray moves monotonically in z, and each end disk lies inside
  # its sphere, so the other sphere is never hit first).
  z_in = o[2] + jnp.maximum(near_q, 0.0) * dl[2]
  h, r = col(g.cap_h), col(g.cap_r)
  oc = [o[0], o[1], o[2] - jnp.where(z_in >= 0.0, h, -h)]
  b = oc[0] * dl[0] + oc[1] * dl[1] + oc[2] * dl[2]
  pc2 = sum((oc[k] - b * dl[k]) ** 2 for k in range(3))
  t_cap = -b - jnp.sqrt(jnp.maximum(r * r - pc2, 0.0))
  cap_ok = col(g.is_cap) & (pc2 <= r * r) & (t_cap >= 0.0)
  t = jnp.minimum(t_body, jnp.where(cap_ok, t_cap, _INF))
  return jnp.where(col(g.live), t, _INF)


def _min_reduce(t_GP: jax.Array, slots: np.ndarray) -> tuple[jax.Array, jax.Array]:
  """Nearest hit per ray: (distance f32[P], slot i32[P]); row g of t_GP is slot slots[g].

  Ties go to the lower slot, as in mj_ray; misses give (inf, -1).
  """
  idx = jnp.broadcast_to(_col(jnp.asarray(slots, jnp.int32)), t_GP.shape)

  def pick(x, y):
    take = (y[0] < x[0]) | ((y[0] == x[0]) & (y[1] < x[1]))
    return jnp.where(take, y[0], x[0]), jnp.where(take, y[1], x[1])

  t, gid = jax.lax.reduce((t_GP, idx), (_INF, jnp.int32(2 ** 30)), pick, (GEOM_AXIS,))
  return t, jnp.where(jnp.isfinite(t), gid, -1)


def _take(g: _Geoms, slots: np.ndarray) -> _Geoms:
  """The geoms of static slot ids (a slice when they are contiguous)."""
  if slots.size and slots[-1] - slots[0] + 1 == slots.size:
    return jax.tree.map(lambda v: v[slots[0]:slots[-1] + 1], g)
  return jax.tree.map(lambda v: v[slots], g)


def _nearest(g: _Geoms, d_P3: jax.Array, is_box: np.ndarray) -> tuple[jax.Array, jax.Array]:
  """Slots where the static bool[G] is_box holds must be boxes and take the cheap box test."""
  is_box = np.asarray(is_box, bool)
  if is_box.shape != g.cos.shape:
    raise ValueError(f'is_box must be bool[G={g.cos.shape[0]}], got shape {is_box.shape}')
  parts = []
  for slots, hit in ((np.flatnonzero(is_box), _hit_box), (np.flatnonzero(~is_box), _hit_any)):
    if slots.size:
      parts.append(_min_reduce(hit(_take(g, slots), d_P3), slots))
  if len(parts) == 1:
    return parts[0]
  (t0, i0), (t1, i1) = parts
  take = (t1 < t0) | ((t1 == t0) & (i1 < i0))                      # ties: lower slot
  return jnp.where(take, t1, t0), jnp.where(take, i1, i0)


def layout_boxes(cfg: SimConfig) -> np.ndarray:
  """bool[G]: slots that are boxes in the `sim.scenes` layout (floors, walls, furniture
  box parts); the first R + W only if cfg has no valid layout (hand-made test scenes)."""
  try:
    scenes_lib.check_config(cfg)
  except ValueError:
    return np.arange(cfg.num_geoms) < cfg.max_rooms + cfg.max_walls
  return scenes_lib.geom_types(cfg) == BOX    # bool[G]; floors and walls are BOX there too


def cast(scene: Scene, origin: jax.Array, d_P3: jax.Array, n_box: int = 0
         ) -> tuple[jax.Array, jax.Array]:
  """First hit of rays from one origin: distance f32[P] (inf: miss) and slot i32[P] (-1: miss).

  d_P3 must be unit vectors (the distance is then metres along the ray). Slots
  [0, n_box) must be boxes (then they take the cheaper box-only test).
  """
  G = scene.geom_type.shape[0]
  if not 0 <= n_box <= G:
    raise ValueError(f'n_box must be in [0, G={G}], got {n_box}')
  return _nearest(_geoms(scene, origin), d_P3, np.arange(G) < n_box)


def _normals(scene: Scene, g: _Geoms, d_P3, t_P, gid_P) -> jax.Array:
  """World-frame unit outward normals at the hits: f32[P,3] (arbitrary where missed)."""
  k = jnp.maximum(gid_P, 0)
  c, s, half, typ = g.cos[k], g.sin[k], g.half[k], scene.geom_type[k]
  dx, dy, dz = d_P3[:, 0], d_P3[:, 1], d_P3[:, 2]
  t = jnp.where(jnp.isfinite(t_P), t_P, 0.0)[:, None]
  p = g.origin[k] + t * jnp.stack([c * dx + s * dy, -s * dx + c * dy, dz], -1)  # [P,3]
  ratio = jnp.abs(p) / jnp.maximum(half, _TINY)
  n_box = jax.nn.one_hot(jnp.argmax(ratio, -1), 3) * jnp.sign(p)
  n_quad = p * g.inv_r[k] ** 2
  n_cap = p.at[:, 2].add(-jnp.clip(p[:, 2], -g.cap_h[k], g.cap_h[k]))
  n = jnp.where((typ == BOX)[:, None], n_box, jnp.where((typ == CAPSULE)[:, None], n_cap, n_quad))
  n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), _TINY)
  return jnp.stack([c * n[:, 0] - s * n[:, 1], s * n[:, 0] + c * n[:, 1], n[:, 2]], -1)


def shade(albedo_P3, normal_P3, d_P3, t_P) -> jax.Array:
  """Colour in [0,1]: f32[P,3]; misses get MISS_RGB.

  The key light (from above, off-axis) separates floor from walls and the wall
  orientations from each other; the headlight (along the view ray) keeps faces turned
  away from the key light readable; the falloff separates near objects from far walls.
  """
  lam = jnp.maximum(normal_P3 @ jnp.asarray(KEY_LIGHT), 0.0)
  head = jnp.maximum(-jnp.einsum('px,px->p', normal_P3, d_P3), 0.0)
  fall = 1.0 / (1.0 + (t_P / FALLOFF_M) ** 2)
  light = AMBIENT + (KEY * lam + HEADLIGHT * head) * fall
  rgb = jnp.clip(albedo_P3 * light[:, None], 0.0, 1.0)
  return jnp.where(jnp.isfinite(t_P)[:, None], rgb, jnp.asarray(MISS_RGB))


def render(scene: Scene, pose: jax.Array, cfg: SimConfig) -> Frame:
  """RGB, depth and geom id of one world seen from the robot camera at pose (x, y, yaw).

  scene: one `Scene` (no batch axis); pose: f32[3]. Returns Frame(uint8[H,W,3],
  f32[H,W], i32[H,W]) with H = W = cfg.image_size.
  """
  if scene.geom_type.shape != (cfg.num_geoms,):
    raise ValueError(f'scene has geom_type shape {scene.geom_type.shape}, expected '
                     f'({cfg.num_geoms},) = cfg.num_geoms for one world')
  origin, d_P3 = world_rays(pose, cfg)
  g = _geoms(scene, origin)
  t_P, gid_P = _nearest(g, d_P3, layout_boxes(cfg))
  n_P3 = _normals(scene, g, d_P3, t_P, gid_P)
  albedo = scene.geom_rgba[jnp.maximum(gid_P, 0), :3].astype(jnp.float32)
  rgb = shade(albedo, n_P3, d_P3, t_P)
  hw = (cfg.image_size, cfg.image_size)
  rgb_u8 = jnp.round(rgb * 255.0).astype(jnp.uint8).reshape(*hw, 3)
  return Frame(rgb_u8, t_P.reshape(hw), gid_P.reshape(hw))


def render_rgb(scene: Scene, pose: jax.Array, cfg: SimConfig) -> jax.Array:
  """RGB only, uint8[H,W,3]: what the agent sees (depth and ids are dropped and DCE'd)."""
  return render(scene, pose, cfg).rgb


@functools.partial(jax.jit, static_argnames=('cfg', 'chunk', 'rgb_only'))
def render_batch(scenes: Scene, poses: jax.Array, cfg: SimConfig, chunk: int | None = None,
                 rgb_only: bool = False):
  """Batched `render`: scenes with a leading B axis, poses f32[B,3] -> Frame with [B,...].

  chunk: if set, worlds are rendered `chunk` at a time (lax.map) to bound peak memory.
  rgb_only: return uint8[B,H,W,3] only.
  """
  if poses.ndim != 2 or poses.shape[-1] != 3:
    raise ValueError(f'poses must be f32[B,3], got shape {poses.shape}')
  if scenes.geom_pos.shape[0] != poses.shape[0]:
    raise ValueError(f'batch mismatch: {scenes.geom_pos.shape[0]} scenes, {poses.shape[0]} poses')
  fn = functools.partial(render_rgb if rgb_only else render, cfg=cfg)
  if chunk is None or chunk >= poses.shape[0]:
    return jax.vmap(fn)(scenes, poses)
  return jax.lax.map(lambda sp: fn(*sp), (scenes, poses), batch_size=chunk)
