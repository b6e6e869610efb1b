"""Procedural apartments: determinism, fixed shapes, reachability, vocabulary, pictures.

Axis legend: B scenes, G geoms, R rooms, D doors, O objects, Y/X grid cells.
"""
import os
import pathlib

import jax
import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from sim import scenes
from sim.config import get_sim_config

CFG = get_sim_config('tiny')
B = 32
_sample = jax.jit(lambda k: scenes.sample_scenes(k, B, CFG))


@pytest.fixture(scope='module')
def batch():
  return scenes.scene_to_numpy(_sample(jax.random.PRNGKey(0)))


def one(batch, i):
  return jax.tree.map(lambda x: x[i], batch)


def free_grid(s, cfg, res=0.05):
  """bool[Y,X]: cells where the robot's disc touches no wall or furniture footprint."""
  n = int(round(cfg.apartment_size / res))
  c = (np.arange(n) + 0.5) * res
  xy = np.stack(np.meshgrid(c, c), -1)                                    # [Y,X,2], row = y
  free = np.ones((n, n), bool)
  for g in np.nonzero(s.geom_enabled & (s.geom_label > 0))[0]:
    d = xy - s.geom_pos[g, :2]
    co, si = np.cos(s.geom_yaw[g]), np.sin(s.geom_yaw[g])
    q = np.abs(np.stack([co * d[..., 0] + si * d[..., 1], -si * d[..., 0] + co * d[..., 1]], -1))
    e = q - s.geom_size[g, :2]
    dist = np.linalg.norm(np.maximum(e, 0), axis=-1) + np.minimum(e.max(-1), 0)   # box (ellipsoid: its box)
    free &= dist > cfg.robot_radius
  return free, xy


def test_deterministic_and_key_dependent(batch):
  again = scenes.scene_to_numpy(_sample(jax.random.PRNGKey(0)))
  for a, b in zip(batch, again):
    np.testing.assert_array_equal(a, b)
  assert not np.allclose(batch.geom_pos[0], batch.geom_pos[1])


def test_fixed_shapes_and_disabled_slots(batch):
  G = CFG.num_geoms
  assert batch.geom_pos.shape == (B, G, 3) and batch.geom_rgba.shape == (B, G, 4)
  assert batch.room_box.shape == (B, CFG.max_rooms, 4) and batch.door_pos.shape == (B, CFG.max_doors, 2)
  assert batch.obj_pos.shape == (B, CFG.max_objects, 2)
  assert (batch.geom_type == scenes.geom_types(CFG)).all()
  assert set(np.unique(batch.geom_type)) <= {scenes.BOX, scenes.ELLIPSOID}
  off = ~batch.geom_enabled
  assert off.any() and (batch.geom_pos[off][:, 2] == scenes.DISABLED_Z).all()
  on = batch.geom_enabled
  assert (batch.geom_size[on] > 0).all() and (batch.geom_pos[on][:, 2] > -0.1).all()
  labels = batch.geom_label
  assert (labels[:, :CFG.max_rooms] == 0).all() and (labels[:, CFG.max_rooms:CFG.max_rooms + CFG.max_walls] == 1).all()
  obj = batch.geom_object[:, CFG.max_rooms + CFG.max_walls:]
  assert (obj == np.repeat(np.arange(CFG.max_objects), CFG.geoms_per_object)).all()


def test_every_room_reachable_by_doors(batch):
  for i in range(B):
    s = one(batch, i)
    n = int(s.room_enabled.sum())
    assert 3 <= n <= CFG.max_rooms and s.room_enabled[:n].all()
    edges = s.door_rooms[s.door_enabled]
    assert (edges >= 0).all() and (edges[:, 0] != edges[:, 1]).all() and s.room_enabled[edges].all()
    seen, frontier = {0}, [0]
    while frontier:
      r = frontier.pop()
      for a, b in edges:
        for u, v in ((a, b), (b, a)):
          if u == r and v not in seen:
            seen.add(v), frontier.append(v)
    assert seen == set(range(n)), f'scene {i}: rooms {set(range(n)) - seen} unreachable'
    # rooms tile the apartment
    area = np.prod(s.room_box[:n, 2:] - s.room_box[:n, :2], -1).sum()
    np.testing.assert_allclose(area, CFG.apartment_size ** 2, rtol=1e-5)


