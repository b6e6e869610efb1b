"""Occupancy grid and geodesic distance fields on device.

Axis legend: Y grid rows (y), X grid columns (x), N = Y = X = cfg.grid_cells,
G static geoms, P query points, K path points, Q targets.

Cell (iy, ix) covers [ix*res, (ix+1)*res) x [iy*res, (iy+1)*res) of the apartment
square [0, size]^2; its centre is ((ix+0.5)*res, (iy+0.5)*res). Arrays are [Y, X].

A cell is occupied when its centre is within `robot_radius + nav_margin` of the 2D
footprint of an enabled non-floor geom (walls and furniture; every geom is treated
as reaching the floor, so the space under a table top, or under a plant's ellipsoid
foliage, which sim.scenes makes visual only, counts as blocked - a conservative choice). The field is the shortest path length over the free cells with
16 moves (4 axial, 4 diagonal, 8 knight moves, each weighted by its Euclidean length),
which keeps the metric error against true Euclidean geodesics to about 3%, where
8-neighbour moves give up to 8%. It is computed by Jacobi relaxation under
`lax.while_loop` until nothing changes; `tests/world/test_geodesic.py` compares it with
a numpy Dijkstra over the same graph. Unreachable and occupied cells hold +inf.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco

from sim.config import SimConfig
from sim.scenes import Scene

_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)

# 16 moves (dy, dx): every offset in the 5x5 window whose components are coprime.
MOVES = tuple((dy, dx) for dy in range(-2, 3) for dx in range(-2, 3)
              if (dy, dx) != (0, 0) and math.gcd(abs(dy), abs(dx)) == 1)
MOVE_LEN = tuple(math.hypot(dy, dx) for dy, dx in MOVES)
_PAD = 2
SNAP_M = 0.4   # metres: how far distance_at looks for free cells from an occupied point
REACH_FRAC = 0.9   # reach_grid: clearance above this fraction of robot_radius (contacts are soft)


def cell_centres(cfg: SimConfig) -> jax.Array:
  """f32[Y,X,2] (x, y) centre of every cell, metres."""
  c = (jnp.arange(cfg.grid_cells, dtype=jnp.float32) + 0.5) * cfg.grid_res
  gx, gy = jnp.meshgrid(c, c)  # [Y,X] each
  return jnp.stack([gx, gy], axis=-1)


def _geom_sdf(gtype, pos, size, yaw, xy_P2):
  """Signed 2D distance from points xy_P2 to one geom's footprint -> f32[P].

  Boxes are exact; spheres, capsules and cylinders are discs (their axis is vertical
  under yaw-only rotation); ellipsoids use (|q/ab| - 1) * min(a, b), a lower bound of
  the true distance, so the footprint errs on the blocked side.
  """
  d_P2 = xy_P2 - pos[:2]
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  q_P2 = jnp.stack([c * d_P2[:, 0] + s * d_P2[:, 1], -s * d_P2[:, 0] + c * d_P2[:, 1]], -1)
  e_P2 = jnp.abs(q_P2) - size[:2]
  box = jnp.linalg.norm(jnp.maximum(e_P2, 0.0), axis=-1) + jnp.minimum(jnp.max(e_P2, -1), 0.0)
  disc = jnp.linalg.norm(d_P2, axis=-1) - size[0]
  ab = jnp.maximum(size[:2], 1e-6)
  ell = (jnp.linalg.norm(q_P2 / ab, axis=-1) - 1.0) * jnp.min(ab)
  out = jnp.full(xy_P2.shape[:1], jnp.inf)
  out = jnp.where(gtype == _BOX, box, out)
  out = jnp.where((gtype == _SPHERE) | (gtype == _CAPSULE) | (gtype == _CYLINDER), disc, out)
  return jnp.where(gtype == _ELLIPSOID, ell, out)


def obstacle_mask(scene: Scene) -> jax.Array:
  """bool[G]: enabled geoms that block the base (everything but floors)."""
  return scene.geom_enabled & (scene.geom_label != 0)


def geom_distances(scene: Scene, xy_P2: jax.Array) -> jax.Array:
  """f32[P,G] signed footprint distance from each point to each geom; +inf for non-obstacles."""
  d_GP = jax.vmap(_geom_sdf, in_axes=(0, 0, 0, 0, None))(
      scene.geom_type, scene.geom_pos, scene.geom_size, scene.geom_yaw, xy_P2)
  return jnp.where(obstacle_mask(scene)[:, None], d_GP, jnp.inf).T


def clearance(scene: Scene, xy_P2: jax.Array) -> jax.Array:
  """f32[P] distance from each point to the nearest obstacle footprint (negative inside)."""
  return jnp.min(geom_distances(scene, xy_P2), axis=-1)


def clearance_grid(scene: Scene, cfg: SimConfig) -> jax.Array:
  """f32[Y,X] clearance of every cell centre (distance to the nearest obstacle footprint)."""
  n = cfg.grid_cells
  return clearance(scene, cell_centres(cfg).reshape(n * n, 2)).reshape(n, n)


def occupancy_grid(scene: Scene, cfg: SimConfig) -> jax.Array:
  """bool[Y,X]: True where a base centred at the cell centre would touch an obstacle.

  Inflation radius is cfg.robot_radius + cfg.nav_margin. vmap over scenes for a batch.
  """
  return clearance_grid(scene, cfg) <= cfg.robot_radius + cfg.nav_margin


def reach_grid(scene: Scene, cfg: SimConfig) -> jax.Array:
  """bool[Y,X]: cells a base can physically stand on (clearance > REACH_FRAC * radius),
  a superset of the free cells: it adds the nav_margin band and pockets narrower than
  the inflation, where a learner can wedge the robot. See distance_field(reach_YX=...)."""
  return clearance_grid(scene, cfg) > REACH_FRAC * cfg.robot_radius


def _shifted(d_YX: jax.Array, dy: int, dx: int) -> jax.Array:
  """out[y, x] = d[y + dy, x + dx], +inf outside the grid; d is padded by _PAD."""
  n = d_YX.shape[0] - 2 * _PAD
  return jax.lax.dynamic_slice(d_YX, (_PAD + dy, _PAD + dx), (n, n))


def relax(d_YX: jax.Array, free_YX: jax.Array, res: float) -> jax.Array:
  """One Jacobi sweep: d <- min(d, min_moves d[neighbour] + length), on free cells only."""
  pad = jnp.pad(d_YX, _PAD, constant_values=jnp.inf)
  best = d_YX
  for (dy, dx), w in zip(MOVES, MOVE_LEN):
    best = jnp.minimum(best, _shifted(pad, dy, dx) + w * res)
  return jnp.where(free_YX, best, jnp.inf)


def seed_field(occ_YX: jax.Array, target_xy: jax.Array, cfg: SimConfig) -> jax.Array:
  """f32[Y,X] initial values: Euclidean distance on free cells near the target, else inf.

  Seeds are the free cells within 1.5 cells of the target's nearest free cell, so a
  target inside an obstacle (or its inflation) still gets a field from the closest free
  space. A non-finite target gives an all-inf field.
  """
  dist = jnp.linalg.norm(cell_centres(cfg) - target_xy, axis=-1)
  free = ~occ_YX
  nearest = jnp.min(jnp.where(free, dist, jnp.inf))
  seeds = free & (dist <= nearest + 1.5 * cfg.grid_res)
  return jnp.where(seeds & jnp.all(jnp.isfinite(target_xy)), dist, jnp.inf)


def _relax_until_converged(d0, free, fixed, res, max_iters):
  def cond(c):
    _, changed, it = c
    return changed & (it < max_iters)

  def body(c):
    d, _, it = c
    d2 = relax(relax(d, free, res), free, res)
    d2 = jnp.where(fixed, d, d2)
    return d2, jnp.any(d2 < d - 1e-6), it + 1

  d, _, _ = jax.lax.while_loop(cond, body, (d0, jnp.array(True), jnp.array(0)))
  return d


def distance_field(occ_YX: jax.Array, target_xy: jax.Array, cfg: SimConfig,
                   max_iters: int | None = None, reach_YX: jax.Array | None = None) -> jax.Array:
  """Geodesic distance (metres) from every cell to target_xy f32[2] -> f32[Y,X].

  Occupied and unreachable cells are +inf. Runs relaxation sweeps (two per loop
  iteration) under lax.while_loop until no value drops by more than 1e-6 m, or
  max_iters iterations (default N*N/2, far above any real path). vmap over scenes
  and/or targets; under vmap the loop runs until every member has converged.
  With reach_YX (`reach_grid`), a second phase extends the field into the occupied
  cells a base can still stand on, with the free cells' values held fixed: free-cell
  distances are unchanged, and a robot wedged where the learner drove it still gets a
  finite value pointing back to free space (the wall core, clearance below
  REACH_FRAC * radius, stays +inf, and is 4+ cells wide, so nothing leaks through it).
  """
  n = cfg.grid_cells
  if occ_YX.shape != (n, n):
    raise ValueError(f'occupancy shape {occ_YX.shape} does not match grid_cells {n}')
  max_iters = (n * n) // 2 if max_iters is None else max_iters
  free = ~occ_YX
  res = cfg.grid_res
  d0 = seed_field(occ_YX, target_xy, cfg)
  d = _relax_until_converged(d0, free, jnp.zeros_like(free), res, max_iters)
  if reach_YX is None:
    return d
  return _relax_until_converged(d, free | reach_YX, free, res, max_iters)


def distance_at(field_YX: jax.Array, xy: jax.Array, cfg: SimConfig) -> jax.Array:
  """Geodesic distance at a continuous point xy f32[2] -> f32[] (vmap for many points).

  Bilinear between the four surrounding cell centres when all four are finite;
  otherwise (next to an obstacle, inside its inflation, at the border) the minimum of
  field + straight-line distance over the cells within SNAP_M of xy, i.e. a local snap
  to the nearest free cells. That keeps the value finite for a base pressed against a
  wall or wedged in a pocket narrower than the inflation, without reaching through a
  wall: the free cells behind a wall are at least 2 * inflation + wall thickness
  (0.56 m) from a base touching it. Non-finite xy, or no finite cell within SNAP_M,
  gives +inf.
  """
  n = cfg.grid_cells
  res = cfg.grid_res
  ok_xy = jnp.all(jnp.isfinite(xy))
  xy = jnp.where(ok_xy, xy, 0.0)
  f = xy / res - 0.5                       # continuous (x, y) index
  i0 = jnp.floor(f).astype(jnp.int32)
  t = f - i0
  ix = jnp.array([i0[0], i0[0] + 1, i0[0], i0[0] + 1])
  iy = jnp.array([i0[1], i0[1], i0[1] + 1, i0[1] + 1])
  inb = (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)
  v = jnp.where(inb, field_YX[jnp.clip(iy, 0, n - 1), jnp.clip(ix, 0, n - 1)], jnp.inf)
  w = jnp.array([(1 - t[0]) * (1 - t[1]), t[0] * (1 - t[1]), (1 - t[0]) * t[1], t[0] * t[1]])
  bil_ok = jnp.all(jnp.isfinite(v))
  bil = jnp.sum(jnp.where(jnp.isfinite(v), v, 0.0) * w)
  # Window fallback around the nearest cell.
  c = jnp.round(f).astype(jnp.int32)
  h = int(math.ceil(SNAP_M / res))
  off = jnp.arange(-h, h + 1)
  wx = c[0] + off[None, :]
  wy = c[1] + off[:, None]
  winb = (wx >= 0) & (wx < n) & (wy >= 0) & (wy < n)
  wv = field_YX[jnp.clip(wy, 0, n - 1), jnp.clip(wx, 0, n - 1)]
  centre_x = (wx + 0.5) * res
  centre_y = (wy + 0.5) * res
  gap = jnp.sqrt((centre_x - xy[0]) ** 2 + (centre_y - xy[1]) ** 2)
  win = jnp.min(jnp.where(winb & (gap <= SNAP_M), wv + gap, jnp.inf))
  out = jnp.where(bil_ok, bil, win)
  return jnp.where(ok_xy, out, jnp.inf)


def occupied_at(occ_YX: jax.Array, xy_P2: jax.Array, cfg: SimConfig) -> jax.Array:
  """bool[P]: nearest-cell occupancy of points; outside the grid or non-finite is occupied."""
  n = cfg.grid_cells
  i = jnp.floor(jnp.where(jnp.isfinite(xy_P2), xy_P2, -1.0) / cfg.grid_res).astype(jnp.int32)
  inb = jnp.all((i >= 0) & (i < n), axis=-1)
  occ = occ_YX[jnp.clip(i[:, 1], 0, n - 1), jnp.clip(i[:, 0], 0, n - 1)]
  return occ | ~inb


def field_at_cells(field_YX: jax.Array, xy_P2: jax.Array, cfg: SimConfig) -> jax.Array:
  """f32[P]: the field at each point's own cell (no interpolation); +inf off the grid."""
  n = cfg.grid_cells
  i = jnp.floor(jnp.where(jnp.isfinite(xy_P2), xy_P2, -1.0) / cfg.grid_res).astype(jnp.int32)
  inb = jnp.all((i >= 0) & (i < n), axis=-1)
  return jnp.where(inb, field_YX[jnp.clip(i[:, 1], 0, n - 1), jnp.clip(i[:, 0], 0, n - 1)], jnp.inf)


