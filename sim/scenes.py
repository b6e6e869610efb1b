"""Procedural apartments as fixed-shape arrays.

Axis legend: R rooms, D doors, W wall slots, O object slots, K geoms per object,
G = R + W + O*K static geoms (floors, then walls, then furniture, in that order).

TODO(scenes owner): the generator `sample_scene(key, cfg) -> Scene` lives here.
"""
from __future__ import annotations

from typing import NamedTuple

import jax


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
