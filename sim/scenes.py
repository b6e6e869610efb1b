"""Procedural apartments as fixed-shape arrays.

Axis legend: R rooms, D doors, W wall slots, O object slots, K geoms per object,
G = R + W + O*K static geoms (floors, then walls, then furniture, in that order),
C furniture categories, J placement candidates, S 4 sides of a room (bottom, top, left, right).

The plan is a guillotine split of the square [0, size]^2: each split cuts a large room
in two and puts one doorway in the new wall, so the door graph contains a spanning tree
by construction (every room reachable); a split never crosses an existing doorway.
Spare door slots may then add doorways between other adjacent rooms (loops).
Each room owns its own half-thickness wall slabs (in its wall colour) along its four
sides, with a gap where a doorway lies; two rooms' slabs back to back make one wall.
Furniture stands against walls, at most 0.35 of the room's depth deep, and never in a
door corridor (door width + 0.3 m each side, reaching half way into the room), which
keeps every doorway connected to the free centre of its room.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sim.config import SimConfig

BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)

ROOM_TYPES = ('bedroom', 'kitchen', 'living room', 'bathroom', 'office', 'hallway')
CATEGORIES = ('chair', 'table', 'sofa', 'bed', 'plant', 'lamp', 'cabinet', 'tv', 'fridge',
              'bookshelf', 'desk', 'toilet', 'bathtub', 'counter')
COLOURS = (('red', (0.80, 0.16, 0.14)), ('green', (0.20, 0.62, 0.24)),
           ('blue', (0.18, 0.34, 0.80)), ('yellow', (0.92, 0.82, 0.20)),
           ('white', (0.94, 0.94, 0.92)), ('black', (0.10, 0.10, 0.11)),
           ('brown', (0.50, 0.32, 0.17)), ('grey', (0.52, 0.52, 0.54)),
           ('orange', (0.95, 0.52, 0.12)), ('purple', (0.50, 0.22, 0.62)),
           ('pink', (0.95, 0.58, 0.72)), ('beige', (0.85, 0.76, 0.58)))
COLOUR_NAMES = tuple(n for n, _ in COLOURS)
COLOUR_RGB = np.array([c for _, c in COLOURS], np.float32)          # [12,3]

# Which categories furnish which room type (rows follow ROOM_TYPES, columns CATEGORIES).
_FURNISH = {
    'bedroom': ('bed', 'lamp', 'cabinet', 'plant', 'chair', 'desk', 'bookshelf'),
    'kitchen': ('fridge', 'counter', 'table', 'chair', 'cabinet', 'plant'),
    'living room': ('sofa', 'tv', 'table', 'plant', 'lamp', 'bookshelf', 'chair'),
    'bathroom': ('toilet', 'bathtub', 'cabinet', 'plant'),
    'office': ('desk', 'chair', 'bookshelf', 'lamp', 'plant', 'cabinet'),
    'hallway': ('plant', 'cabinet', 'lamp', 'bookshelf'),
}
ROOM_FURNITURE = np.array([[c in _FURNISH[t] for c in CATEGORIES] for t in ROOM_TYPES])

# Furniture models in a local frame: x along the wall, +y out of the wall into the room,
# z up from the floor. Slots 0..2 are boxes (half extents), slot 3 an ellipsoid (radii).
# Per category: footprint half extents (a, b), 4 parts (centre xyz, size xyz; size 0 = off).
# Ellipsoid parts are visual only (no contact, `sim.mjcf`), so each sits over a box part.
_MODELS = {
    'chair': ((0.25, 0.25), [((0, 0.02, 0.22), (0.2, 0.2, 0.22)), ((0, 0.02, 0.46), (0.24, 0.23, 0.03)),
                             ((0, -0.21, 0.75), (0.24, 0.03, 0.28)), ((0, 0, 0), (0, 0, 0))]),
    'table': ((0.6, 0.4), [((0, 0, 0.74), (0.6, 0.4, 0.03)), ((-0.5, 0, 0.36), (0.05, 0.34, 0.36)),
                           ((0.5, 0, 0.36), (0.05, 0.34, 0.36)), ((0.1, 0, 0.86), (0.08, 0.08, 0.1))]),
    'sofa': ((1.0, 0.45), [((0, 0, 0.2), (1.0, 0.45, 0.2)), ((0, -0.35, 0.45), (1.0, 0.1, 0.45)),
                           ((0, 0.07, 0.44), (0.86, 0.32, 0.05)), ((0, 0, 0), (0, 0, 0))]),
    'bed': ((1.0, 0.45), [((0, 0, 0.25), (1.0, 0.45, 0.25)), ((-0.97, 0, 0.5), (0.03, 0.45, 0.5)),
                          ((0.25, 0, 0.52), (0.72, 0.46, 0.03)), ((-0.72, 0, 0.55), (0.17, 0.3, 0.07))]),
    'plant': ((0.28, 0.28), [((0, 0, 0.2), (0.17, 0.17, 0.2)), ((0, 0, 0.6), (0.03, 0.03, 0.25)),
                             ((0, 0, 0), (0, 0, 0)), ((0, 0, 1.05), (0.28, 0.28, 0.33))]),
    'lamp': ((0.2, 0.2), [((0, 0, 0.03), (0.15, 0.15, 0.03)), ((0, 0, 0.75), (0.025, 0.025, 0.7)),
                          ((0, 0, 0), (0, 0, 0)), ((0, 0, 1.5), (0.2, 0.2, 0.17))]),
    'cabinet': ((0.5, 0.25), [((0, 0, 0.45), (0.5, 0.25, 0.45)), ((0, 0, 0.92), (0.52, 0.27, 0.02)),
                              ((0, 0.26, 0.7), (0.2, 0.02, 0.02)), ((0, 0, 0), (0, 0, 0))]),
    'tv': ((0.6, 0.22), [((0, 0, 0.25), (0.6, 0.22, 0.25)), ((0, -0.05, 0.55), (0.05, 0.05, 0.06)),
                         ((0, -0.05, 0.95), (0.56, 0.03, 0.34)), ((0, 0, 0), (0, 0, 0))]),
    'fridge': ((0.4, 0.35), [((0, 0, 0.9), (0.4, 0.35, 0.9)), ((0, 0.355, 1.25), (0.4, 0.01, 0.01)),
                             ((0.3, 0.37, 0.95), (0.02, 0.02, 0.22)), ((0, 0, 0), (0, 0, 0))]),
    'bookshelf': ((0.5, 0.18), [((0, 0, 0.95), (0.5, 0.18, 0.95)), ((0, 0.17, 0.55), (0.45, 0.02, 0.22)),
                                ((0, 0.17, 1.35), (0.45, 0.02, 0.22)), ((0, 0, 0), (0, 0, 0))]),
    'desk': ((0.7, 0.35), [((0, 0, 0.74), (0.7, 0.35, 0.025)), ((0.47, 0, 0.36), (0.2, 0.33, 0.36)),
                           ((-0.66, 0, 0.36), (0.03, 0.33, 0.36)), ((0, 0, 0), (0, 0, 0))]),
    'toilet': ((0.22, 0.35), [((0, 0.05, 0.2), (0.15, 0.2, 0.2)), ((0, -0.25, 0.6), (0.21, 0.1, 0.2)),
                              ((0, 0, 0), (0, 0, 0)), ((0, 0.08, 0.42), (0.2, 0.25, 0.07))]),
    'bathtub': ((0.8, 0.38), [((0, 0, 0.28), (0.8, 0.38, 0.28)), ((0, 0, 0.565), (0.7, 0.28, 0.01)),
                              ((0, 0, 0), (0, 0, 0)), ((0, 0, 0), (0, 0, 0))]),
    'counter': ((0.6, 0.3), [((0, 0, 0.45), (0.6, 0.3, 0.45)), ((0, 0, 0.92), (0.62, 0.32, 0.02)),
                             ((0, -0.28, 1.3), (0.5, 0.02, 0.3)), ((0, 0, 0), (0, 0, 0))]),
}
CAT_FOOT = np.array([_MODELS[c][0] for c in CATEGORIES], np.float32)              # [C,2]
PART_POS = np.array([[p[0] for p in _MODELS[c][1]] for c in CATEGORIES], np.float32)   # [C,4,3]
PART_SIZE = np.array([[p[1] for p in _MODELS[c][1]] for c in CATEGORIES], np.float32)  # [C,4,3]
PART_ON = PART_SIZE[..., 0] > 0                                                   # [C,4]
PART_TYPES = (BOX, BOX, BOX, ELLIPSOID)
PART_SHADE = np.array([1.0, 0.8, 0.65, 1.0], np.float32)

MIN_ROOM = 2.4        # metres: smallest room side a split may leave
DOOR_CLEAR = 0.4      # metres: no wall junction within this of a doorway's edge
CORRIDOR_SIDE = 0.3   # metres: furniture-free margin beside a doorway
MAX_DEPTH = 0.35      # furniture depth as a fraction of the room's depth
DISABLED_Z = -100.0
_J = 16               # placement / split candidates
_EPS = 1e-3


class Scene(NamedTuple):
  """One apartment (a batch has a leading axis on every field).

  Geoms (static world, in MuJoCo conventions; the robot is not among them):
    geom_type    i32[G]   mujoco.mjtGeom value; identical across scenes (template-static).
                          Only box, sphere, capsule, ellipsoid are used.
    geom_pos     f32[G,3] centre, metres.
    geom_size    f32[G,3] MuJoCo size (box: half extents; sphere: r; capsule: r, half length).
    geom_yaw     f32[G]   rotation about +z, radians.
    geom_rgba    f32[G,4]
    geom_enabled bool[G]  disabled slots sit far below the floor (z = -100), never hit.
    geom_label   i32[G]   semantic class: 0 floor, 1 wall, 2 + furniture category.
    geom_object  i32[G]   furniture slot index, -1 for floors and walls.
  Rooms:   room_box f32[R,4] (x0, y0, x1, y1); room_type i32[R]; room_enabled bool[R];
           room_floor_colour i32[R], room_wall_colour i32[R] (indices into COLOURS).
  Doors:   door_pos f32[D,2] centre of the gap; door_rooms i32[D,2]; door_enabled bool[D].
  Objects: obj_pos f32[O,2]; obj_yaw f32[O]; obj_category i32[O]; obj_colour i32[O];
           obj_room i32[O]; obj_enabled bool[O].
  """
  geom_type: jax.Array
  geom_pos: jax.Array
  geom_size: jax.Array
  geom_yaw: jax.Array
  geom_rgba: jax.Array
  geom_enabled: jax.Array
  geom_label: jax.Array
  geom_object: jax.Array
  room_box: jax.Array
  room_type: jax.Array
  room_enabled: jax.Array
  room_floor_colour: jax.Array
  room_wall_colour: jax.Array
  door_pos: jax.Array
  door_rooms: jax.Array
  door_enabled: jax.Array
  obj_pos: jax.Array
  obj_yaw: jax.Array
  obj_category: jax.Array
  obj_colour: jax.Array
  obj_room: jax.Array
  obj_enabled: jax.Array


def geom_types(cfg: SimConfig) -> np.ndarray:
  """Template-static geom types i32[G]: floors and walls are boxes, furniture PART_TYPES."""
  k = cfg.geoms_per_object
  part = np.array(PART_TYPES + (BOX,) * (k - len(PART_TYPES)), np.int32)
  return np.concatenate([np.full(cfg.max_rooms + cfg.max_walls, BOX, np.int32),
                         np.tile(part, cfg.max_objects)])


def check_config(cfg: SimConfig) -> None:
  """Raises ValueError if the slot counts cannot hold a plan of cfg.max_rooms rooms."""
  if cfg.max_rooms < 3:
    raise ValueError(f'max_rooms must be >= 3, got {cfg.max_rooms}')
  if cfg.max_doors < cfg.max_rooms - 1:
    raise ValueError(f'max_doors must be >= max_rooms - 1 = {cfg.max_rooms - 1}, got {cfg.max_doors}')
  if cfg.max_walls < 6 * cfg.max_rooms - 2:
    raise ValueError(f'max_walls must be >= 6 * max_rooms - 2 = {6 * cfg.max_rooms - 2} '
                     f'(4 slabs per room + 2 per doorway), got {cfg.max_walls}')
  if cfg.geoms_per_object < len(PART_TYPES):
    raise ValueError(f'geoms_per_object must be >= {len(PART_TYPES)}, got {cfg.geoms_per_object}')


def _near(a, b):
  return jnp.abs(a - b) < _EPS


def _plan(key: jax.Array, cfg: SimConfig):
  """Guillotine split: room_box f32[R,4], room_on bool[R], door_pos f32[D,2], door_vert bool[D]
  (door in a vertical wall x = c), door_on bool[D]."""
  R, D, S, w = cfg.max_rooms, cfg.max_doors, cfg.apartment_size, cfg.door_width
  k_n, k_loop = jax.random.split(key)
  n_rooms = jax.random.randint(k_n, (), 3, R + 1)
  init = (jnp.zeros((R, 4)).at[0].set(jnp.array([0.0, 0.0, S, S])), jnp.arange(R) == 0,
          jnp.zeros((D, 2)), jnp.zeros(D, bool), jnp.zeros(D, bool), jnp.array(True))

  def split(k, carry):
    box, on, dpos, dvert, don, go = carry
    k1, k2, k3, k4, k5 = jax.random.split(jax.random.fold_in(k_loop, k), 5)
    area = jnp.prod(box[:, 2:] - box[:, :2], -1)
    # J candidate cuts, each of a room drawn by area^2, mostly across its longer side.
    r = jax.random.categorical(k1, jnp.where(on, 2 * jnp.log(area + 1e-6), -jnp.inf), shape=(_J,))
    x0, y0, x1, y1 = box[r].T                                                     # [J] each
    ratio = (x1 - x0) / (y1 - y0)
    p_vert = jnp.where(ratio > 1.25, 0.9, jnp.where(ratio < 0.8, 0.1, 0.5))
    vert = jax.random.uniform(k2, (_J,)) < p_vert                                 # cut along x = c?
    lo, hi = jnp.where(vert, x0, y0), jnp.where(vert, x1, y1)
    c = jnp.round((lo + jax.random.uniform(k3, (_J,), minval=0.3, maxval=0.7) * (hi - lo)) * 10) / 10
    ok = (c - lo >= MIN_ROOM) & (hi - c >= MIN_ROOM)
    # A new wall must not end inside (or too near) a doorway on the room's boundary.
    along_d = jnp.where(vert[:, None], dpos[None, :, 0], dpos[None, :, 1])      # [J,D]
    line_d = jnp.where(vert[:, None], dpos[None, :, 1], dpos[None, :, 0])
    side_lo, side_hi = jnp.where(vert, y0, x0)[:, None], jnp.where(vert, y1, x1)[:, None]
    hit = (don[None] & (dvert[None] != vert[:, None]) & (_near(line_d, side_lo) | _near(line_d, side_hi))
           & (jnp.abs(along_d - c[:, None]) < w / 2 + DOOR_CLEAR))
    ok &= ~hit.any(-1)
    score = area[r] * jax.random.uniform(k5, (_J,), minval=0.7, maxval=1.3)
    j = jnp.argmax(jnp.where(ok, score, -1.0))
    do = go & ok.any() & (k < n_rooms)
    r, v, cj = r[j], vert[j], c[j]
    x0, y0, x1, y1 = box[r]
    box_a = jnp.where(v, jnp.stack([x0, y0, cj, y1]), jnp.stack([x0, y0, x1, cj]))
    box_b = jnp.where(v, jnp.stack([cj, y0, x1, y1]), jnp.stack([x0, cj, x1, y1]))
    span_lo, span_hi = jnp.where(v, y0, x0), jnp.where(v, y1, x1)
    t = jax.random.uniform(k4, (), minval=span_lo + w / 2 + DOOR_CLEAR, maxval=span_hi - w / 2 - DOOR_CLEAR)
    t = jnp.round(t * 20) / 20
    door = jnp.where(v, jnp.stack([cj, t]), jnp.stack([t, cj]))
    box = jnp.where(do, box.at[r].set(box_a).at[k].set(box_b), box)
    on = on.at[k].set(do)
    dpos = jnp.where(do, dpos.at[k - 1].set(door), dpos)
    dvert = jnp.where(do, dvert.at[k - 1].set(v), dvert)
    don = don.at[k - 1].set(do)
    return box, on, dpos, dvert, don, go & (do | (k >= n_rooms))

  box, on, dpos, dvert, don, _ = jax.lax.fori_loop(1, R, split, init)
  return box, on, dpos, dvert, don


def _side_has_door(line, lo, hi, vert, dpos, dvert, don):
  """bool[...]: a doorway lies on the wall line (vertical if vert) strictly within (lo, hi)."""
  d_line = jnp.where(dvert, dpos[:, 0], dpos[:, 1])
  d_along = jnp.where(dvert, dpos[:, 1], dpos[:, 0])
  e = lambda x: x[..., None]
  return (don & (dvert == e(vert)) & _near(d_line, e(line)) & (e(lo) < d_along) & (d_along < e(hi))).any(-1)


def _extra_doors(key, box, on, dpos, dvert, don, cfg: SimConfig):
  """Up to E more doorways (E fixed by the spare door and wall slots), each with
  probability 1/2, between adjacent rooms not yet joined, on walls without a doorway:
  loops in the door graph, as real apartments have."""
  R, D, w = cfg.max_rooms, cfg.max_doors, cfg.door_width
  E = min(D - (R - 1), (cfg.max_walls - (6 * R - 2)) // 2)
  i, j = jnp.meshgrid(jnp.arange(R), jnp.arange(R), indexing='ij')               # [R,R]
  vert = jnp.stack([jnp.ones((R, R), bool), jnp.zeros((R, R), bool)])           # [2,R,R]: i left of / below j
  bi, bj = box[i], box[j]
  line = jnp.where(vert, bi[..., 2], bi[..., 3])
  touch = jnp.where(vert, _near(bi[..., 2], bj[..., 0]), _near(bi[..., 3], bj[..., 1]))
  lo = jnp.maximum(jnp.where(vert, bi[..., 1], bi[..., 0]), jnp.where(vert, bj[..., 1], bj[..., 0]))
  hi = jnp.minimum(jnp.where(vert, bi[..., 3], bi[..., 2]), jnp.where(vert, bj[..., 3], bj[..., 2]))
  base = on[i] & on[j] & touch & (hi - lo >= w + 2 * DOOR_CLEAR + 0.1)

  def add(e, carry):
    dpos, dvert, don = carry
    k1, k2, k3 = jax.random.split(jax.random.fold_in(key, e), 3)
    drooms = _door_rooms(box, on, dpos, dvert, don)
    joined = ((drooms[:, None, None, 0] == i) & (drooms[:, None, None, 1] == j)).any(0)
    free_i = ~_side_has_door(line, jnp.where(vert, bi[..., 1], bi[..., 0]), jnp.where(vert, bi[..., 3], bi[..., 2]),
                             vert, dpos, dvert, don)
    free_j = ~_side_has_door(line, jnp.where(vert, bj[..., 1], bj[..., 0]), jnp.where(vert, bj[..., 3], bj[..., 2]),
                             vert, dpos, dvert, don)
    ok = (base & ~joined[None] & free_i & free_j).reshape(-1)
    c = jax.random.categorical(k1, jnp.where(ok, 0.0, -jnp.inf))
    do = ok.any() & jax.random.bernoulli(k2)
    v, ln, a, b = vert.reshape(-1)[c], line.reshape(-1)[c], lo.reshape(-1)[c], hi.reshape(-1)[c]
    t = jnp.round(jax.random.uniform(k3, (), minval=a + w / 2 + DOOR_CLEAR, maxval=b - w / 2 - DOOR_CLEAR) * 20) / 20
    slot = R - 1 + e
    dpos = jnp.where(do, dpos.at[slot].set(jnp.where(v, jnp.stack([ln, t]), jnp.stack([t, ln]))), dpos)
    return dpos, jnp.where(do, dvert.at[slot].set(v), dvert), don.at[slot].set(do)

  return jax.lax.fori_loop(0, E, add, (dpos, dvert, don)) if E > 0 else (dpos, dvert, don)


def _door_rooms(box, on, dpos, dvert, don):
  """i32[D,2]: the rooms left/right (or below/above) of each doorway, -1 if disabled."""
  along = jnp.where(dvert[:, None], dpos[:, None, 1], dpos[:, None, 0])          # [D,1]
  line = jnp.where(dvert[:, None], dpos[:, None, 0], dpos[:, None, 1])
  lo_a = jnp.where(dvert[:, None], box[None, :, 1], box[None, :, 0])              # [D,R]
  hi_a = jnp.where(dvert[:, None], box[None, :, 3], box[None, :, 2])
  inside = on[None] & (lo_a < along) & (along < hi_a)
  first = inside & _near(jnp.where(dvert[:, None], box[None, :, 2], box[None, :, 3]), line)
  second = inside & _near(jnp.where(dvert[:, None], box[None, :, 0], box[None, :, 1]), line)
  rooms = jnp.stack([jnp.argmax(first, -1), jnp.argmax(second, -1)], -1).astype(jnp.int32)
  return jnp.where(don[:, None], rooms, -1)


def _walls(box, on, dpos, dvert, don, wall_rgb, cfg: SimConfig):
  """Wall slabs: pos f32[W,3], size f32[W,3], rgba f32[W,4], enabled bool[W]."""
  R, t, w, h = cfg.max_rooms, cfg.wall_thickness / 2, cfg.door_width, cfg.wall_height
  x0, y0, x1, y1 = box.T                                                          # [R]
  side_vert = jnp.array([False, False, True, True])                               # [S] runs along y?
  line = jnp.stack([y0, y1, x0, x1], -1)                                          # [R,S]
  span_lo = jnp.where(side_vert, y0[:, None], x0[:, None])
  span_hi = jnp.where(side_vert, y1[:, None], x1[:, None])
  across_lo = jnp.stack([y0, y1 - t, x0, x1 - t], -1)                             # slab inside its room
  d_along = jnp.where(dvert, dpos[:, 1], dpos[:, 0])                              # [D]
  d_line = jnp.where(dvert, dpos[:, 0], dpos[:, 1])
  has = (don & (dvert == side_vert[:, None]))[None] & _near(d_line, line[..., None])
  has &= (span_lo[..., None] < d_along) & (d_along < span_hi[..., None])          # [R,S,D]
  d = jnp.sum(jnp.where(has, d_along, 0.0), -1) / jnp.maximum(has.sum(-1), 1)     # [R,S]
  door = has.any(-1)
  seg_lo = jnp.stack([span_lo, jnp.where(door, d + w / 2, span_hi)], -1)         # [R,S,2]
  seg_hi = jnp.stack([jnp.where(door, d - w / 2, span_hi), span_hi], -1)
  seg_on = on[:, None, None] & (seg_hi - seg_lo > _EPS) & jnp.stack([jnp.ones_like(door), door], -1)
  vert = jnp.broadcast_to(side_vert[None, :, None], seg_on.shape)
  along_c, along_h = (seg_lo + seg_hi) / 2, (seg_hi - seg_lo) / 2
  across_c = jnp.broadcast_to((across_lo + t / 2)[..., None], seg_on.shape)
  pos = jnp.stack([jnp.where(vert, across_c, along_c), jnp.where(vert, along_c, across_c),
                   jnp.full(seg_on.shape, h / 2)], -1).reshape(-1, 3)
  size = jnp.stack([jnp.where(vert, t / 2, along_h), jnp.where(vert, along_h, t / 2),
                    jnp.full(seg_on.shape, h / 2)], -1).reshape(-1, 3)
  rgb = jnp.broadcast_to(wall_rgb[:, None, None], seg_on.shape + (3,)).reshape(-1, 3)
  seg_on = seg_on.reshape(-1)
  keep = jnp.argsort(~seg_on, stable=True)[:cfg.max_walls]                        # enabled first
  pos, size, rgb, seg_on = pos[keep], size[keep], rgb[keep], seg_on[keep]
  pos = jnp.where(seg_on[:, None], pos, jnp.array([0.0, 0.0, DISABLED_Z]))
  size = jnp.where(seg_on[:, None], size, 0.05)
  rgba = jnp.concatenate([rgb, jnp.ones_like(rgb[:, :1])], -1)
  return pos, size, rgba, seg_on


def _furnish(key, box, on, rtype, floor_c, wall_c, dpos, dvert, drooms, cfg: SimConfig):
  """Places O objects against walls. Returns obj_pos [O,2], obj_yaw [O], obj_cat [O],
  obj_colour [O], obj_room [O], obj_on [O], foot half extents [O,2], scale [O,3]."""
  O, R = cfg.max_objects, cfg.max_rooms
  t, w = cfg.wall_thickness / 2 + 0.02, cfg.door_width
  n = on.sum()
  inner = box + jnp.array([t, t, -t, -t])                                         # [R,4]
  area = jnp.prod(box[:, 2:] - box[:, :2], -1)
  furnish = jnp.asarray(ROOM_FURNITURE)[rtype]                                    # [R,C]

  def place(j, carry):
    placed, used, out = carry                                                     # placed [O,4] AABBs
    k1, k2, k3, k4, k5, k6 = jax.random.split(jax.random.fold_in(key, j), 6)
    room = jnp.where(j < n, j, jax.random.categorical(k1, jnp.where(on, jnp.log(area + 1e-6), -jnp.inf)))
    cat = jax.random.categorical(k2, jnp.where(furnish[room], -1.5 * used, -jnp.inf))
    col_ok = (jnp.arange(len(COLOURS)) != floor_c[room]) & (jnp.arange(len(COLOURS)) != wall_c[room])
    colour = jax.random.categorical(k3, jnp.where(col_ok, 0.0, -jnp.inf))
    scale = jax.random.uniform(k4, (3,), minval=0.88, maxval=1.12)
    a, b = jnp.asarray(CAT_FOOT)[cat] * scale[:2]
    ix0, iy0, ix1, iy1 = inner[room]
    side = jax.random.randint(k5, (_J,), 0, 4)                                    # bottom top left right
    u = jax.random.uniform(k6, (_J,))
    vert = side >= 2                                                              # against a wall along y
    lo, hi = jnp.where(vert, iy0, ix0), jnp.where(vert, iy1, ix1)
    along = lo + a + u * (hi - lo - 2 * a)
    depth_room = jnp.where(vert, ix1 - ix0, iy1 - iy0)
    across = jnp.select([side == 0, side == 1, side == 2], [iy0 + b, iy1 - b, ix0 + b], ix1 - b)
    cx, cy = jnp.where(vert, across, along), jnp.where(vert, along, across)
    yaw = jnp.select([side == 0, side == 1, side == 2], [0.0, jnp.pi, -jnp.pi / 2], jnp.pi / 2)
    hx, hy = jnp.where(vert, b, a), jnp.where(vert, a, b)
    aabb = jnp.stack([cx - hx, cy - hy, cx + hx, cy + hy], -1)                    # [J,4]
    ok = (hi - lo >= 2 * a) & (2 * b <= MAX_DEPTH * depth_room)
    # Door corridors of this room: door width + margin, half the room deep.
    mine = (drooms == room).any(-1)                                               # [D]
    half_w = w / 2 + CORRIDOR_SIDE
    reach = jnp.where(dvert, 0.5 * (ix1 - ix0), 0.5 * (iy1 - iy0))
    cor = jnp.stack([dpos[:, 0] - jnp.where(dvert, reach, half_w), dpos[:, 1] - jnp.where(dvert, half_w, reach),
                     dpos[:, 0] + jnp.where(dvert, reach, half_w), dpos[:, 1] + jnp.where(dvert, half_w, reach)], -1)
    ok &= ~(mine[None] & _overlap(aabb[:, None], cor[None], 0.0)).any(-1)
    placed_on = out[5]
    ok &= ~(placed_on[None] & _overlap(aabb[:, None], placed[None], 0.05)).any(-1)
    c = jnp.argmax(ok)
    enabled = ok.any() & on[room]
    placed = placed.at[j].set(aabb[c])
    used = used.at[cat].add(enabled.astype(jnp.float32))
    vals = (jnp.stack([cx[c], cy[c]]), yaw[c], cat, colour, room, enabled, jnp.stack([a, b]), scale)
    out = tuple(o.at[j].set(v) for o, v in zip(out, vals))
    return placed, used, out

  out = (jnp.zeros((O, 2)), jnp.zeros(O), jnp.zeros(O, jnp.int32), jnp.zeros(O, jnp.int32),
         jnp.zeros(O, jnp.int32), jnp.zeros(O, bool), jnp.zeros((O, 2)), jnp.ones((O, 3)))
  _, _, out = jax.lax.fori_loop(0, O, place, (jnp.zeros((O, 4)), jnp.zeros(len(CATEGORIES)), out))
  return out


def _overlap(a, b, margin):
  """AABB (x0, y0, x1, y1) overlap test, broadcasting over leading axes."""
  return ((a[..., 0] < b[..., 2] + margin) & (b[..., 0] < a[..., 2] + margin)
          & (a[..., 1] < b[..., 3] + margin) & (b[..., 1] < a[..., 3] + margin))


def _object_geoms(pos, yaw, cat, colour, on, scale, cfg: SimConfig):
  """Furniture geoms: pos f32[O*K,3], size f32[O*K,3], yaw [O*K], rgba [O*K,4], on [O*K]."""
  K, extra = cfg.geoms_per_object, cfg.geoms_per_object - len(PART_TYPES)
  ppos = jnp.pad(jnp.asarray(PART_POS), ((0, 0), (0, extra), (0, 0)))[cat] * scale[:, None]   # [O,K,3]
  psize = jnp.pad(jnp.asarray(PART_SIZE), ((0, 0), (0, extra), (0, 0)))[cat] * scale[:, None]
  pon = jnp.pad(jnp.asarray(PART_ON), ((0, 0), (0, extra)))[cat] & on[:, None]
  c, s = jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None]
  wx = pos[:, None, 0] + c * ppos[..., 0] - s * ppos[..., 1]
  wy = pos[:, None, 1] + s * ppos[..., 0] + c * ppos[..., 1]
  gpos = jnp.where(pon[..., None], jnp.stack([wx, wy, ppos[..., 2]], -1), jnp.array([0.0, 0.0, DISABLED_Z]))
  gsize = jnp.where(pon[..., None], psize, 0.05)
  shade = jnp.pad(jnp.asarray(PART_SHADE), (0, extra), constant_values=1.0)
  rgb = jnp.asarray(COLOUR_RGB)[colour][:, None] * shade[None, :, None]
  rgba = jnp.concatenate([rgb, jnp.ones(rgb.shape[:2] + (1,))], -1)
  gyaw = jnp.broadcast_to(yaw[:, None], pon.shape)
  return (gpos.reshape(-1, 3), gsize.reshape(-1, 3), gyaw.reshape(-1), rgba.reshape(-1, 4),
          pon.reshape(-1))


def sample_scene(key: jax.Array, cfg: SimConfig) -> Scene:
  """One procedural apartment from a PRNG key; pure, jit- and vmap-able (vmap over keys
  gives a batch whose fields carry a leading B axis). Shapes as in `Scene`."""
  check_config(cfg)
  R, O, K = cfg.max_rooms, cfg.max_objects, cfg.geoms_per_object
  k_plan, k_door, k_type, k_col, k_obj = jax.random.split(key, 5)
  box, on, dpos, dvert, don = _plan(k_plan, cfg)
  dpos, dvert, don = _extra_doors(k_door, box, on, dpos, dvert, don, cfg)
  drooms = _door_rooms(box, on, dpos, dvert, don)
  rtype = jax.random.permutation(k_type, len(ROOM_TYPES))[jnp.arange(R) % len(ROOM_TYPES)]
  perm = jax.random.permutation(k_col, len(COLOURS))
  wall_c = perm[jnp.arange(R) % len(COLOURS)]
  floor_c = perm[(jnp.arange(R) + R) % len(COLOURS)]
  opos, oyaw, ocat, ocol, oroom, oon, _, oscale = _furnish(
      k_obj, box, on, rtype, floor_c, wall_c, dpos, dvert, drooms, cfg)

  f_pos = jnp.stack([(box[:, 0] + box[:, 2]) / 2, (box[:, 1] + box[:, 3]) / 2, jnp.full(R, -0.01)], -1)
  f_pos = jnp.where(on[:, None], f_pos, jnp.array([0.0, 0.0, DISABLED_Z]))
  f_size = jnp.stack([(box[:, 2] - box[:, 0]) / 2, (box[:, 3] - box[:, 1]) / 2, jnp.full(R, 0.01)], -1)
  f_size = jnp.where(on[:, None], f_size, 0.05)
  f_rgba = jnp.concatenate([jnp.asarray(COLOUR_RGB)[floor_c], jnp.ones((R, 1))], -1)
  w_pos, w_size, w_rgba, w_on = _walls(box, on, dpos, dvert, don, jnp.asarray(COLOUR_RGB)[wall_c], cfg)
  o_pos, o_size, o_yaw, o_rgba, o_on = _object_geoms(opos, oyaw, ocat, ocol, oon, oscale, cfg)
  W = cfg.max_walls
  f32 = lambda x: x.astype(jnp.float32)
  return Scene(
      geom_type=jnp.asarray(geom_types(cfg)),
      geom_pos=f32(jnp.concatenate([f_pos, w_pos, o_pos])),
      geom_size=f32(jnp.concatenate([f_size, w_size, o_size])),
      geom_yaw=f32(jnp.concatenate([jnp.zeros(R + W), o_yaw])),
      geom_rgba=f32(jnp.concatenate([f_rgba, w_rgba, o_rgba])),
      geom_enabled=jnp.concatenate([on, w_on, o_on]),
      geom_label=jnp.concatenate([jnp.zeros(R, jnp.int32), jnp.ones(W, jnp.int32),
                                  2 + jnp.repeat(ocat, K)]).astype(jnp.int32),
      geom_object=jnp.concatenate([jnp.full(R + W, -1), jnp.repeat(jnp.arange(O), K)]).astype(jnp.int32),
      room_box=f32(box), room_type=rtype.astype(jnp.int32), room_enabled=on,
      room_floor_colour=floor_c.astype(jnp.int32), room_wall_colour=wall_c.astype(jnp.int32),
      door_pos=f32(dpos), door_rooms=drooms, door_enabled=don,
      obj_pos=f32(opos), obj_yaw=f32(oyaw), obj_category=ocat.astype(jnp.int32),
      obj_colour=ocol.astype(jnp.int32), obj_room=oroom.astype(jnp.int32), obj_enabled=oon)


def sample_scenes(key: jax.Array, n: int, cfg: SimConfig) -> Scene:
  """A batch of n scenes (leading B axis on every field), one per folded key."""
  return jax.vmap(lambda i: sample_scene(jax.random.fold_in(key, i), cfg))(jnp.arange(n))


def scene_to_numpy(scene: Scene) -> Scene:
  """The same scene (or batch) with numpy leaves, for CPU MuJoCo and debugging."""
  return Scene(*(np.asarray(x) for x in scene))


def scene_summary(scene: Scene) -> str:
  """Human-readable description of one (unbatched) scene."""
  s = scene_to_numpy(scene)
  lines = []
  for r in np.nonzero(s.room_enabled)[0]:
    x0, y0, x1, y1 = s.room_box[r]
    lines.append(f'room {r}: {ROOM_TYPES[s.room_type[r]]} [{x0:.1f},{y0:.1f}]-[{x1:.1f},{y1:.1f}] '
                 f'floor {COLOUR_NAMES[s.room_floor_colour[r]]}, walls {COLOUR_NAMES[s.room_wall_colour[r]]}')
  for d in np.nonzero(s.door_enabled)[0]:
    lines.append(f'door {d}: ({s.door_pos[d, 0]:.2f},{s.door_pos[d, 1]:.2f}) rooms {tuple(s.door_rooms[d])}')
  for o in np.nonzero(s.obj_enabled)[0]:
    lines.append(f'object {o}: {COLOUR_NAMES[s.obj_colour[o]]} {CATEGORIES[s.obj_category[o]]} in room '
                 f'{s.obj_room[o]} at ({s.obj_pos[o, 0]:.2f},{s.obj_pos[o, 1]:.2f})')
  lines.append(f'{int(s.geom_enabled.sum())}/{len(s.geom_enabled)} geoms enabled')
  return '\n'.join(lines)


def topdown_image(scene: Scene, cfg: SimConfig, px_per_m: float = 40.0, tracks=()) -> np.ndarray:
  """Top-down map of one scene for people: uint8[H,W,3], +y up. Geoms are painted by
  footprint in slot order (floors, walls, furniture, higher parts last), doorways as
  white ticks; each of `tracks` (f32[T,2] or [T,3] poses, metres) as a polyline.
  Debugging only (numpy + pillow, not jit-able)."""
  from PIL import Image, ImageDraw
  s = scene_to_numpy(scene)
  n = int(round(cfg.apartment_size * px_per_m))
  xy = (np.stack(np.meshgrid(np.arange(n), np.arange(n)[::-1]), -1) + 0.5) / px_per_m   # [n,n,2]
  img = np.full((n, n, 3), 40, np.uint8)
  order = np.argsort(np.where(s.geom_label >= 2, s.geom_pos[:, 2] + s.geom_size[:, 2], -1), kind='stable')
  for g in order:
    if not s.geom_enabled[g]:
      continue
    c, si = np.cos(s.geom_yaw[g]), np.sin(s.geom_yaw[g])
    d = xy - s.geom_pos[g, :2]
    lx, ly = c * d[..., 0] + si * d[..., 1], -si * d[..., 0] + c * d[..., 1]
    hx, hy = s.geom_size[g, 0], s.geom_size[g, 1]
    if s.geom_type[g] == BOX:
      m = (np.abs(lx) <= hx) & (np.abs(ly) <= hy)
    else:
      m = (lx / hx) ** 2 + (ly / hy) ** 2 <= 1
    img[m] = (s.geom_rgba[g, :3] * 255).astype(np.uint8)
  pil = Image.fromarray(img)
  draw = ImageDraw.Draw(pil)
  to_px = lambda p: (float(p[0]) * px_per_m, n - float(p[1]) * px_per_m)
  for d in np.nonzero(s.door_enabled)[0]:
    x, y = to_px(s.door_pos[d])
    draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=(255, 255, 255))
  for i, tr in enumerate(tracks):
    tr = np.asarray(tr)
    col = [(255, 0, 255), (0, 255, 255), (255, 255, 0)][i % 3]
    draw.line([to_px(p) for p in tr], fill=col, width=2)
    x, y = to_px(tr[-1])
    draw.rectangle([x - 3, y - 3, x + 3, y + 3], outline=col)
  return np.asarray(pil)