def trace_path(field_YX: jax.Array, start_xy: jax.Array, cfg: SimConfig,
               max_len: int) -> tuple[jax.Array, jax.Array]:
  """Steepest-descent path over cells from start_xy toward the field's target.

  Returns (path f32[K,2] cell centres with K = max_len, length i32). The first point is
  the start's cell (or its best finite cell in the 5x5 window when that one is
  occupied). Each step goes to the neighbour of least value + move length, the cell's
  shortest-path parent, so the path length equals the drop in field value; it stops
  where no move lowers the value (the target's seed cells). Entries past `length`
  repeat the last point. An unreachable start gives length 1.
  """
  n = cfg.grid_cells
  res = cfg.grid_res
  c = jnp.clip(jnp.floor(jnp.nan_to_num(start_xy, nan=-1.0) / res).astype(jnp.int32), 0, n - 1)
  off = jnp.arange(-2, 3)
  wy = jnp.clip(c[1] + off[:, None], 0, n - 1) + 0 * off[None, :]
  wx = jnp.clip(c[0] + off[None, :], 0, n - 1) + 0 * off[:, None]
  k0 = jnp.argmin(field_YX[wy, wx])
  cell0 = jnp.where(jnp.isfinite(field_YX[c[1], c[0]]), jnp.array([c[1], c[0]]),
                    jnp.array([wy.reshape(-1)[k0], wx.reshape(-1)[k0]]))
  moves = jnp.array(MOVES, dtype=jnp.int32)          # [16,2] (dy, dx)
  mlen = jnp.array(MOVE_LEN, dtype=jnp.float32) * res

  def step(carry, _):
    cell, moving = carry
    nb = cell[None, :] + moves
    inb = jnp.all((nb >= 0) & (nb < n), axis=-1)
    nbc = jnp.clip(nb, 0, n - 1)
    v = jnp.where(inb, field_YX[nbc[:, 0], nbc[:, 1]], jnp.inf)
    # The shortest-path parent: least value + move length.
    k = jnp.argmin(v + mlen)
    better = v[k] < field_YX[cell[0], cell[1]] - 1e-6
    moving = moving & better
    new = jnp.where(moving, nbc[k], cell)
    return (new, moving), (new, moving)

  (_, _), (cells, moved) = jax.lax.scan(step, (cell0, jnp.array(True)), None, length=max_len - 1)
  cells = jnp.concatenate([cell0[None], cells], 0)
  length = 1 + jnp.sum(moved.astype(jnp.int32))
  xy = (cells[:, ::-1].astype(jnp.float32) + 0.5) * res
  return xy, length
