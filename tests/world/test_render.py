"""Tests of sim.render: parity with MuJoCo's C ray caster, shading, jit, PNG frames.

Axis legend: B worlds, H rows, W columns, P pixels, G geoms.
"""
import dataclasses
import os
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from PIL import Image

from sim import mjcf
from sim import render as R
from sim import render_warp as RW
from sim import scenes as S
from sim.config import SimConfig, get_sim_config
from sim.scenes import Scene

CFG = SimConfig(max_rooms=2, max_walls=5, max_objects=3, geoms_per_object=2, image_size=32)

# Hand-made room: (type, pos, size, yaw, rgba, label); slot order floors, walls, furniture.
_B, _S, _C, _E = R.BOX, R.SPHERE, R.CAPSULE, R.ELLIPSOID
_GEOMS = [
    (_B, (1.5, 2.5, -0.05), (1.5, 2.5, 0.05), 0.0, (0.55, 0.40, 0.25, 1), 0),   # floor A (wood)
    (_B, (4.5, 2.5, -0.05), (1.5, 2.5, 0.05), 0.0, (0.60, 0.60, 0.62, 1), 0),   # floor B (tile)
    (_B, (0.0, 2.5, 1.25), (0.05, 2.5, 1.25), 0.0, (0.85, 0.80, 0.65, 1), 1),   # west wall
    (_B, (6.0, 2.5, 1.25), (0.05, 2.5, 1.25), 0.0, (0.65, 0.75, 0.85, 1), 1),   # east wall
    (_B, (3.0, 5.0, 1.25), (3.0, 0.05, 1.25), 0.0, (0.85, 0.80, 0.65, 1), 1),   # north wall
    (_B, (3.0, 0.0, 1.25), (0.05, 3.0, 1.25), np.pi / 2, (0.70, 0.85, 0.70, 1), 1),  # south, yawed
    (_B, (3.0, 3.8, 1.25), (0.6, 0.05, 1.25), 0.3, (0.80, 0.55, 0.55, 1), 1),   # partition, yawed
    (_B, (2.0, 3.0, 0.4), (0.5, 0.3, 0.4), 0.6, (0.60, 0.30, 0.10, 1), 3),      # table
    (_S, (4.2, 1.5, 0.5), (0.5, 0.0, 0.0), 0.0, (0.10, 0.60, 0.20, 1), 4),      # plant
    (_C, (4.6, 3.4, 0.8), (0.25, 0.5, 0.0), 0.0, (0.20, 0.30, 0.80, 1), 5),     # bin
    (_C, (3.0, 2.2, 2.0), (0.12, 0.25, 0.0), 0.0, (0.95, 0.90, 0.30, 1), 6),    # hanging lamp
    (_E, (1.3, 1.2, 0.6), (0.6, 0.3, 0.4), 1.0, (0.80, 0.20, 0.20, 1), 7),      # pouf
    (_B, (0.0, 0.0, -100.0), (0.2, 0.2, 0.2), 0.0, (1.0, 0.0, 1.0, 1), 8),      # disabled slot
]
_DISABLED = {len(_GEOMS) - 1}
POSES = np.array([[1.0, 2.5, 0.0], [5.0, 4.0, np.pi * 1.2], [3.0, 1.0, np.pi / 2],
                  [0.6, 0.6, 0.8], [5.5, 0.5, 2.4], [2.8, 2.0, -0.4]], np.float32)


def toy_scene() -> Scene:
  """One hand-made Scene (G = len(_GEOMS)); room/door/object fields are placeholders."""
  typ, pos, size, yaw, rgba, label = zip(*_GEOMS)
  g = len(_GEOMS)
  z = lambda *s, dt=np.float32: jnp.zeros(s, dt)
  return Scene(
      geom_type=jnp.array(typ, jnp.int32), geom_pos=jnp.array(pos, jnp.float32),
      geom_size=jnp.array(size, jnp.float32), geom_yaw=jnp.array(yaw, jnp.float32),
      geom_rgba=jnp.array(rgba, jnp.float32),
      geom_enabled=jnp.array([i not in _DISABLED for i in range(g)]),
      geom_label=jnp.array(label, jnp.int32), geom_object=jnp.full((g,), -1, jnp.int32),
      room_box=z(2, 4), room_type=z(2, dt=np.int32), room_enabled=z(2, dt=bool),
      room_floor_colour=z(2, dt=np.int32), room_wall_colour=z(2, dt=np.int32),
      door_pos=z(1, 2), door_rooms=z(1, 2, dt=np.int32), door_enabled=z(1, dt=bool),
      obj_pos=z(1, 2), obj_yaw=z(1), obj_category=z(1, dt=np.int32),
      obj_colour=z(1, dt=np.int32), obj_room=z(1, dt=np.int32), obj_enabled=z(1, dt=bool))