def test_rooms_and_doors_navigable(batch):
  """A robot disc reaches every door centre and most of every room from room 0."""
  for i in range(8):
    s = one(batch, i)
    free, xy = free_grid(s, CFG)
    lab, _ = ndimage.label(free)
    res = CFG.apartment_size / free.shape[0]
    cell = lambda p: (int(p[1] / res), int(p[0] / res))
    doors = [cell(p) for p in s.door_pos[s.door_enabled]]
    ids = {lab[c] for c in doors}
    assert 0 not in ids and len(ids) == 1, f'scene {i}: door centres blocked or split {ids}'
    main = ids.pop()
    for r in np.nonzero(s.room_enabled)[0]:
      x0, y0, x1, y1 = s.room_box[r]
      inside = (xy[..., 0] > x0) & (xy[..., 0] < x1) & (xy[..., 1] > y0) & (xy[..., 1] < y1)
      frac = (lab[inside] == main).mean()
      assert frac > 0.35, f'scene {i} room {r}: only {frac:.2f} of it reachable'


def test_furniture_inside_its_room(batch):
  on = batch.obj_enabled
  assert on.mean() > 0.6
  for i, o in zip(*np.nonzero(on)):
    x0, y0, x1, y1 = batch.room_box[i, batch.obj_room[i, o]]
    x, y = batch.obj_pos[i, o]
    assert x0 < x < x1 and y0 < y < y1
    assert scenes.ROOM_FURNITURE[batch.room_type[i, batch.obj_room[i, o]], batch.obj_category[i, o]]


def test_vocabulary_and_colours(batch):
  on = batch.obj_enabled
  assert len(np.unique(batch.obj_category[on])) >= 10 and len(scenes.CATEGORIES) >= 10
  assert len(np.unique(batch.obj_colour[on])) >= 8 and len(scenes.COLOURS) >= 8
  assert len(set(scenes.ROOM_TYPES)) == 6
  r_on = batch.room_enabled
  assert (batch.room_floor_colour[r_on] != batch.room_wall_colour[r_on]).all()
  for i in range(B):
    cols = np.concatenate([batch.room_floor_colour[i][r_on[i]], batch.room_wall_colour[i][r_on[i]]])
    assert len(set(cols)) == len(cols), 'floor and wall colours differ across the rooms of a scene'
  # furniture never takes its room's floor or wall colour
  room = np.take_along_axis(batch.room_wall_colour, batch.obj_room, 1)
  assert (batch.obj_colour[on] != room[on]).all()


def test_small_preset_and_bad_config():
  cfg = get_sim_config('small')
  s = scenes.scene_to_numpy(jax.jit(lambda k: scenes.sample_scene(k, cfg))(jax.random.PRNGKey(5)))
  assert s.geom_pos.shape == (cfg.num_geoms, 3) and s.room_enabled.sum() >= 3
  with pytest.raises(ValueError, match='max_walls'):
    scenes.sample_scene(jax.random.PRNGKey(0), get_sim_config('tiny', max_walls=10))


def save_topdown(scene, cfg, path, tracks=()):
  """Test helper: writes a top-down PNG of one scene (and optional tracks) to path."""
  Image.fromarray(scenes.topdown_image(scene, cfg, tracks=tracks)).save(path)
  return path


def test_topdown_png(batch, tmp_path):
  out = pathlib.Path(os.environ.get('NAVID_TEST_IMAGES', tmp_path))
  out.mkdir(parents=True, exist_ok=True)
  for i in range(4):
    s = one(batch, i)
    p = save_topdown(s, CFG, out / f'scene_{i}.png', tracks=[np.array([[1.0, 1.0], [2.0, 1.5], [3.0, 3.0]])])
    img = np.asarray(Image.open(p))
    assert img.shape == (320, 320, 3) and len(np.unique(img.reshape(-1, 3), axis=0)) > 6
  assert 'room 0' in scenes.scene_summary(one(batch, 0))
