"""Episodes and splits: start, goal, reference waypoints, all sampled on device.

Axis legend: Wp waypoint slots (cfg.max_waypoints), N grid cells per side, P = N*N
cells, K traced path points, R rooms, D doors, O object slots, G geoms.

An episode starts in one room and ends near a landmark object (its goal object) in
another room. The reference path is the geodesic from start to goal traced over the
grid; its waypoints are, in path order, the centres of the doorways it crosses and the
points where it passes closest to other furniture within LANDMARK_RADIUS ("landmarks
passed"), then the goal. Waypoints lie on (doors: beside) the shortest path, so an
expert that visits them in order stays near-optimal. Unreachable or too short picks
are redrawn under a bounded lax.while_loop; an episode that never validates carries
valid=False (fixed shapes throughout).

Splits by scene seed (scene pools never overlap; episode streams never overlap):
  train           scenes of pool 0, episode stream 0
  val_seen        scenes of pool 0 (the train scenes), episode stream 1
  val_unseen      scenes of pool 1, never in train, episode stream 2, R2R-style text
  val_unseen_rxr  scenes of pool 1, episode stream 3, RxR-style text
  objectnav       scenes of pool 2, episode stream 4, "Search for {object}..." text
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from sim import geodesic
from sim.config import SimConfig
from sim.scenes import Scene, sample_scene

SPLITS = ('train', 'val_seen', 'val_unseen', 'val_unseen_rxr', 'objectnav')
SCENE_POOL = {'train': 0, 'val_seen': 0, 'val_unseen': 1, 'val_unseen_rxr': 1, 'objectnav': 2}
WP_DOOR, WP_LANDMARK, WP_GOAL, WP_NONE = 0, 1, 2, -1
GOAL_NEAR = 0.8          # metres: goal cell within this of the goal object's footprint
LANDMARK_RADIUS = 1.0    # metres: furniture this close to the path counts as passed
MIN_GEODESIC = 2.0       # metres: shortest accepted start -> goal geodesic
_BIG = 1 << 20


class Episode(NamedTuple):
  """One episode (a batch has a leading axis on every field).

  start f32[3] (x, y, yaw); goal f32[2]; waypoints f32[Wp,2] (slot n_waypoints-1 is the
  goal, later slots repeat it); n_waypoints i32; wp_kind i32[Wp] (WP_DOOR / WP_LANDMARK /
  WP_GOAL / WP_NONE); wp_ref i32[Wp] (door or object slot, -1); geodesic f32 start->goal
  metres; goal_object i32 slot; goal_category i32; start_room i32; goal_room i32;
  scene_id i32 (index in the split's scene pool); split i32 (index in SPLITS);
  seed i32 (instruction / QA seed); valid bool.
  """
  start: jax.Array
  goal: jax.Array
  waypoints: jax.Array
  n_waypoints: jax.Array
  wp_kind: jax.Array
  wp_ref: jax.Array
  geodesic: jax.Array
  goal_object: jax.Array
  goal_category: jax.Array
  start_room: jax.Array
  goal_room: jax.Array
  scene_id: jax.Array
  split: jax.Array
  seed: jax.Array
  valid: jax.Array


def split_id(split) -> int | jax.Array:
  """Index of a split in SPLITS: a name or a Python int is checked; a traced id passes."""
  if isinstance(split, str):
    if split not in SCENE_POOL:
      raise ValueError(f'unknown split {split!r}; expected one of {SPLITS}')
    return SPLITS.index(split)
  if isinstance(split, int) and not 0 <= split < len(SPLITS):
    raise ValueError(f'split id {split} out of range [0, {len(SPLITS)})')
  return split


def num_scenes(split, cfg: SimConfig):
  """Size of the split's scene pool (i32; split may be a name, an int or traced)."""
  pools = jnp.array([SCENE_POOL[s] for s in SPLITS])
  sizes = jnp.array([cfg.num_train_scenes, cfg.num_val_unseen_scenes, cfg.num_objectnav_scenes])
  return sizes[pools[split_id(split)]]


def split_keys(split, index, cfg: SimConfig, seed: int = 0):
  """(scene_key, episode_key, scene_id i32) for episode `index` of a split.

  Deterministic in (seed, split, index); split (name or id) and index may be traced, so
  one compiled sampler serves every split. Scene keys depend only on (seed, pool,
  scene_id): val_seen reuses the train scenes, val_unseen and val_unseen_rxr share
  pool 1, which train never draws from; episode keys depend on (seed, split, index).
  """
  sid = jnp.asarray(split_id(split), jnp.int32)
  pool = jnp.array([SCENE_POOL[s] for s in SPLITS])[sid]
  index = jnp.asarray(index, jnp.int32)
  scene_id = index % num_scenes(sid, cfg)
  root = jax.random.PRNGKey(seed)
  scene_key = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(root, 0), pool), scene_id)
  ep_key = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(root, 1), sid), index)
  return scene_key, ep_key, scene_id


