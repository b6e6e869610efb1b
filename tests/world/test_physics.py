"""MJX robot physics: CPU MuJoCo parity, walls stop and slide, per-world geometry, bad input.

Axis legend: B worlds, T primitives. All worlds run in ONE jitted, vmapped rollout (one
compile); each test reads its own world out of it.
"""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from sim import mjcf, physics, scenes
from sim.config import FORWARD, LEFT, RIGHT, STOP, get_sim_config

CFG = get_sim_config('tiny')
T = 16
R, W = CFG.max_rooms, CFG.max_walls
OBJ0 = R + W                                   # first furniture geom slot (a box)


def empty_scene(base):
  """The base scene with every geom disabled (numpy leaves)."""
  s = scenes.scene_to_numpy(base)
  pos = s.geom_pos.copy()
  pos[:] = (0.0, 0.0, scenes.DISABLED_Z)
  return s._replace(geom_pos=pos, geom_size=np.full_like(s.geom_size, 0.05),
                    geom_yaw=np.zeros_like(s.geom_yaw), geom_enabled=np.zeros_like(s.geom_enabled))


def with_box(s, slot, pos, half, yaw=0.0):
  gp, gs, gy, ge = s.geom_pos.copy(), s.geom_size.copy(), s.geom_yaw.copy(), s.geom_enabled.copy()
  gp[slot], gs[slot], gy[slot], ge[slot] = pos, half, yaw, True
  return s._replace(geom_pos=gp, geom_size=gs, geom_yaw=gy, geom_enabled=ge)


# name: (walls as (slot, pos, half), start pose, primitives)
FWD = [FORWARD] * T
WORLDS = {
    'wall_x2': ([(R, (2.0, 0.0, 1.25), (0.05, 5.0, 1.25))], (0.0, 0.0, 0.0), FWD),
    'wall_x2_angle': ([(R, (2.0, 0.0, 1.25), (0.05, 5.0, 1.25))], (0.5, 0.0, np.pi / 6), FWD),
    'wall_x3': ([(R, (3.0, 0.0, 1.25), (0.05, 5.0, 1.25))], (0.0, 0.0, 0.0), FWD),
    'thick_wall': ([(R, (2.5, 0.0, 1.25), (0.5, 5.0, 1.25))], (0.0, 0.0, 0.0), FWD),
    'furniture': ([(OBJ0, (1.5, 0.0, 0.45), (0.3, 0.3, 0.45))], (0.0, 0.0, 0.0), FWD),
    'free': ([], (0.0, 0.0, 0.0), [FORWARD, LEFT, FORWARD, RIGHT, RIGHT, FORWARD, STOP, FORWARD] * 2),
    'bad_ids': ([], (0.0, 0.0, 0.0), [7, -1, FORWARD, 99] * 4),
    'nan_pose': ([], (np.nan, 0.0, 0.0), FWD),
    'room_corner': ([(R, (2.0, 0.0, 1.25), (0.05, 5.0, 1.25)), (R + 1, (0.0, 1.0, 1.25), (5.0, 0.05, 1.25))],
                    (1.0, 0.0, np.pi / 4), [FORWARD] * 8 + [LEFT] * 6 + [FORWARD] * 2),
}
NAMES = list(WORLDS)


N_WALK = 4                                     # extra sampled apartments, forward-heavy walks


@pytest.fixture(scope='module')
def sampled():
  return jax.jit(lambda k: scenes.sample_scene(k, CFG))(jax.random.PRNGKey(7))


@pytest.fixture(scope='module')
def walk_scenes():
  return jax.jit(lambda k: scenes.sample_scenes(k, N_WALK, CFG))(jax.random.PRNGKey(11))


