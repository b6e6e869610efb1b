"""VLN-CE metrics on hand-worked trajectories."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sim import metrics
from sim.config import get_sim_config

CFG = get_sim_config('tiny')
T = 8   # one trajectory capacity for every hand-worked case: one compile
EM = jax.jit(metrics.episode_metrics, static_argnames=('success_radius', 'dtw_threshold'))


def np_dtw(p, r):
  """Reference DTW: the textbook O(n m) dynamic programme."""
  n, m = len(p), len(r)
  d = np.full((n + 1, m + 1), np.inf)
  d[0, 0] = 0.0
  for i in range(1, n + 1):
    for j in range(1, m + 1):
      c = np.linalg.norm(p[i - 1] - r[j - 1])
      d[i, j] = c + min(d[i - 1, j], d[i, j - 1], d[i - 1, j - 1])
  return d[n, m]


def pad(a, T):
  a = np.asarray(a, np.float32)
  return jnp.asarray(np.concatenate([a, np.repeat(a[-1:], T - len(a), 0)]))


def test_hand_worked_straight_line_success():
  """Agent walks 0 -> 3 m along x in 1 m steps and stops 1 m short of a goal at x = 4."""
  xy = pad([[0, 0], [1, 0], [2, 0], [3, 0]], T)
  geo = pad([4.0, 3.0, 2.0, 1.0], T)          # geodesic = straight line here
  ref = pad([[0, 0], [1, 0], [2, 0], [3, 0], [4, 0]], T)
  m = EM(xy, geo, 4, True, 4.0, ref, 5, success_radius=1.0)
  assert float(m['tl']) == pytest.approx(3.0)
  assert float(m['ne']) == pytest.approx(1.0)
  assert float(m['success']) == 1.0 and float(m['oracle_success']) == 1.0
  assert float(m['spl']) == pytest.approx(4.0 / max(4.0, 3.0))       # = 1
  # DTW by hand: agent points pair with ref 0..3 at cost 0; ref point (4,0) pairs with
  # the last agent point (3,0) at cost 1 -> DTW = 1, nDTW = exp(-1 / (5 * 3)).
  assert float(m['ndtw']) == pytest.approx(math.exp(-1 / 15), rel=1e-6)
  assert float(m['sdtw']) == pytest.approx(math.exp(-1 / 15), rel=1e-6)


def test_hand_worked_detour_and_failures():
  """Detour: up 1, right 2, down 1 (TL 4) to a goal 2 m away, success; then variants."""
  xy = pad([[0, 0], [0, 1], [1, 1], [2, 1], [2, 0]], T)
  geo = pad([2.0, math.sqrt(5), math.sqrt(2), 1.0, 0.0], T)
  ref = pad([[0, 0], [1, 0], [2, 0]], T)
  m = EM(xy, geo, 5, True, 2.0, ref, 3, success_radius=1.0)
  assert float(m['tl']) == pytest.approx(4.0)
  assert float(m['spl']) == pytest.approx(2.0 / 4.0)
  # DTW: (0,0)-(0,0) 0; (0,1)-(0,0) 1; (1,1)-(1,0) 1; (2,1)-(2,0) 1; (2,0)-(2,0) 0 -> 3.
  assert float(m['ndtw']) == pytest.approx(math.exp(-3 / (3 * 3.0)), rel=1e-6)
  # No STOP: not a success even at the goal; oracle success still holds.
  m2 = EM(xy, geo, 5, False, 2.0, ref, 3, success_radius=1.0)
  assert float(m2['success']) == 0 and float(m2['spl']) == 0 and float(m2['sdtw']) == 0
  assert float(m2['oracle_success']) == 1
  # Stop at the third point (NE sqrt(2) > 1 m fails; within 3 m succeeds).
  m3 = EM(xy, geo, 3, True, 2.0, ref, 3, success_radius=1.0)
  assert float(m3['success']) == 0 and float(m3['ne']) == pytest.approx(math.sqrt(2))
  assert float(m3['oracle_success']) == 0
  m4 = EM(xy, geo, 3, True, 2.0, ref, 3, success_radius=3.0)
  assert float(m4['success']) == 1 and float(m4['spl']) == pytest.approx(2.0 / 2.0)
  # Entries past `length` never count, whatever they hold.
  xy_bad = xy.at[4:].set(100.0)
  m5 = EM(xy_bad, geo, 3, True, 2.0, ref, 3, success_radius=3.0)
  assert float(m5['tl']) == pytest.approx(2.0)


DTW = jax.jit(metrics.dtw)


def test_dtw_matches_reference_dp():
  rng = np.random.default_rng(0)
  for n, m in [(1, 1), (1, 5), (7, 3), (12, 12), (20, 9)]:
    p = rng.normal(size=(n, 2)).astype(np.float32)
    r = rng.normal(size=(m, 2)).astype(np.float32)
    got = DTW(pad(p, 24), n, pad(r, 16), m)
    assert float(got) == pytest.approx(np_dtw(p, r), rel=1e-5, abs=1e-5)


def test_reference_path_resampling():
  ref, n = jax.jit(metrics.reference_path, static_argnums=(3, 4))(
      jnp.array([0.0, 0.0]), jnp.array([[1.0, 0.0], [1.0, 0.5], [1.0, 0.5]]), 2, 0.25, 16)
  ref, n = np.asarray(ref), int(n)
  assert n == 7     # 1.5 m every 0.25 m -> 6 steps, 7 points
  np.testing.assert_allclose(ref[:n], [[0, 0], [.25, 0], [.5, 0], [.75, 0], [1, 0], [1, .25],
                                       [1, .5]], atol=1e-6)
  np.testing.assert_allclose(ref[n:], np.repeat([[1.0, 0.5]], 16 - n, 0))


def test_nan_trajectory_is_invalid_and_aggregate():
  xy = pad([[0, 0], [np.nan, 1], [1, 1]], T)
  geo = pad([2.0, 1.0, 0.5], T)
  ref = pad([[0, 0], [1, 1]], T)
  bad = EM(xy, geo, 3, True, 2.0, ref, 2)
  assert not bool(bad['valid']) and float(bad['success']) == 0 and math.isnan(float(bad['ne']))
  good = EM(pad([[0, 0], [1, 0]], T), pad([1.0, 0.2], T), 2, True, 1.0, ref, 2)
  batch = jax.tree.map(lambda *x: jnp.stack(x), good, bad)
  agg = metrics.aggregate(batch)
  assert agg['episodes'] == 2 and agg['invalid'] == 1
  assert agg['success'] == pytest.approx(0.5) and agg['tl'] == pytest.approx(1.0)


def test_trajectory_metrics_vmaps_with_field():
  """With an analytic field (Euclidean to the goal) the geodesic path agrees by hand."""
  n = CFG.grid_cells
  c = (np.arange(n) + 0.5) * CFG.grid_res
  goal = np.array([3.95, 2.05], np.float32)
  field = np.hypot(*np.meshgrid(c - goal[0], c - goal[1])).astype(np.float32)
  xy = pad([[1.05, 2.05], [2.05, 2.05], [3.05, 2.05]], 5)   # cell centres: exact lookups
  wp = jnp.asarray(np.repeat(goal[None], CFG.max_waypoints, 0))
  f = jax.jit(jax.vmap(lambda x, r: metrics.trajectory_metrics(
      jnp.asarray(field), x, 3, True, x[0], wp, 1, 3.0, CFG, success_radius=r), (0, None)),
      static_argnums=1)
  m = f(jnp.stack([xy, xy]), 1.0)
  np.testing.assert_allclose(np.asarray(m['ne']), [0.9, 0.9], atol=1e-4)
  np.testing.assert_allclose(np.asarray(m['spl']), [1.0, 1.0], atol=1e-6)
  r3 = f(jnp.stack([xy]), 0.5)
  assert float(r3['success'][0]) == 0.0


def test_batch_metrics_and_report():
  n = CFG.grid_cells
  c = (np.arange(n) + 0.5) * CFG.grid_res
  goal = np.array([3.95, 2.05], np.float32)
  field = jnp.asarray(np.hypot(*np.meshgrid(c - goal[0], c - goal[1])).astype(np.float32))
  xy = pad([[1.05, 2.05], [2.05, 2.05], [3.05, 2.05]], 5)
  wp = jnp.asarray(np.repeat(goal[None], CFG.max_waypoints, 0))
  B = 2
  out = jax.jit(lambda f, x: metrics.batch_metrics(
      jnp.stack([f] * B), jnp.stack([x] * B), jnp.array([3, 2]), jnp.array([True, True]),
      jnp.stack([x[0]] * B), jnp.stack([wp] * B), jnp.array([1, 1]), jnp.array([2.9, 2.9]), CFG))(field, xy)
  np.testing.assert_allclose(np.asarray(out[1.0]['success']), [1.0, 0.0])   # NE 0.9 / 1.9
  np.testing.assert_allclose(np.asarray(out[3.0]['success']), [1.0, 1.0])
  text = metrics.format_report(out)
  assert 'r=1.0 m' in text and 'SR 50.0' in text and 'SR 100.0' in text


def test_ne_without_a_finite_geodesic_falls_back_to_the_straight_line():
  """The base ends where the grid has no finite geodesic (wedged in a closed pocket): with
  the goal given, NE is the straight-line distance (a lower bound), not +inf; OS/SR use the
  geodesics as before (not reached, not successful)."""
  xy = pad([[0, 0], [1, 0], [2, 0]], T)
  geo = pad([4.0, 3.0, np.inf], T)
  ref = pad([[0, 0], [4, 0]], T)
  m = EM(xy, geo, 3, True, 4.0, ref, 2, success_radius=1.0, goal_xy=jnp.asarray([5.0, 4.0]))
  assert float(m['ne']) == pytest.approx(5.0)           # |(2,0) - (5,4)|
  assert float(m['success']) == 0.0 and float(m['oracle_success']) == 0.0
  assert math.isinf(float(EM(xy, geo, 3, True, 4.0, ref, 2, success_radius=1.0)['ne']))
  near = EM(xy, geo, 3, True, 4.0, ref, 2, success_radius=1.0, goal_xy=jnp.asarray([2.5, 0.0]))
  assert float(near['ne']) == pytest.approx(0.5) and float(near['success']) == 0.0  # behind a wall


def test_wilson_interval():
  """Against hand-worked values (z = 1.96): 0/10 -> [0, 0.2775]; 5/10 -> [0.2366, 0.7634];
  6/500 -> [0.0055, 0.0260] (RESULTS.md's 1.2% row)."""
  assert metrics.wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-4)
  assert metrics.wilson_interval(5, 10) == pytest.approx((0.23659, 0.76341), abs=1e-4)
  assert metrics.wilson_interval(6, 500) == pytest.approx((0.00551, 0.02597), abs=1e-4)
  assert metrics.wilson_interval(10, 10)[1] == pytest.approx(1.0)
  assert all(np.isnan(metrics.wilson_interval(0, 0)))
  with pytest.raises(ValueError, match='k=3, n=2'):
    metrics.wilson_interval(3, 2)
  a = metrics.aggregate(dict(success=np.array([1.0, 0.0, 0.0, 1.0]), oracle_success=np.ones(4), spl=np.ones(4),
                             ndtw=np.ones(4), sdtw=np.ones(4), ne=np.ones(4), tl=np.ones(4),
                             valid=np.ones(4, bool)))
  assert a['success_ci95'] == pytest.approx(list(metrics.wilson_interval(2, 4)))
