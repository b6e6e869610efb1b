"""Hand-made scenes for the navigation tests (not collected: no test_ prefix).

`make_scene` fills the fixed-shape `sim.scenes.Scene` from lists of rooms, wall
segments and furniture; `random_apartment` draws 2x2 / 1x2 room plans with doors and
furniture from a numpy seed, a stand-in for `sim.scenes.sample_scene` where the tests
need many scenes (the real generator replaces it as soon as it exists).
Geom layout: floors [R], walls [W], furniture [O*K] with per-slot types
(box, sphere, capsule, ellipsoid), as the Scene docstring prescribes.
"""
from __future__ import annotations

import numpy as np
import mujoco
import jax.numpy as jnp

from sim.config import SimConfig
from sim.scenes import Scene

BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
SLOT_TYPES = (BOX, SPHERE, CAPSULE, ELLIPSOID)
FAR = -100.0


def make_scene(cfg: SimConfig, rooms, walls, doors, objects) -> Scene:
  """rooms: [(x0,y0,x1,y1,type)], walls: [(x0,y0,x1,y1)] axis-aligned centre lines,
  doors: [(x,y,room_a,room_b)], objects: [(x, y, yaw, category, colour, room, kind, sx, sy)]
  with kind in SLOT_TYPES (one geom per object at slot k = its kind's index)."""
  R, W, O, K, D = cfg.max_rooms, cfg.max_walls, cfg.max_objects, cfg.geoms_per_object, cfg.max_doors
  G = R + W + O * K
  gtype = np.array([BOX] * (R + W) + list(SLOT_TYPES[:K]) * O, np.int32)
  gpos = np.zeros((G, 3), np.float32); gpos[:, 2] = FAR
  gsize = np.full((G, 3), 0.05, np.float32)
  gyaw = np.zeros(G, np.float32)
  grgba = np.ones((G, 4), np.float32)
  gen = np.zeros(G, bool)
  glabel = np.zeros(G, np.int32)
  gobj = np.full(G, -1, np.int32)
  glabel[R:R + W] = 1
  room_box = np.zeros((R, 4), np.float32); room_type = np.zeros(R, np.int32)
  room_en = np.zeros(R, bool)
  for r, (x0, y0, x1, y1, t) in enumerate(rooms):
    room_box[r] = (x0, y0, x1, y1); room_type[r] = t; room_en[r] = True
    gpos[r] = ((x0 + x1) / 2, (y0 + y1) / 2, -0.005)
    gsize[r] = ((x1 - x0) / 2, (y1 - y0) / 2, 0.005); gen[r] = True
  assert len(walls) <= W, (len(walls), W)
  th = cfg.wall_thickness / 2
  for i, (x0, y0, x1, y1) in enumerate(walls):
    g = R + i
    gpos[g] = ((x0 + x1) / 2, (y0 + y1) / 2, cfg.wall_height / 2)
    gsize[g] = (abs(x1 - x0) / 2 + th, abs(y1 - y0) / 2 + th, cfg.wall_height / 2)
    gen[g] = True
  door_pos = np.zeros((D, 2), np.float32); door_rooms = np.full((D, 2), -1, np.int32)
  door_en = np.zeros(D, bool)
  for d, (x, y, a, b) in enumerate(doors):
    door_pos[d] = (x, y); door_rooms[d] = (a, b); door_en[d] = True
  obj = dict(pos=np.zeros((O, 2), np.float32), yaw=np.zeros(O, np.float32),
             cat=np.zeros(O, np.int32), col=np.zeros(O, np.int32),
             room=np.full(O, -1, np.int32), en=np.zeros(O, bool))
  for o, (x, y, yaw, cat, col, room, kind, sx, sy) in enumerate(objects):
    obj['pos'][o] = (x, y); obj['yaw'][o] = yaw; obj['cat'][o] = cat
    obj['col'][o] = col; obj['room'][o] = room; obj['en'][o] = True
    g = R + W + o * K + SLOT_TYPES.index(kind)
    gpos[g] = (x, y, 0.4); gyaw[g] = yaw; gen[g] = True
    gsize[g] = (sx, sy, 0.4) if kind in (BOX, ELLIPSOID) else (sx, 0.3, 0.0)
    glabel[g] = 2 + cat; gobj[g] = o
  return Scene(
      geom_type=jnp.asarray(gtype), geom_pos=jnp.asarray(gpos), geom_size=jnp.asarray(gsize),
      geom_yaw=jnp.asarray(gyaw), geom_rgba=jnp.asarray(grgba), geom_enabled=jnp.asarray(gen),
      geom_label=jnp.asarray(glabel), geom_object=jnp.asarray(gobj),
      room_box=jnp.asarray(room_box), room_type=jnp.asarray(room_type),
      room_enabled=jnp.asarray(room_en),
      room_floor_colour=jnp.asarray(np.arange(R, dtype=np.int32) % 8),
      room_wall_colour=jnp.asarray((np.arange(R, dtype=np.int32) + 3) % 8),
      door_pos=jnp.asarray(door_pos), door_rooms=jnp.asarray(door_rooms),
      door_enabled=jnp.asarray(door_en), obj_pos=jnp.asarray(obj['pos']),
      obj_yaw=jnp.asarray(obj['yaw']), obj_category=jnp.asarray(obj['cat']),
      obj_colour=jnp.asarray(obj['col']), obj_room=jnp.asarray(obj['room']),
      obj_enabled=jnp.asarray(obj['en']))