@pytest.fixture(scope='module')
def batch(sampled, walk_scenes):
  """All worlds: the synthetic ones above, plus sampled apartments with random walks."""
  base = empty_scene(sampled)
  worlds, poses, prims = [], [], []
  for name in NAMES:
    boxes, pose, seq = WORLDS[name]
    s = base
    for slot, p, h in boxes:
      s = with_box(s, slot, p, h)
    worlds.append(s), poses.append(pose), prims.append(seq)
  room = scenes.scene_to_numpy(sampled).room_box[0]
  worlds.append(scenes.scene_to_numpy(sampled))
  poses.append(((room[0] + room[2]) / 2, (room[1] + room[3]) / 2, 0.3))
  prims.append(np.random.RandomState(0).choice([FORWARD, FORWARD, LEFT, RIGHT], T))
  for i in range(N_WALK):
    s = jax.tree.map(lambda x: np.asarray(x[i]), walk_scenes)
    room = s.room_box[0]
    worlds.append(s)
    poses.append(((room[0] + room[2]) / 2, (room[1] + room[3]) / 2, 1.1 * i))
    prims.append(np.random.RandomState(1 + i).choice([FORWARD] * 4 + [LEFT], T))
  stacked = jax.tree.map(lambda *x: jnp.asarray(np.stack(x)), *worlds)
  mx = mjcf.put_template(CFG)

  @jax.jit
  def run(sc, pose, seq):
    def one(s, p, q):
      m = mjcf.world_model(mx, s)
      return physics.rollout(m, physics.make_data(m, p), q, CFG)[1]
    return jax.vmap(one)(sc, pose, seq)

  out = run(stacked, jnp.asarray(poses, jnp.float32), jnp.asarray(np.array(prims), jnp.int32))
  return dict(worlds=worlds, poses=np.asarray(poses), prims=np.array(prims), out=np.asarray(out),
              names=NAMES + ['sampled'] + [f'walk{i}' for i in range(N_WALK)])


def get(batch, name):
  return batch['out'][batch['names'].index(name)]


def cpu_rollout(scene, pose, prims):
  """Reference: the same control on CPU MuJoCo (mj_step), poses f32[T,3]."""
  m = mjcf.scene_to_mjmodel(scene, CFG)
  d = mujoco.MjData(m)
  d.qpos[:3] = pose
  out = []
  for p in prims:
    if 0 <= p < 4 and np.isfinite(d.qpos[:3]).all():
      cmd = np.asarray(physics.command(jnp.asarray(d.qpos[:3], jnp.float32), p, CFG))
      if np.any(cmd != 0):
        for v in np.asarray(physics.substep_velocities(cmd, CFG)):
          d.qvel[:3] = v
          d.ctrl[:] = v
          mujoco.mj_step(m, d)
        d.qpos[2] = np.arctan2(np.sin(d.qpos[2]), np.cos(d.qpos[2]))
        d.qvel[:] = 0
    out.append(d.qpos[:3].copy())
  return np.array(out)