def scene_mjcf(scene: Scene) -> tuple[mujoco.MjModel, np.ndarray]:
  """A CPU MjModel of one scene and the map slot -> MjModel geom id (f-named geoms)."""
  names = {R.BOX: 'box', R.SPHERE: 'sphere', R.CAPSULE: 'capsule', R.ELLIPSOID: 'ellipsoid'}
  lines = []
  for i, (t, p, s, y, c) in enumerate(zip(*[np.asarray(a, np.float64) for a in (
      scene.geom_type, scene.geom_pos, scene.geom_size, scene.geom_yaw, scene.geom_rgba)])):
    n = {R.SPHERE: 1, R.CAPSULE: 2}.get(int(t), 3)
    f = lambda v: ' '.join(repr(float(x)) for x in np.atleast_1d(v))
    lines.append(f'<geom name="g{i}" type="{names[int(t)]}" pos="{f(p)}" size="{f(s[:n])}" '
                 f'euler="0 0 {f(y)}" rgba="{f(c)}"/>')
  lines.append(f'<camera name="robot" pos="0 0 {CFG.camera_height}" fovy="{CFG.fov_deg}" '
               'xyaxes="0 -1 0 0 0 1"/><light pos="3 2.5 2.4" dir="0 0 -1" directional="true"/>')
  xml = ('<mujoco><compiler angle="radian"/><worldbody>' + '\n'.join(lines)
         + '</worldbody></mujoco>')
  m = mujoco.MjModel.from_xml_string(xml)
  ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f'g{i}')
                  for i in range(len(lines) - 1)])
  return m, ids


def mj_ray_frame(m, slot_of_mj, pose, cfg, bodyexclude=-1):
  """mj_ray through every pixel: distance f64[P] (inf: miss) and our slot i32[P] (-1: miss)."""
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  origin, dirs = R.world_rays(jnp.asarray(pose), cfg)
  origin, dirs = np.asarray(origin, np.float64), np.asarray(dirs, np.float64)
  dist, slot = np.full(len(dirs), np.inf), np.full(len(dirs), -1, np.int32)
  gid = np.zeros(1, np.int32)
  for p, v in enumerate(dirs):
    x = mujoco.mj_ray(m, d, origin, v / np.linalg.norm(v), None, 1, bodyexclude, gid)
    if x >= 0:
      dist[p], slot[p] = x, slot_of_mj.get(int(gid[0]), -2)
  return dist, slot


def assert_parity(depth, gid, ref_depth, ref_gid, what=''):
  depth, gid = np.asarray(depth).ravel(), np.asarray(gid).ravel()
  same = gid == ref_gid
  assert same.mean() >= 0.995, (
      f'{what}: geom id agrees on {same.mean():.4f} of pixels, expected >= 0.995; '
      f'first mismatches (ours, mj_ray): {list(zip(gid[~same][:5], ref_gid[~same][:5]))}')
  hit = same & (gid >= 0)
  err = np.abs(depth[hit] - ref_depth[hit])
  assert err.max(initial=0.0) <= 1e-3, f'{what}: depth error {err.max():.2e} m, expected <= 1e-3'


REAL_CFG = get_sim_config('tiny', image_size=24)


@pytest.fixture(scope='module')
def real():
  """Sampled apartments, one view per (scene, enabled room): scene index i32[V], poses f32[V,3]."""
  scenes = S.sample_scenes(jax.random.key(7), 3, REAL_CFG)
  box, on = np.asarray(scenes.room_box), np.asarray(scenes.room_enabled)
  idx, poses = [], []
  for b in range(box.shape[0]):
    for r in np.flatnonzero(on[b]):
      idx.append(b)
      poses.append(((box[b, r, 0] + box[b, r, 2]) / 2, (box[b, r, 1] + box[b, r, 3]) / 2,
                    1.3 * r + 0.7 * b))
  idx = np.array(idx)
  views = jax.tree.map(lambda x: x[idx], scenes)
  return scenes, idx, np.array(poses, np.float32), R.render_batch(views, jnp.asarray(poses), REAL_CFG)


def test_parity_with_mj_ray_on_sampled_scenes(real):
  """The real template (`sim.mjcf`): geom id == scene slot, robot body excluded."""
  scenes, idx, poses, frames = real
  models = {}
  for v, b in enumerate(idx):
    if b not in models:
      models[b] = mjcf.scene_to_mjmodel(jax.tree.map(lambda x: np.asarray(x[b]), scenes), REAL_CFG)
    slot_of_mj = {g: g for g in range(REAL_CFG.num_geoms)}
    ref_depth, ref_gid = mj_ray_frame(models[b], slot_of_mj, poses[v], REAL_CFG, mjcf.ROBOT_BODY)
    assert_parity(frames.depth[v], frames.geom_id[v], ref_depth, ref_gid, f'scene {b} pose {poses[v]}')
  assert np.asarray(frames.geom_id >= REAL_CFG.max_rooms + REAL_CFG.max_walls).any(), 'no furniture seen'