def two_room_scene(cfg: SimConfig) -> Scene:
  """Two rooms side by side split at x = S/2 with one door at y = S/2, a box obstacle
  in room 0 and a sphere in room 1."""
  S = cfg.apartment_size
  m = S / 2
  dw = cfg.door_width / 2
  walls = [(0, 0, S, 0), (0, S, S, S), (0, 0, 0, S), (S, 0, S, S),
           (m, 0, m, m - dw), (m, m + dw, m, S)]
  rooms = [(0, 0, m, S, 0), (m, 0, S, S, 1)]
  objects = [(m / 2, m / 2, 0.3, 0, 1, 0, BOX, 0.6, 0.3),
             (m + m / 2, S * 0.75, 0.0, 1, 2, 1, SPHERE, 0.35, 0.0)]
  return make_scene(cfg, rooms, walls, [(m, m, 0, 1)], objects)


def random_apartment(cfg: SimConfig, seed: int, n_categories: int = 10,
                     n_colours: int = 8, n_room_types: int = 6) -> Scene:
  """A 2x2 (or 1x2 + 1, three rooms) plan with doors forming a connected graph."""
  rng = np.random.default_rng(seed)
  S = cfg.apartment_size
  dw = cfg.door_width / 2
  sx = rng.uniform(0.4, 0.6) * S
  sy = rng.uniform(0.4, 0.6) * S
  three = rng.random() < 0.3
  if three:   # left column split into two rooms, right column one room
    rooms = [(0, 0, sx, sy), (0, sy, sx, S), (sx, 0, S, S)]
    edges = {(0, 1): ('h', 0, sx, sy), (0, 2): ('v', 0, sy, sx), (1, 2): ('v', sy, S, sx)}
  else:
    rooms = [(0, 0, sx, sy), (sx, 0, S, sy), (0, sy, sx, S), (sx, sy, S, S)]
    edges = {(0, 1): ('v', 0, sy, sx), (2, 3): ('v', sy, S, sx),
             (0, 2): ('h', 0, sx, sy), (1, 3): ('h', sx, S, sy)}
  keys = list(edges)
  rng.shuffle(keys)
  # Spanning tree by union-find over shuffled edges, plus maybe one extra door.
  parent = list(range(len(rooms)))
  def find(a):
    while parent[a] != a:
      a = parent[a]
    return a
  chosen = []
  for a, b in keys:
    if find(a) != find(b):
      parent[find(a)] = find(b); chosen.append((a, b))
  extra = [e for e in keys if e not in chosen]
  if extra and rng.random() < 0.5 and len(chosen) < cfg.max_doors:
    chosen.append(extra[0])
  walls = [(0, 0, S, 0), (0, S, S, S), (0, 0, 0, S), (S, 0, S, S)]
  doors = []
  for (a, b), (o, lo, hi, at) in edges.items():
    if (a, b) in chosen:
      c = rng.uniform(lo + 0.9, hi - 0.9)
      segs = [(lo, c - dw), (c + dw, hi)]
      doors.append(((at, c) if o == 'v' else (c, at)) + (a, b))
    else:
      segs = [(lo, hi)]
    for u, v in segs:
      walls.append((at, u, at, v) if o == 'v' else (u, at, v, at))
  types = rng.choice(n_room_types, len(rooms), replace=len(rooms) > n_room_types)
  objects = []
  door_xy = np.array([d[:2] for d in doors])
  for r, (x0, y0, x1, y1) in enumerate(rooms):
    for _ in range(rng.integers(1, 3)):
      if len(objects) >= cfg.max_objects:
        break
      for _try in range(20):
        kind = SLOT_TYPES[rng.integers(0, min(4, cfg.geoms_per_object))]
        a, b = rng.uniform(0.2, 0.5), rng.uniform(0.15, 0.35)
        x, y = rng.uniform(x0 + 0.5, x1 - 0.5), rng.uniform(y0 + 0.5, y1 - 0.5)
        far_doors = np.min(np.linalg.norm(door_xy - [x, y], axis=1)) > 1.5
        far_objs = all(np.hypot(x - ox, y - oy) > 1.6 for ox, oy, *_ in objects)
        if far_doors and far_objs:
          objects.append((x, y, rng.uniform(-np.pi, np.pi), int(rng.integers(n_categories)),
                          int(rng.integers(n_colours)), r, kind, a, b))
          break
  rooms_t = [tuple(bx) + (int(t),) for bx, t in zip(rooms, types)]
  return make_scene(cfg, rooms_t, walls, doors, objects)


# The standard episode batch of the navigation tests: every train scene once (61), 32
# val_unseen episodes (the expert test's), 4 each of val_seen, val_unseen_rxr, objectnav.
# test_episodes and test_expert build it with the same jitted program, so the second
# module finds it in the persistent compile cache.
BATCH_SPEC = ((0, 61), (1, 4), (2, 32), (3, 4), (4, 4))


def episode_batch(cfg: SimConfig, order=None):
  """(split ids i32[B], indices i32[B], scenes, episodes) as numpy, B = 105, optionally
  permuted by `order`."""
  import jax
  from sim import episodes
  sids = np.concatenate([np.full(n, s, np.int32) for s, n in BATCH_SPEC])
  idx = np.concatenate([np.arange(n, dtype=np.int32) for _, n in BATCH_SPEC])
  if order is not None:
    sids, idx = sids[order], idx[order]
  make = jax.jit(jax.vmap(lambda s, i: episodes.make_episode(s, i, cfg)))
  scenes, eps = make(jnp.asarray(sids), jnp.asarray(idx))
  return sids, idx, jax.tree.map(np.asarray, scenes), jax.tree.map(np.asarray, eps)