def test_mjx_matches_cpu_mujoco(batch):
  for i, name in enumerate(batch['names']):
    if name == 'nan_pose':
      continue
    ref = cpu_rollout(batch['worlds'][i], batch['poses'][i], batch['prims'][i])
    np.testing.assert_allclose(batch['out'][i][:, :2], ref[:, :2], atol=2e-3, err_msg=name)
    dyaw = (batch['out'][i][:, 2] - ref[:, 2] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(dyaw, 0.0, atol=2e-3, err_msg=name)


def test_free_space_moves_exactly(batch):
  poses, turn = get(batch, 'free'), np.deg2rad(CFG.turn_deg)
  np.testing.assert_allclose(poses[0], [0.25, 0.0, 0.0], atol=1e-5)
  np.testing.assert_allclose(poses[1], [0.25, 0.0, turn], atol=1e-5)
  np.testing.assert_allclose(poses[2], [0.25 + 0.25 * np.cos(turn), 0.25 * np.sin(turn), turn], atol=1e-5)
  np.testing.assert_allclose(poses[4, 2], -turn, atol=1e-5)
  np.testing.assert_allclose(poses[6], poses[5], atol=0)        # STOP: no motion


def test_forward_into_wall_stops_at_wall(batch):
  x = get(batch, 'wall_x2')[:, 0]
  face = 2.0 - 0.05 - CFG.robot_radius
  assert x.max() <= face + 0.01, f'base passed the wall: x = {x.max()}, wall contact at {face}'
  assert x[-1] >= face - 0.01, f'base stopped short of the wall: x = {x[-1]}, contact at {face}'
  np.testing.assert_allclose(np.diff(x[-4:]), 0.0, atol=1e-3)   # pushing on does not creep through
  np.testing.assert_allclose(get(batch, 'wall_x2')[:, 1:], 0.0, atol=1e-4)


def test_slides_along_wall_at_an_angle(batch):
  p = get(batch, 'wall_x2_angle')
  face = 2.0 - 0.05 - CFG.robot_radius
  assert p[:, 0].max() <= face + 0.01
  in_contact = p[:, 0] > face - 0.005
  assert in_contact.sum() >= 4
  dy = np.diff(p[:, 1])[in_contact[1:] & in_contact[:-1]]
  np.testing.assert_allclose(dy, CFG.forward_m * np.sin(np.pi / 6), atol=2e-3)   # tangential part kept
  np.testing.assert_allclose(p[:, 2], np.pi / 6, atol=1e-5)


def test_corner_holds_in_both_directions(batch):
  p = get(batch, 'room_corner')
  assert p[:, 0].max() <= 2.0 - 0.05 - CFG.robot_radius + 0.01
  assert p[:, 1].max() <= 1.0 - 0.05 - CFG.robot_radius + 0.01


def test_per_world_geometry(batch):
  """Same template, different walls per world: different stopping points, sizes respected."""
  stop = lambda n: get(batch, n)[-1, 0]
  np.testing.assert_allclose(stop('wall_x2'), 2.0 - 0.05 - CFG.robot_radius, atol=0.01)
  np.testing.assert_allclose(stop('wall_x3'), 3.0 - 0.05 - CFG.robot_radius, atol=0.01)
  np.testing.assert_allclose(stop('thick_wall'), 2.0 - CFG.robot_radius, atol=0.01)   # per-world size
  np.testing.assert_allclose(stop('furniture'), 1.2 - CFG.robot_radius, atol=0.01)    # furniture slot


def test_out_of_range_primitive_is_a_no_op(batch):
  p = get(batch, 'bad_ids')
  np.testing.assert_allclose(p[:2], 0.0, atol=0)
  np.testing.assert_allclose(p[2], [0.25, 0.0, 0.0], atol=1e-5)
  np.testing.assert_allclose(p[3], p[2], atol=0)
  with pytest.raises(ValueError, match='out of range'):
    physics.check_primitive(np.array([1, 7]))
  physics.check_primitive(np.array([0, 1, 2, 3]))


def test_nan_pose_is_not_stepped(batch):
  p = get(batch, 'nan_pose')
  assert np.isnan(p[:, 0]).all() and (p[:, 1:] == 0).all(), 'NaN pose must stay as given, never stepped'
  assert np.isfinite(get(batch, 'wall_x2')).all()               # other worlds of the batch unaffected
  with pytest.raises(ValueError, match='finite'):
    physics.check_pose([np.nan, 0.0, 0.0])


def test_sampled_apartment_stays_inside(batch, sampled):
  p = get(batch, 'sampled')
  assert np.isfinite(p).all()
  size = CFG.apartment_size
  assert (p[:, :2] > CFG.robot_radius).all() and (p[:, :2] < size - CFG.robot_radius).all()


def footprint_clearance(scene, xy):
  """Min over colliding boxes of the 2D distance from xy to the box footprint, minus the
  robot radius (numpy, independent of sim.physics): < 0 means the base overlaps a box."""
  s = scenes.scene_to_numpy(scene)
  out = np.inf
  for g in mjcf.colliding_slots(CFG):
    if not s.geom_enabled[g]:
      continue
    c, sn = np.cos(s.geom_yaw[g]), np.sin(s.geom_yaw[g])
    rel = np.asarray(xy, np.float64) - s.geom_pos[g, :2]
    local = np.array([c * rel[0] + sn * rel[1], -sn * rel[0] + c * rel[1]])
    e = np.abs(local) - s.geom_size[g, :2]
    out = min(out, np.linalg.norm(np.maximum(e, 0.0)) + min(e.max(), 0.0))
  return out - CFG.robot_radius


def test_never_inside_furniture_or_walls(batch):
  """After every primitive of the sampled walks the base overlaps no box by over 1 cm."""
  walks = ['sampled'] + [f'walk{i}' for i in range(N_WALK)]
  touching = 0
  for name in walks:
    i = batch['names'].index(name)
    for p in batch['out'][i]:
      gap = footprint_clearance(batch['worlds'][i], p[:2])
      assert gap >= -0.01, f'{name}: base {gap:.3f} m inside an obstacle at {p}'
      touching += gap < 0.02
  assert touching >= 3, f'walks should reach obstacles; only {touching} poses in contact'


def test_contact_boxes_are_the_nearest_obstacles(sampled):
  """with_contacts picks the K nearest footprints in reach, nearest first; boxes above the
  robot or out of reach never take a contact box; unused contact boxes are parked."""
  K, reach = CFG.contact_slots, physics.contact_reach(CFG)
  gaps = [0.20, 0.16, 0.24, 0.18, 0.22, reach + 0.05]   # footprint distances from the origin
  def ring(n):
    s = empty_scene(sampled)
    for i, g in enumerate(gaps[:n]):             # box i faces the origin from angle 60 i deg
      a = np.deg2rad(60 * i)
      s = with_box(s, R + i, ((g + 0.1) * np.cos(a), (g + 0.1) * np.sin(a), 0.5), (0.1, 0.05, 0.5), a)
    return with_box(s, OBJ0, (0.0, 0.0, 1.6), (0.3, 0.3, 0.2))   # above the capsule: ignored
  cm = mjcf.put_contact_model(CFG)

  @jax.jit
  def pick(scene):
    boxes = physics.obstacles(mjcf.world_model(mjcf.put_template(CFG), scene), CFG)
    return physics.with_contacts(cm, boxes, jnp.zeros(2), CFG).geom_pos[:K]

  for n in (len(gaps), 2):
    s = ring(n)
    want = [R + i for i in np.argsort(gaps[:n]) if gaps[i] <= reach][:K]
    got = np.asarray(pick(s))
    np.testing.assert_allclose(got[:len(want)], s.geom_pos[want], atol=1e-6, err_msg=f'{n} boxes')
    assert (got[len(want):, 2] == scenes.DISABLED_Z).all(), f'{n} boxes: unused contact boxes not parked'
  assert len([g for g in gaps if g <= reach]) > K          # the first ring overflows K
  assert mjcf.contact_mjmodel(CFG).ngeom == K + 1


def test_world_fields_match_compiled_model(sampled):
  """The per-world fields, derived ones included, equal what MuJoCo's compiler makes."""
  m = mjcf.scene_to_mjmodel(sampled, CFG)
  fields = mjcf.world_fields(mjcf.put_template(CFG), sampled)
  for k in mjcf.WORLD_FIELDS:
    np.testing.assert_allclose(np.asarray(fields[k]), getattr(m, k), atol=1e-5, err_msg=k)
  assert m.ngeom == CFG.num_geoms + 1 and m.nu == 3 and m.body_geomnum[mjcf.ROBOT_BODY] == 1
  with pytest.raises(ValueError, match='geom_type'):
    bad = scenes.scene_to_numpy(sampled)
    mjcf.scene_to_mjmodel(bad._replace(geom_type=np.zeros_like(bad.geom_type) + 2), CFG)


def test_batched_model_rays_see_per_world_walls(sampled):
  """mjx.ray in the batched model hits each world's own wall (pos and size per world)."""
  base = empty_scene(sampled)
  worlds = [with_box(base, R, (2.0, 0.0, 1.25), (0.05, 5.0, 1.25)),
            with_box(base, R, (3.5, 0.0, 1.25), (0.5, 5.0, 1.25))]
  stacked = jax.tree.map(lambda *x: jnp.asarray(np.stack(x)), *worlds)
  mxb, in_axes = mjcf.batched_mjx_model(stacked, CFG)
  d = mjx.make_data(mjcf.put_template(CFG))
  pnt, vec = jnp.array([0.0, 0.0, 1.0]), jnp.array([1.0, 0.0, 0.0])

  def ray(m):
    dd = mjx.kinematics(m, d)
    return mjx.ray(m, dd, pnt, vec, bodyexclude=mjcf.ROBOT_BODY)
  dist, gid = jax.jit(jax.vmap(ray, in_axes=(in_axes,)))(mxb)
  np.testing.assert_allclose(np.asarray(dist), [1.95, 3.0], atol=1e-5)
  np.testing.assert_array_equal(np.asarray(gid), [R, R])