def room_of(scene: Scene, xy_P2: jax.Array) -> jax.Array:
  """i32[P]: first enabled room whose box holds each point, -1 for none."""
  b = scene.room_box
  inside = (scene.room_enabled[None] & (xy_P2[:, None, 0] >= b[None, :, 0])
            & (xy_P2[:, None, 0] <= b[None, :, 2]) & (xy_P2[:, None, 1] >= b[None, :, 1])
            & (xy_P2[:, None, 1] <= b[None, :, 3]))
  return jnp.where(inside.any(-1), jnp.argmax(inside, -1), -1).astype(jnp.int32)


def _object_distances(scene: Scene, cfg: SimConfig) -> jax.Array:
  """f32[P,O] footprint distance from every cell centre to every furniture slot."""
  n = cfg.grid_cells
  xy = geodesic.cell_centres(cfg).reshape(n * n, 2)
  d_PG = geodesic.geom_distances(scene, xy)
  nf = cfg.max_rooms + cfg.max_walls
  return jnp.min(d_PG[:, nf:].reshape(n * n, cfg.max_objects, cfg.geoms_per_object), -1)


def _choice(key, mask):
  """Uniform index among True entries of a flat mask (index 0 when none)."""
  return jax.random.categorical(key, jnp.where(mask, 0.0, -jnp.inf)).astype(jnp.int32)


def reference_waypoints(scene: Scene, path_K2, n_path, d_PO, goal, goal_object, cfg: SimConfig):
  """Waypoints from a traced path: (waypoints f32[Wp,2], n i32, kind i32[Wp], ref i32[Wp]).

  Doors crossed (room changes along the path, matched to the nearest door joining the
  two rooms) come first in priority, then passed landmarks; at most Wp-1 are kept and
  put in path order, then the goal.
  """
  K, Wp, n = path_K2.shape[0], cfg.max_waypoints, cfg.grid_cells
  D, O = scene.door_pos.shape[0], scene.obj_pos.shape[0]
  k = jnp.arange(K)
  live = k < n_path
  r = room_of(scene, path_K2)
  def fill(last, rk):
    cur = jnp.where(rk >= 0, rk, last)
    return cur, cur
  _, rf = jax.lax.scan(fill, r[0], r)
  prev = jnp.concatenate([rf[:1], rf[:-1]])
  trans = live & (k > 0) & (rf != prev) & (rf >= 0) & (prev >= 0)
  dr = scene.door_rooms
  pair = (((dr[None, :, 0] == prev[:, None]) & (dr[None, :, 1] == rf[:, None]))
          | ((dr[None, :, 1] == prev[:, None]) & (dr[None, :, 0] == rf[:, None])))
  match = trans[:, None] & scene.door_enabled[None] & pair                       # [K,D]
  cost = jnp.where(match, jnp.linalg.norm(path_K2[:, None] - scene.door_pos[None], axis=-1), jnp.inf)
  best = jnp.argmin(cost, -1)
  hit = match.any(-1)[:, None] & (best[:, None] == jnp.arange(D)[None])          # [K,D]
  door_k = jnp.min(jnp.where(hit, k[:, None], _BIG), 0)                          # [D]
  cells = jnp.clip(jnp.floor(path_K2 / cfg.grid_res).astype(jnp.int32), 0, n - 1)
  d_KO = jnp.where(live[:, None], d_PO[cells[:, 1] * n + cells[:, 0]], jnp.inf)
  obj_k = jnp.argmin(d_KO, 0)                                                    # [O]
  passed = (scene.obj_enabled & (jnp.arange(O) != goal_object) & (jnp.min(d_KO, 0) <= LANDMARK_RADIUS)
            & (obj_k > 0) & (obj_k < n_path - 1))
  ev_k = jnp.concatenate([door_k, jnp.where(passed, obj_k, _BIG)])               # [D+O]
  ev_ok = ev_k < _BIG
  ev_door = jnp.arange(D + O) < D
  ev_ref = jnp.concatenate([jnp.arange(D), jnp.arange(O)]).astype(jnp.int32)
  ev_xy = jnp.concatenate([scene.door_pos, path_K2[obj_k]])
  prio = jnp.where(ev_ok, jnp.where(ev_door, 0, _BIG) + ev_k, 4 * _BIG)
  take = jnp.argsort(prio)[:Wp - 1]
  take_ok = ev_ok[take]
  take = take[jnp.argsort(jnp.where(take_ok, ev_k[take], 4 * _BIG))]             # path order
  n_ev = jnp.sum(take_ok.astype(jnp.int32))
  slot = jnp.arange(Wp)
  ev_slot = jnp.concatenate([take, take[:1]])
  is_ev = slot < n_ev
  wp = jnp.where(is_ev[:, None], ev_xy[ev_slot], goal[None])
  kind = jnp.where(is_ev, jnp.where(ev_door[ev_slot], WP_DOOR, WP_LANDMARK),
                   jnp.where(slot == n_ev, WP_GOAL, WP_NONE)).astype(jnp.int32)
  ref = jnp.where(is_ev, ev_ref[ev_slot], jnp.where(slot == n_ev, goal_object, -1)).astype(jnp.int32)
  return wp, n_ev + 1, kind, ref


