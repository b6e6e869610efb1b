"""The oracle: the primitive that most reduces geodesic distance to the next waypoint.

Axis legend: Wp waypoint slots, Y/X grid rows/columns (N each), A candidate headings
(360 / turn_deg of them, absolute, yaw + a * turn), S samples along a forward move.

Decision, per state (pose, next unreached waypoint index):
  1. Advance the index past every waypoint already reached: within cfg.waypoint_radius
     of it (geodesic), or already geodesically nearer the goal than the waypoint is
     (the learner overtook it, so going back would not be on any shortest path).
  2. STOP when the goal is within min(cfg.expert_stop_radius, success_radius / 2), well
     inside the success radius, or within 0.8 * success_radius when no move gets closer.
  3. Score every reachable heading yaw + a*turn by the field of the current waypoint at
     the point one forward move away; a move whose straight segment crosses an
     occupied cell is penalised (BLOCK_COST; ten times more if it reaches a cell the
     field cannot enter), so a base stuck against a wall turns toward the steepest free
     descent. FORWARD when the current heading scores within
     TIE_M of the best (and is free, or everything is blocked), else turn the shorter
     way toward the best heading. The best heading of a fixed position does not change
     while turning in place, so turns never oscillate.
Pure JAX, vmappable over worlds; fields come from `waypoint_fields`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from sim import geodesic
from sim.config import FORWARD, LEFT, RIGHT, STOP, SimConfig

BLOCK_COST = 100.0   # metres added to the score of a forward move into an obstacle
TIE_M = 0.005        # metres: prefer FORWARD when within this of the best heading
_SAMPLES = 5         # points checked along a forward move (every 5 cm at 0.25 m)


def waypoint_fields(occ_YX: jax.Array, waypoints_W2: jax.Array, cfg: SimConfig,
                    reach_YX: jax.Array | None = None) -> jax.Array:
  """f32[Wp,Y,X]: geodesic field to each waypoint slot (unused slots repeat the goal).

  Pass reach_YX = geodesic.reach_grid(scene, cfg) so the fields stay finite where a
  learner wedged the robot into a pocket narrower than the inflation (recommended)."""
  return jax.vmap(lambda t: geodesic.distance_field(occ_YX, t, cfg, reach_YX=reach_YX))(waypoints_W2)


def advance_waypoint(fields_WYX, waypoints_W2, n_waypoints, xy, wp_idx, cfg: SimConfig):
  """Next unreached waypoint index i32 (in [0, n_waypoints-1]) after step 1 above."""
  wp_count = waypoints_W2.shape[0]
  goal_f = fields_WYX[jnp.maximum(n_waypoints - 1, 0)]
  d_goal = geodesic.distance_at(goal_f, xy, cfg)
  wp_goal = jax.vmap(lambda p: geodesic.distance_at(goal_f, p, cfg))(waypoints_W2)   # [Wp]
  idx = jnp.clip(wp_idx, 0, jnp.maximum(n_waypoints - 1, 0))

  def body(_, i):
    d_wp = geodesic.distance_at(fields_WYX[i], xy, cfg)
    reached = (d_wp < cfg.waypoint_radius) | (d_goal < wp_goal[i])
    return jnp.where(reached & (i < n_waypoints - 1), i + 1, i)

  return jax.lax.fori_loop(0, wp_count, body, idx)


def _heading_scores(field_YX, occ_YX, xy, yaw, cfg: SimConfig):
  """f32[A] score of moving forward along yaw + a*turn; bool[A] whether that move is blocked."""
  n_a = int(round(360.0 / cfg.turn_deg))
  ang = yaw + jnp.arange(n_a) * jnp.deg2rad(cfg.turn_deg)                  # [A]
  u_A2 = jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
  frac = jnp.arange(1, _SAMPLES + 1) / _SAMPLES                           # [S]
  pts_AS2 = xy + cfg.forward_m * frac[None, :, None] * u_A2[:, None]
  flat = pts_AS2.reshape(-1, 2)
  occ_AS = geodesic.occupied_at(occ_YX, flat, cfg).reshape(n_a, _SAMPLES)
  # Cells the field cannot enter at all (+inf: obstacle cores when the fields were built
  # with reach_YX) block harder than the inflation band, so a robot wedged inside the
  # band moves along or out of it rather than pushing into the obstacle.
  field_inf = ~jnp.isfinite(geodesic.field_at_cells(field_YX, flat, cfg)).reshape(n_a, _SAMPLES)
  blocked = occ_AS.any(-1)
  d_end = jax.vmap(lambda p: geodesic.distance_at(field_YX, p, cfg))(pts_AS2[:, -1])
  penalty = BLOCK_COST * (blocked.astype(jnp.float32) + 10.0 * field_inf.any(-1))
  return d_end + penalty, blocked


def expert_action(fields_WYX: jax.Array, occ_YX: jax.Array, waypoints_W2: jax.Array,
                  n_waypoints: jax.Array, pose: jax.Array, wp_idx: jax.Array,
                  cfg: SimConfig) -> tuple[jax.Array, jax.Array]:
  """Oracle primitive for one world -> (primitive i32 in {STOP, FORWARD, LEFT, RIGHT},
  new wp_idx i32).

  fields_WYX f32[Wp,Y,X] from `waypoint_fields`; occ_YX bool[Y,X] the same occupancy
  grid; waypoints_W2 f32[Wp,2]; n_waypoints i32 (>= 1, the last one is the goal);
  pose f32[3] (x, y, yaw); wp_idx i32 the next unreached waypoint.
  Bad input: a non-finite pose gives STOP and leaves wp_idx unchanged; a pose from which
  the goal is unreachable (all scores inf) also gives STOP.
  """
  pose = jnp.asarray(pose, jnp.float32)
  ok = jnp.all(jnp.isfinite(pose))
  safe = jnp.where(ok, pose, 0.0)
  xy, yaw = safe[:2], safe[2]
  idx = advance_waypoint(fields_WYX, waypoints_W2, n_waypoints, xy, wp_idx, cfg)
  goal_f = fields_WYX[jnp.maximum(n_waypoints - 1, 0)]
  d_goal = geodesic.distance_at(goal_f, xy, cfg)
  at_goal = d_goal < min(cfg.expert_stop_radius, 0.5 * cfg.success_radius)
  score, blocked = _heading_scores(fields_WYX[idx], occ_YX, xy, yaw, cfg)
  best = jnp.argmin(score)
  forward = (score[0] <= score[best] + TIE_M) | (best == 0)
  n_a = score.shape[0]
  turn = jnp.where(best <= n_a // 2, LEFT, RIGHT)     # ang increases counter-clockwise
  act = jnp.where(forward, FORWARD, turn)
  # Near the goal with no move that gets closer (an obstacle in the way): stop here,
  # still well inside the success radius, rather than turn in place until the step cap.
  stuck_near = (d_goal < 0.8 * cfg.success_radius) & (score[best] >= d_goal)
  act = jnp.where(at_goal | stuck_near | ~jnp.isfinite(score[best]) | ~ok, STOP, act)
  return act.astype(jnp.int32), jnp.where(ok, idx, wp_idx).astype(jnp.int32)



def run_expert(move_fn, fields_WYX, occ_YX, start, waypoints_W2, n_waypoints, cfg: SimConfig,
               max_steps: int | None = None):
  """Expert rollout of one world under lax.scan (oracle trajectories, expert tests).

  move_fn(pose f32[3], primitive i32) -> pose f32[3] is the world's dynamics (e.g.
  `functools.partial(sim.env.move, scene, cfg=cfg, mx=mx)`). Returns a dict: track
  f32[T+1,2] positions (start first; frozen after STOP), actions i32[T] (STOP repeated
  after the end), length i32 valid track rows, stopped bool, poses f32[T+1,3];
  T = max_steps (default cfg.max_steps).
  """
  T = cfg.max_steps if max_steps is None else max_steps

  def body(c, _):
    pose, idx, done = c
    act, idx2 = expert_action(fields_WYX, occ_YX, waypoints_W2, n_waypoints, pose, idx, cfg)
    act = jnp.where(done, STOP, act)
    new = jnp.where(done | (act == STOP), pose, move_fn(pose, act))
    return (new, jnp.where(done, idx, idx2), done | (act == STOP)), (new, act, done)

  start = jnp.asarray(start, jnp.float32)
  (_, _, done), (poses, acts, was_done) = jax.lax.scan(
      body, (start, jnp.int32(0), jnp.array(False)), None, length=T)
  poses = jnp.concatenate([start[None], poses], 0)
  moves = jnp.sum((~was_done & (acts != STOP)).astype(jnp.int32))
  return dict(track=poses[:, :2], poses=poses, actions=acts, length=moves + 1, stopped=done)
