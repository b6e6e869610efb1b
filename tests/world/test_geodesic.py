"""Occupancy grid and geodesic field: parity with a numpy Dijkstra on the same graph."""
import heapq
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import navtest_helpers as H  # noqa: E402

from sim import geodesic  # noqa: E402
from sim.config import get_sim_config  # noqa: E402

CFG = get_sim_config('tiny')


def dijkstra(occ, seeds):
  """Reference: numpy/heapq Dijkstra over free cells with geodesic.MOVES (same weights)."""
  n = occ.shape[0]
  d = np.where(np.isfinite(seeds) & ~occ, seeds, np.inf).astype(np.float64)
  heap = [(d[y, x], y, x) for y, x in zip(*np.nonzero(np.isfinite(d)))]
  heapq.heapify(heap)
  while heap:
    dv, y, x = heapq.heappop(heap)
    if dv > d[y, x]:
      continue
    for (dy, dx), w in zip(geodesic.MOVES, geodesic.MOVE_LEN):
      yy, xx = y + dy, x + dx
      if 0 <= yy < n and 0 <= xx < n and not occ[yy, xx]:
        nd = dv + w * CFG.grid_res
        if nd < d[yy, xx]:
          d[yy, xx] = nd
          heapq.heappush(heap, (nd, yy, xx))
  return d


@pytest.fixture(scope='module')
def scenes():
  return [H.two_room_scene(CFG)] + [H.random_apartment(CFG, s) for s in range(3)]


@pytest.fixture(scope='module')
def occs(scenes):
  stack = jax.tree.map(lambda *x: jnp.stack(x), *scenes)
  return np.asarray(jax.jit(jax.vmap(lambda s: geodesic.occupancy_grid(s, CFG)))(stack))


def test_occupancy_walls_furniture_inflation(scenes, occs):
  occ = occs[0]
  n, res, S = CFG.grid_cells, CFG.grid_res, CFG.apartment_size
  infl = CFG.robot_radius + CFG.nav_margin
  xy = np.asarray(geodesic.cell_centres(CFG))
  # Outer walls inflated: every cell centre within wall_thickness/2 + inflation of an edge.
  edge = np.minimum.reduce([xy[..., 0], xy[..., 1], S - xy[..., 0], S - xy[..., 1]])
  np.testing.assert_array_equal(occ[edge <= CFG.wall_thickness / 2 + infl - 1e-4], True)
  # The door gap is open, the interior wall is closed beside it.
  m = S / 2
  iy = int(m / res)
  assert not occ[iy, int(m / res)], 'door centre must be free'
  assert occ[int(1.0 / res), int(m / res)], 'interior wall must be occupied'
  # The yawed box obstacle (room 0) is occupied at its centre and free 1.2 m away.
  assert occ[int(m / 2 / res), int(m / 2 / res)]
  assert not occ[int(m / 2 / res), int((m / 2 - 1.2) / res)]
  # Floors never count; a point in a room centre away from furniture is free.
  assert not occ[int(0.75 * S / res), int(0.25 * S / res)]
  assert occ.shape == (n, n)