def test_layout_boxes_first_matches_generic(real):
  """The box-only path for floor/wall slots equals the all-types path."""
  scenes, idx, poses, _ = real
  one = jax.tree.map(lambda x: x[idx[0]], scenes)
  origin, dirs = R.world_rays(jnp.asarray(poses[0]), REAL_CFG)
  cast = jax.jit(R.cast, static_argnames='n_box')
  t0, g0 = cast(one, origin, dirs, n_box=0)
  t1, g1 = cast(one, origin, dirs, n_box=REAL_CFG.max_rooms + REAL_CFG.max_walls)
  np.testing.assert_array_equal(np.asarray(g0), np.asarray(g1))
  np.testing.assert_allclose(np.asarray(t0), np.asarray(t1), rtol=1e-6)
  assert (S.geom_types(REAL_CFG)[:REAL_CFG.max_rooms + REAL_CFG.max_walls] == R.BOX).all()
  # render's split (every layout box slot, furniture parts too) equals the generic path.
  boxes = R.layout_boxes(REAL_CFG)
  assert boxes.sum() > REAL_CFG.max_rooms + REAL_CFG.max_walls and not boxes.all()
  frame = jax.jit(R.render, static_argnames='cfg')(one, jnp.asarray(poses[0]), REAL_CFG)
  np.testing.assert_array_equal(np.asarray(frame.geom_id).ravel(), np.asarray(g0))
  np.testing.assert_allclose(np.asarray(frame.depth).ravel(), np.asarray(t0), rtol=1e-6)


@pytest.mark.skipif(not RW.warp_available(), reason='warp-lang not installed')
def test_warp_backend_agrees(real):
  """MJX's Warp renderer over the same (per-world different) scenes: ids and depth."""
  scenes, idx, poses, frames = real
  template = mjcf.scene_to_mjmodel(jax.tree.map(lambda x: np.asarray(x[0]), scenes), REAL_CFG)
  cam = mujoco.mj_name2id(template, mujoco.mjtObj.mjOBJ_CAMERA, 'eye')
  rw = RW.make_warp_renderer(template, np.arange(REAL_CFG.num_geoms), REAL_CFG, len(idx), cam)
  views = jax.tree.map(lambda x: x[idx], scenes)
  out = RW.render_warp(rw, views, jnp.asarray(poses), REAL_CFG)
  assert out.rgb.shape == frames.rgb.shape and out.rgb.dtype == jnp.uint8
  for v in range(len(idx)):
    assert_parity(out.depth[v], out.geom_id[v], np.asarray(frames.depth[v]).ravel(),
                  np.asarray(frames.geom_id[v]).ravel(), f'warp vs jax, view {v}')


@pytest.fixture(scope='module')
def scene():
  return toy_scene()


@pytest.fixture(scope='module')
def frames(scene):
  b = len(POSES)
  scenes = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), scene)
  return R.render_batch(scenes, jnp.asarray(POSES), CFG)


def test_shapes_and_dtypes(frames):
  n = CFG.image_size
  assert frames.rgb.shape == (len(POSES), n, n, 3) and frames.rgb.dtype == jnp.uint8
  assert frames.depth.shape == (len(POSES), n, n) and frames.depth.dtype == jnp.float32
  assert frames.geom_id.shape == (len(POSES), n, n) and frames.geom_id.dtype == jnp.int32


def test_camera_convention_matches_mujoco_camera():
  """Our rays are those of a MuJoCo camera with xyaxes (sin, -cos, 0, 0, 0, 1)."""
  yaw = 0.7
  _, rot = R.camera_frame(jnp.array([0.0, 0.0, yaw]), CFG)
  xml = (f'<mujoco><worldbody><camera name="c" pos="0 0 1" fovy="{CFG.fov_deg}" '
         f'xyaxes="{np.sin(yaw)} {-np.cos(yaw)} 0 0 0 1"/></worldbody></mujoco>')
  m = mujoco.MjModel.from_xml_string(xml)
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  np.testing.assert_allclose(np.asarray(rot), d.cam_xmat[0].reshape(3, 3), atol=1e-6)
  _, dirs = R.world_rays(jnp.array([0.0, 0.0, yaw]), CFG)
  centre = np.asarray(dirs).reshape(CFG.image_size, CFG.image_size, 3)[15:17, 15:17].mean((0, 1))
  np.testing.assert_allclose(centre / np.linalg.norm(centre), [np.cos(yaw), np.sin(yaw), 0],
                             atol=1e-6)


