"""VLN-CE metrics: SR, OS, SPL, NE, TL, nDTW, SDTW on fixed-capacity trajectories.

Axis legend: T trajectory capacity (positions, start included), L reference capacity,
Wp waypoint slots, B episodes (vmap).

Definitions (VLN-CE, ../shared/NAVID_PAPER.md), with r the success radius:
  TL    sum of step lengths |p_{t+1} - p_t| over the valid positions.
  NE    geodesic distance from the final position to the goal; where the grid gives no
        finite geodesic there (the base wedged in a pocket the inflated grid closes, more
        than geodesic.SNAP_M from free cells) the straight-line distance to the goal
        instead, a lower bound (`goal_xy`; without it such an NE stays +inf). SR and OS
        still need a finite geodesic within r.
  SR    STOP was called and NE <= r.
  OS    the geodesic distance to the goal was <= r at some valid position.
  SPL   SR * d0 / max(d0, TL), d0 the start -> goal geodesic.
  nDTW  exp(-DTW(P, R) / (|R| * d_th)), Euclidean DTW between the positions P and the
        reference R, |R| its number of points, d_th = 3 m (VLN-CE).
  SDTW  SR * nDTW.
The reference R is the polyline start -> waypoints resampled every `ref_step` metres
(VLN-CE's references are dense too), so |R| scales with the path, not with the number
of waypoints. Geodesic distances per position come in precomputed (`geodesic_along`), so
the metrics are exact functions of numbers a test can work by hand.
Bad input: a trajectory with a non-finite position among its valid ones is marked
invalid: SR = OS = SPL = nDTW = SDTW = 0, NE = TL = nan; `aggregate` counts them apart.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from sim import geodesic
from sim.config import SimConfig

DTW_THRESHOLD = 3.0
NAMES = ('success', 'oracle_success', 'spl', 'ne', 'tl', 'ndtw', 'sdtw')


def geodesic_along(field_YX: jax.Array, xy_T2: jax.Array, cfg: SimConfig) -> jax.Array:
  """f32[T] geodesic distance to the field's target at every position."""
  return jax.vmap(lambda p: geodesic.distance_at(field_YX, p, cfg))(xy_T2)


def reference_path(start_xy, waypoints_W2, n_waypoints, ref_step: float, capacity: int):
  """Resample start -> waypoints[:n] every ref_step metres -> (f32[L,2], length i32).

  The last point is the final waypoint; points past `length` repeat it. A path longer
  than (capacity - 1) * ref_step is truncated to capacity points (raise capacity).
  """
  pts = jnp.concatenate([start_xy[None], waypoints_W2], 0)                 # [Wp+1,2]
  live = jnp.arange(pts.shape[0]) <= n_waypoints
  pts = jnp.where(live[:, None], pts, pts[n_waypoints])
  seg = jnp.linalg.norm(pts[1:] - pts[:-1], axis=-1)                         # [Wp]
  cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])
  total = cum[-1]
  n = jnp.minimum(jnp.ceil(total / ref_step).astype(jnp.int32) + 1, capacity)
  s = jnp.minimum(jnp.arange(capacity) * ref_step, total)
  s = jnp.where(jnp.arange(capacity) >= n - 1, total, s)
  i = jnp.clip(jnp.searchsorted(cum, s, side='right') - 1, 0, seg.shape[0] - 1)
  t = jnp.where(seg[i] > 0, (s - cum[i]) / jnp.maximum(seg[i], 1e-9), 0.0)
  out = pts[i] + t[:, None] * (pts[i + 1] - pts[i])
  return out, jnp.maximum(n, 1)