@pytest.mark.parametrize('idx', [0, 1, 2, 3])
def test_field_matches_dijkstra(scenes, occs, idx):
  occ = occs[idx]
  free_xy = np.asarray(geodesic.cell_centres(CFG))[~occ]
  target = jnp.asarray(free_xy[len(free_xy) // 3] + np.array([0.03, -0.02]))
  field = np.asarray(jax.jit(lambda o, t: geodesic.distance_field(o, t, CFG))(jnp.asarray(occ), target))
  seeds = np.asarray(geodesic.seed_field(jnp.asarray(occ), target, CFG))
  ref = dijkstra(occ, seeds)
  assert np.array_equal(np.isfinite(field), np.isfinite(ref)), 'reachable sets differ'
  fin = np.isfinite(ref)
  np.testing.assert_allclose(field[fin], ref[fin], atol=2e-4, rtol=1e-5)
  assert np.all(np.isinf(field[occ]))
  # A distance field is 1-Lipschitz per move and at least the straight-line distance.
  eucl = np.linalg.norm(np.asarray(geodesic.cell_centres(CFG)) - np.asarray(target), axis=-1)
  assert np.all(field[fin] >= eucl[fin] - 1e-4)


def test_field_vmaps_over_scenes_and_targets(occs):
  occ = jnp.asarray(occs[:2])
  tg = jnp.array([[[1.0, 1.0], [6.5, 6.5]], [[1.2, 6.0], [6.0, 1.5]]])   # [S, Q, 2]
  f = jax.jit(jax.vmap(jax.vmap(lambda o, t: geodesic.distance_field(o, t, CFG), (None, 0)), (0, 0)))
  batched = np.asarray(f(occ, tg))
  single = np.asarray(geodesic.distance_field(occ[1], tg[1, 0], CFG))
  np.testing.assert_allclose(batched[1, 0], single)
  assert batched.shape == (2, 2, CFG.grid_cells, CFG.grid_cells)


def test_distance_at_and_bad_input(occs):
  occ = jnp.asarray(occs[0])
  S = CFG.apartment_size
  target = jnp.array([S * 0.8, S * 0.3])
  field = geodesic.distance_field(occ, target, CFG)
  at = jax.jit(lambda f, p: geodesic.distance_at(f, p, CFG))
  # At a cell centre, bilinear returns that cell's value.
  c = np.asarray(geodesic.cell_centres(CFG))[40, 60]
  np.testing.assert_allclose(float(at(field, jnp.asarray(c))), float(field[40, 60]), atol=1e-5)
  # Straight line inside one room: geodesic ~ Euclidean (chamfer error < 3%).
  p = target + jnp.array([0.0, 2.0])
  assert abs(float(at(field, p)) - 2.0) < 0.06
  # Pressed against a wall (inside the inflation band): finite, and from this side only.
  wall_side = jnp.array([S / 2 + 0.2, 1.0])          # right of the interior wall
  other = jnp.array([S / 2 - 0.2, 1.0])
  dw, do = float(at(field, wall_side)), float(at(field, other))
  assert np.isfinite(dw) and np.isfinite(do) and do > dw + 2.0, (dw, do)
  # Bad input: NaN or far outside -> +inf.
  assert np.isinf(float(at(field, jnp.array([np.nan, 1.0]))))
  assert np.isinf(float(at(field, jnp.array([-5.0, 1.0]))))
  nan_field = geodesic.distance_field(occ, jnp.array([np.nan, 0.0]), CFG)
  assert np.all(np.isinf(np.asarray(nan_field)))


def test_trace_path_descends_to_target(occs):
  occ = jnp.asarray(occs[0])
  S = CFG.apartment_size
  target = jnp.array([S * 0.8, S * 0.3])
  field = geodesic.distance_field(occ, target, CFG)
  start = jnp.array([S * 0.2, S * 0.8])
  path, n = jax.jit(lambda f, s: geodesic.trace_path(f, s, CFG, 4 * CFG.grid_cells))(field, start)
  path, n = np.asarray(path), int(n)
  assert np.linalg.norm(path[n - 1] - np.asarray(target)) < 2 * CFG.grid_res
  vals = np.asarray(jax.jit(jax.vmap(lambda p: geodesic.distance_at(field, p, CFG)))(jnp.asarray(path[:n])))
  assert np.all(np.diff(vals) < 0)
  length = np.sum(np.linalg.norm(np.diff(path[:n], axis=0), axis=1))
  np.testing.assert_allclose(length, vals[0] - vals[-1], rtol=1e-4)
  # The path crosses the interior wall only through the door gap.
  cross = np.nonzero(np.diff(np.sign(path[:n, 0] - S / 2)))[0]
  assert len(cross) == 1 and abs(path[cross[0], 1] - S / 2) < CFG.door_width / 2


def test_reach_extension_keeps_free_values_and_walls(scenes, occs):
  sc, occ = scenes[0], jnp.asarray(occs[0])
  S = CFG.apartment_size
  target = jnp.array([S * 0.8, S * 0.3])
  reach = geodesic.reach_grid(sc, CFG)
  f = jax.jit(lambda o, t, r: geodesic.distance_field(o, t, CFG, reach_YX=r))
  base = np.asarray(geodesic.distance_field(occ, target, CFG))
  ext = np.asarray(f(occ, target, reach))
  free = ~np.asarray(occ)
  np.testing.assert_array_equal(ext[free], base[free])                 # free cells unchanged
  soft = np.asarray(reach) & ~free
  assert np.isfinite(ext[soft]).mean() > 0.99                          # the margin band is filled
  assert np.all(np.isinf(ext[~np.asarray(reach)]))                    # the cores stay blocked
  # No leak through the interior wall: just left of it is still the long way round.
  iy, ix_l, ix_r = int(1.0 / CFG.grid_res), int((S / 2 - 0.22) / CFG.grid_res), int((S / 2 + 0.22) / CFG.grid_res)
  assert ext[iy, ix_l] > ext[iy, ix_r] + 2.0