def max_geodesic(cfg: SimConfig) -> float:
  """The longest start-goal geodesic an episode may have: room for turns within the step cap."""
  return 0.4 * cfg.max_steps * cfg.forward_m


def sample_episode(key: jax.Array, scene: Scene, cfg: SimConfig, split: int = 0,
                   scene_id=0, max_attempts: int = 8, max_geo=None) -> Episode:
  """One episode in one scene, on device; vmap over (key, scene) for a batch.

  Goal object: uniform over enabled objects whose category is unique in the scene (any
  enabled object if none is); goal: a free cell in the object's room within GOAL_NEAR
  of it. Start: a free cell in another room (the same room only in a one-room scene),
  uniform yaw. Valid when the start is reachable with MIN_GEODESIC <= geodesic <=
  0.4 * max_steps * forward_m (room for turns within the step cap; `max_geo`, when given,
  is that bound as a traced value, so callers share one compile across step caps).
  """
  n = cfg.grid_cells
  occ = geodesic.occupancy_grid(scene, cfg)
  free = ~occ.reshape(-1)
  xy_P = geodesic.cell_centres(cfg).reshape(n * n, 2)
  cell_room = room_of(scene, xy_P)
  d_PO = _object_distances(scene, cfg)
  same_cat = scene.obj_category[:, None] == scene.obj_category[None, :]
  n_same = jnp.sum(same_cat & scene.obj_enabled[None, :], -1)
  unique = scene.obj_enabled & (n_same == 1)
  goal_ok = jnp.where(unique.any(), unique, scene.obj_enabled)
  K = 4 * n
  max_geo = max_geodesic(cfg) if max_geo is None else max_geo

  def attempt(k):
    k_obj, k_goal, k_room, k_start, k_yaw, k_seed = jax.random.split(k, 6)
    obj = _choice(k_obj, goal_ok)
    g_room = scene.obj_room[obj]
    goal_cells = free & (cell_room == g_room) & (d_PO[:, obj] <= GOAL_NEAR)
    goal = xy_P[_choice(k_goal, goal_cells)]
    others = scene.room_enabled & (jnp.arange(cfg.max_rooms) != g_room)
    s_room = _choice(k_room, jnp.where(others.any(), others, scene.room_enabled))
    start_cells = free & (cell_room == s_room)
    start_xy = xy_P[_choice(k_start, start_cells)]
    yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)
    field = geodesic.distance_field(occ, goal, cfg)
    d0 = geodesic.distance_at(field, start_xy, cfg)
    path, n_path = geodesic.trace_path(field, start_xy, cfg, K)
    wp, n_wp, kind, ref = reference_waypoints(scene, path, n_path, d_PO, goal, obj, cfg)
    valid = (goal_cells.any() & start_cells.any() & jnp.isfinite(d0) & (d0 >= MIN_GEODESIC)
             & (d0 <= max_geo) & (n_path < K) & goal_ok.any())
    return Episode(
        start=jnp.concatenate([start_xy, yaw[None]]), goal=goal, waypoints=wp,
        n_waypoints=n_wp.astype(jnp.int32), wp_kind=kind, wp_ref=ref,
        geodesic=jnp.where(jnp.isfinite(d0), d0, -1.0).astype(jnp.float32),
        goal_object=obj, goal_category=scene.obj_category[obj].astype(jnp.int32),
        start_room=s_room, goal_room=g_room.astype(jnp.int32),
        scene_id=jnp.asarray(scene_id, jnp.int32), split=jnp.asarray(split, jnp.int32),
        seed=jax.random.randint(k_seed, (), 0, 2 ** 31 - 1, dtype=jnp.int32), valid=valid)

  def cond(c):
    i, ep = c
    return (~ep.valid) & (i < max_attempts)

  def body(c):
    i, _ = c
    return i + 1, attempt(jax.random.fold_in(key, i))

  # Start from an all-zero invalid episode, so `attempt` is traced (and compiled) once.
  blank = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(attempt, key))
  _, ep = jax.lax.while_loop(cond, body, (jnp.array(0), blank))
  return ep


def make_episode(split, index, cfg: SimConfig, seed: int = 0, max_geo=None):
  """(scene, episode) for episode `index` of a split: the one deterministic entry point.

  Same (split, index, seed) -> same scene, episode and (through episode.seed) the same
  instruction. jit/vmap over index (and split id) for batches.
  """
  sid = split_id(split)
  scene_key, ep_key, scene_id = split_keys(sid, index, cfg, seed)
  scene = sample_scene(scene_key, cfg)
  return scene, sample_episode(ep_key, scene, cfg, split=sid, scene_id=scene_id, max_geo=max_geo)