@pytest.mark.parametrize('i', range(len(POSES)))
def test_parity_with_mj_ray(scene, frames, i):
  m, ids = scene_mjcf(scene)
  slot_of_mj = {int(g): s for s, g in enumerate(ids)}
  ref_depth, ref_gid = mj_ray_frame(m, slot_of_mj, POSES[i], CFG)
  assert (ref_gid >= 0).mean() > 0.3, 'pose sees too little to be a test'
  assert_parity(frames.depth[i], frames.geom_id[i], ref_depth, ref_gid, f'pose {POSES[i]}')


def test_every_geom_type_is_seen(frames):
  seen = set(np.unique(np.asarray(frames.geom_id)).tolist())
  for slot, (t, *_rest) in enumerate(_GEOMS):
    if slot in _DISABLED:
      assert slot not in seen, 'a disabled slot was hit'
    else:
      assert slot in seen, f'slot {slot} (type {t}) never seen in the test poses'


def test_misses_are_ceiling(frames):
  miss = np.asarray(frames.geom_id) < 0
  assert miss.any(), 'expected some sky/ceiling above the walls'
  assert np.isinf(np.asarray(frames.depth)[miss]).all()
  sky = np.round(R.MISS_RGB * 255).astype(np.uint8)
  np.testing.assert_array_equal(np.asarray(frames.rgb)[miss], np.broadcast_to(sky, (miss.sum(), 3)))


def test_shading_separates_geoms(frames):
  """Different geoms read apart: mean colours differ; a wall's faces differ in brightness."""
  rgb, gid = np.asarray(frames.rgb, np.float32), np.asarray(frames.geom_id)
  means = {g: rgb[gid == g].mean(0) for g in np.unique(gid) if g >= 0}
  keys = sorted(means)
  for a in keys:
    for b in keys:
      if a < b and _GEOMS[a][4] != _GEOMS[b][4]:
        assert np.abs(means[a] - means[b]).max() > 8, f'slots {a} and {b} look alike'
  assert rgb.std() > 20, 'image is nearly flat'


def test_jit_equals_no_jit(scene):
  pose = jnp.asarray(POSES[0])
  with jax.disable_jit():
    ref = R.render(scene, pose, CFG)
  out = jax.jit(R.render, static_argnames='cfg')(scene, pose, CFG)
  np.testing.assert_array_equal(np.asarray(out.geom_id), np.asarray(ref.geom_id))
  np.testing.assert_allclose(np.asarray(out.depth), np.asarray(ref.depth), rtol=1e-5)
  assert np.abs(np.asarray(out.rgb, int) - np.asarray(ref.rgb, int)).max() <= 1


def test_chunked_equals_vmapped(scene, frames):
  b = len(POSES)
  scenes = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), scene)
  rgb = R.render_batch(scenes, jnp.asarray(POSES), CFG, chunk=4, rgb_only=True)
  np.testing.assert_array_equal(np.asarray(rgb), np.asarray(frames.rgb))


def test_bad_input_is_rejected(scene):
  with pytest.raises(ValueError, match='pose must be'):
    R.render(scene, jnp.zeros(2), CFG)
  with pytest.raises(ValueError, match='poses must be'):
    R.render_batch(jax.tree.map(lambda x: x[None], scene), jnp.zeros((1, 2)), CFG)


def test_writes_png_frames_of_sampled_scenes(real, tmp_path):
  scenes, idx, poses, _ = real
  cfg = dataclasses.replace(REAL_CFG, image_size=96)
  views = jax.tree.map(lambda x: x[idx], scenes)
  rgb = np.asarray(R.render_batch(views, jnp.asarray(poses), cfg, rgb_only=True))
  path = tmp_path / 'render_sampled.png'
  if os.environ.get('NAVID_RENDER_PNG_DIR'):
    path = pathlib.Path(os.environ['NAVID_RENDER_PNG_DIR']) / path.name
  Image.fromarray(np.concatenate(list(rgb), axis=1)).save(path)
  assert Image.open(path).size == (len(idx) * 96, 96)


def test_writes_png_frames(scene, tmp_path):
  cfg = dataclasses.replace(CFG, image_size=96)
  b = len(POSES)
  scenes = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), scene)
  rgb = np.asarray(R.render_batch(scenes, jnp.asarray(POSES), cfg, rgb_only=True))
  sheet = np.concatenate(list(rgb), axis=1)                       # [H, B*W, 3]
  path = tmp_path / 'render_toy.png'
  if os.environ.get('NAVID_RENDER_PNG_DIR'):                        # to look at them
    path = pathlib.Path(os.environ['NAVID_RENDER_PNG_DIR']) / path.name
  Image.fromarray(sheet).save(path)
  assert Image.open(path).size == (b * cfg.image_size, cfg.image_size)