def dtw(p_T2, n_p, r_L2, n_r) -> jax.Array:
  """Euclidean DTW cost between p[:n_p] and r[:n_r] (both >= 1) -> f32[].

  Rows by lax.scan over T; each row's recurrence x_j = c_j + min(a_j, x_{j-1}) is a
  (min, +) affine map, solved by an associative scan over L.
  """
  c_TL = jnp.linalg.norm(p_T2[:, None] - r_L2[None], axis=-1)
  L = r_L2.shape[0]

  def combine(f, g):   # maps x -> min(u, x + c); g after f
    (u1, c1), (u2, c2) = f, g
    return jnp.minimum(u2, u1 + c2), c1 + c2

  def row(prev, c_L):
    diag = jnp.concatenate([jnp.full(1, jnp.inf), prev[:-1]])
    a = jnp.minimum(prev, diag)
    u, _ = jax.lax.associative_scan(combine, (a + c_L, c_L))
    return u, u

  first = jnp.cumsum(c_TL[0])
  _, rows = jax.lax.scan(row, first, c_TL[1:])
  rows = jnp.concatenate([first[None], rows], 0)                          # [T,L]
  return rows[jnp.clip(n_p - 1, 0, p_T2.shape[0] - 1), jnp.clip(n_r - 1, 0, L - 1)]


def episode_metrics(xy_T2: jax.Array, geo_T: jax.Array, length: jax.Array, stopped: jax.Array,
                    d0: jax.Array, ref_L2: jax.Array, ref_len: jax.Array,
                    success_radius: float = 1.0, dtw_threshold: float = DTW_THRESHOLD,
                    goal_xy: jax.Array | None = None) -> dict:
  """Metrics of one episode -> dict of f32[] keyed by NAMES, plus 'valid' bool.

  xy_T2 f32[T,2] positions (start first); geo_T f32[T] geodesic to goal at each;
  length i32 valid positions (>= 1); stopped bool STOP was called (at position
  length-1); d0 f32 start -> goal geodesic; ref_L2 f32[L,2], ref_len i32 reference;
  goal_xy f32[2] (optional): NE's straight-line fallback where geo is +inf. jit/vmap-able.
  """
  T = xy_T2.shape[0]
  n = jnp.clip(length, 1, T)
  live = jnp.arange(T) < n
  valid = jnp.all(jnp.where(live[:, None], jnp.isfinite(xy_T2), True))
  xy = jnp.where(live[:, None] & valid, xy_T2, 0.0)
  step = jnp.linalg.norm(xy[1:] - xy[:-1], axis=-1)
  tl = jnp.sum(jnp.where(live[1:], step, 0.0))
  ne = geo_T[n - 1]
  success = stopped & (ne <= success_radius)   # success needs the geodesic, never the fallback
  if goal_xy is not None:
    ne = jnp.where(jnp.isfinite(ne), ne, jnp.linalg.norm(xy[n - 1] - jnp.asarray(goal_xy, xy.dtype)))
  oracle = jnp.any(live & (geo_T <= success_radius))
  spl = jnp.where(success, d0 / jnp.maximum(jnp.maximum(d0, tl), 1e-9), 0.0)
  cost = dtw(xy, n, ref_L2, ref_len)
  ndtw = jnp.exp(-cost / (jnp.maximum(ref_len, 1) * dtw_threshold))
  f = lambda x: jnp.asarray(x, jnp.float32)
  out = dict(success=f(success), oracle_success=f(oracle), spl=f(spl), ne=f(ne), tl=f(tl),
             ndtw=f(ndtw), sdtw=f(success * ndtw))
  out = {k: jnp.where(valid, v, jnp.nan if k in ('ne', 'tl') else 0.0) for k, v in out.items()}
  out['valid'] = valid
  return out


def trajectory_metrics(field_YX, xy_T2, length, stopped, start_xy, waypoints_W2, n_waypoints,
                       d0, cfg: SimConfig, success_radius: float | None = None,
                       ref_capacity: int | None = None) -> dict:
  """episode_metrics with geodesics from the goal field and the reference from waypoints.

  The reference is resampled every cfg.forward_m (the agent's step), capacity
  ref_capacity (default T). success_radius defaults to cfg.success_radius.
  """
  r = cfg.success_radius if success_radius is None else success_radius
  cap = xy_T2.shape[0] if ref_capacity is None else ref_capacity
  ref, ref_len = reference_path(start_xy, waypoints_W2, n_waypoints, cfg.forward_m, cap)
  geo = geodesic_along(field_YX, jnp.where(jnp.isfinite(xy_T2), xy_T2, -1.0), cfg)
  goal = waypoints_W2[jnp.clip(n_waypoints - 1, 0, waypoints_W2.shape[0] - 1)]
  return episode_metrics(xy_T2, geo, length, stopped, d0, ref, ref_len, r, goal_xy=goal)


