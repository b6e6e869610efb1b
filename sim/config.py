"""Simulator configuration: one frozen dataclass, presets by name.

Slot counts fix every array shape, so any batch of scenes stacks and one MJX model
serves all worlds. Primitive ids are shared with `navid_jax.actions` by value only
(the packages never import each other): 0 stop, 1 forward, 2 turn left, 3 turn right.
"""
from __future__ import annotations

import dataclasses

STOP, FORWARD, LEFT, RIGHT = 0, 1, 2, 3
NUM_PRIMITIVES = 4


@dataclasses.dataclass(frozen=True)
class SimConfig:
  # Plan: slot counts (fixed shapes).
  max_rooms: int = 6
  max_doors: int = 8
  max_walls: int = 40            # wall slab slots: >= 6 * max_rooms - 2 (4 per room + 2 per door)
  max_objects: int = 12          # furniture slots
  geoms_per_object: int = 4      # primitive geoms per furniture slot
  apartment_size: float = 10.0   # metres, square plan [0, size]^2
  wall_height: float = 2.5
  wall_thickness: float = 0.1
  door_width: float = 1.0
  # Robot and camera (TurtleBot-sized base; VLN-CE-like camera).
  robot_radius: float = 0.18
  camera_height: float = 1.0
  fov_deg: float = 90.0          # horizontal field of view
  image_size: int = 64           # square RGB frames, 64 / 112 / 224
  # Action primitives.
  forward_m: float = 0.25
  turn_deg: float = 15.0
  substeps: int = 3              # moving MJX steps per primitive (+ 1 settling, sim.physics)
  timestep: float = 0.05
  contact_slots: int = 4         # MJX contact boxes per world: the nearest obstacles, re-picked each substep
  # Navigation.
  grid_res: float = 0.1          # occupancy / geodesic cell, metres
  max_waypoints: int = 8
  success_radius: float = 1.0
  max_steps: int = 400           # primitive step cap (VLN-CE NaVid R2R)
  # Navigation half (geodesic / expert / episodes); appended, see sim/episodes.py.
  nav_margin: float = 0.05       # extra occupancy inflation beyond robot_radius, metres
  waypoint_radius: float = 0.5   # expert: a reference waypoint counts as reached within this
  expert_stop_radius: float = 0.5  # expert: STOP when geodesic to goal is below this
  num_train_scenes: int = 61     # scene pools by seed (R2R: 61 train, 11 val-unseen scenes)
  num_val_unseen_scenes: int = 11
  num_objectnav_scenes: int = 20

  def __post_init__(self):
    if self.image_size <= 0:
      raise ValueError(f'image_size must be positive, got {self.image_size}')
    if self.turn_deg <= 0 or 360 % self.turn_deg:
      raise ValueError(f'turn_deg must divide 360, got {self.turn_deg}')
    if self.contact_slots <= 0 or self.substeps <= 0:
      raise ValueError(f'contact_slots and substeps must be positive, got {self.contact_slots} '
                       f'and {self.substeps}')

  @property
  def grid_cells(self) -> int:
    return int(round(self.apartment_size / self.grid_res))

  @property
  def num_geoms(self) -> int:
    """Static scene geoms: floors [R], walls [W], furniture [O*K] (robot not included)."""
    return self.max_rooms + self.max_walls + self.max_objects * self.geoms_per_object


PRESETS = {
    'tiny': SimConfig(max_rooms=4, max_doors=4, max_walls=24, max_objects=6,
                      image_size=32, apartment_size=8.0, max_steps=120),
    'small': SimConfig(),
    'base': SimConfig(image_size=112, max_steps=400),
}


def get_sim_config(name: str = 'small', **overrides) -> SimConfig:
  if name not in PRESETS:
    raise ValueError(f'unknown sim preset {name!r}; expected one of {sorted(PRESETS)}')
  return dataclasses.replace(PRESETS[name], **overrides)