def aggregate(per_episode: dict) -> dict:
  """Host-side means over episodes (numpy): SR, OS, SPL, nDTW, SDTW as fractions, NE and
  TL in metres over valid episodes; 'episodes' and 'invalid' counts."""
  m = {k: np.asarray(v) for k, v in per_episode.items()}
  valid = m['valid'].astype(bool)
  out = {k: float(np.mean(m[k])) if m[k].size else float('nan')
         for k in ('success', 'oracle_success', 'spl', 'ndtw', 'sdtw')}
  for k in ('ne', 'tl'):
    out[k] = float(np.mean(m[k][valid])) if valid.any() else float('nan')
  out['episodes'] = int(valid.size)
  out['invalid'] = int((~valid).sum())
  out['success_ci95'] = list(success_interval(m['success']))
  return out


def success_interval(success) -> tuple[float, float]:
  """95% Wilson interval of SR from per-episode success values (1.0 / 0.0)."""
  success = np.asarray(success)
  return wilson_interval(int(np.sum(success > 0.5)), int(success.size))


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
  """Wilson score interval of a success rate k/n (95% by default) as fractions; (nan, nan)
  for n = 0. Unlike the normal approximation it stays inside [0, 1] at k = 0 or k = n."""
  if n < 0 or not 0 <= k <= n:
    raise ValueError(f'need 0 <= k <= n, got k={k}, n={n}')
  if n == 0:
    return float('nan'), float('nan')
  p, z2 = k / n, z * z
  centre = (p + z2 / (2 * n)) / (1 + z2 / n)
  half = z * np.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
  return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def success_by_bins(values, success, edges) -> list[dict]:
  """SR in bins [lo, hi) of a per-episode value (e.g. the start -> goal geodesic): one dict
  per bin with lo, hi (None for an infinite last edge, so it stays valid JSON), the episode
  count, SR and its 95% Wilson interval (both None for an empty bin)."""
  edges = [float(e) for e in edges]
  if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
    raise ValueError(f'bin edges must be >= 2 increasing values, got {edges}')
  v, ok = np.asarray(values, np.float64), np.asarray(success) > 0.5
  out = []
  for lo, hi in zip(edges, edges[1:]):
    sel = (v >= lo) & (v < hi)
    n, k = int(sel.sum()), int((ok & sel).sum())
    out.append(dict(lo=lo, hi=None if np.isinf(hi) else hi, episodes=n, success=k / n if n else None,
                    success_ci95=list(wilson_interval(k, n)) if n else None))
  return out


def batch_metrics(fields_BYX, xy_BT2, length_B, stopped_B, start_B2, waypoints_BW2, n_waypoints_B,
                  d0_B, cfg: SimConfig, radii=(1.0, 3.0)) -> dict:
  """trajectory_metrics vmapped over B episodes for each success radius ->
  {radius: {name: f32[B]}}. The default radii are the project's (1 m) and VLN-CE's (3 m)."""
  out = {}
  for r in radii:
    f = jax.vmap(lambda *a, r=r: trajectory_metrics(*a, cfg, success_radius=r))
    out[r] = f(fields_BYX, xy_BT2, length_B, stopped_B, start_B2, waypoints_BW2, n_waypoints_B, d0_B)
  return out


def format_report(by_radius: dict) -> str:
  """One line per radius in the paper's units: TL, NE (m); OS, SR, SPL, nDTW, SDTW (%)."""
  lines = []
  for r, per in by_radius.items():
    a = aggregate(per)
    lines.append(f'r={r:.1f} m  episodes {a["episodes"]} (invalid {a["invalid"]})  TL {a["tl"]:.2f}  '
                 f'NE {a["ne"]:.2f}  OS {100 * a["oracle_success"]:.1f}  SR {100 * a["success"]:.1f}  '
                 f'SPL {100 * a["spl"]:.1f}  nDTW {100 * a["ndtw"]:.1f}  SDTW {100 * a["sdtw"]:.1f}')
  return '\n'.join(lines)
