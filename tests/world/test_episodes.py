"""Episodes and splits: determinism, disjoint scene pools, valid starts/goals/waypoints."""
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import navtest_helpers as H  # noqa: E402

from sim import episodes, geodesic
from sim.config import get_sim_config
from sim.scenes import sample_scene

CFG = get_sim_config('tiny')


@pytest.fixture(scope='module')
def batch():
  return H.episode_batch(CFG)


def _row(tree, i):
  return jax.tree.map(lambda x: x[i], tree)


def test_same_key_same_scene_and_episode(batch):
  sids, idx, scenes, eps = batch
  # The same (split, index) in another order, batch size and call -> identical arrays.
  pick = np.random.default_rng(0).permutation(len(sids))
  _, _, s2, e2 = H.episode_batch(CFG, order=pick)   # same program: no second compile
  for a, b in zip(jax.tree.leaves((scenes, eps)), jax.tree.leaves((s2, e2))):
    np.testing.assert_array_equal(a[pick], np.asarray(b))
  # Different indices of a split give different episodes.
  assert len({tuple(np.round(s, 4)) for s in eps.start}) == len(eps.start)


def test_split_scene_pools_disjoint():
  ids = jnp.arange(CFG.num_train_scenes)
  key_of = jax.jit(jax.vmap(lambda s, i: jax.random.key_data(episodes.split_keys(s, i, CFG)[0])))
  train = np.asarray(key_of(jnp.zeros_like(ids), ids))
  n_unseen = CFG.num_val_unseen_scenes
  for split in ('val_unseen', 'val_unseen_rxr', 'objectnav'):
    sid = episodes.split_id(split)
    k = np.asarray(key_of(jnp.full(3 * n_unseen, sid), jnp.arange(3 * n_unseen)))
    assert not ({tuple(x) for x in k} & {tuple(x) for x in train}), f'{split} shares train scenes'
  # val_seen draws only train scenes; unseen and rxr draw the same pool of 11.
  vs = np.asarray(key_of(jnp.full(200, 1), jnp.arange(200)))
  assert {tuple(x) for x in vs} <= {tuple(x) for x in train}
  vu = {tuple(x) for x in np.asarray(key_of(jnp.full(50, 2), jnp.arange(50)))}
  vr = {tuple(x) for x in np.asarray(key_of(jnp.full(50, 3), jnp.arange(50)))}
  assert vu == vr and len(vu) == n_unseen
  # Episode keys never repeat across splits.
  ek = jax.jit(jax.vmap(lambda s, i: jax.random.key_data(episodes.split_keys(s, i, CFG)[1])))
  all_ep = np.asarray(ek(jnp.repeat(jnp.arange(5), 40), jnp.tile(jnp.arange(40), 5)))
  assert len({tuple(x) for x in all_ep}) == len(all_ep)


def test_unseen_scenes_differ_from_every_train_scene(batch):
  sids, idx, scenes, eps = batch
  train = scenes.geom_pos[sids == 0].reshape(int((sids == 0).sum()), -1)
  assert sorted(eps.scene_id[sids == 0]) == list(range(CFG.num_train_scenes))
  unseen = scenes.geom_pos[sids == 2].reshape(int((sids == 2).sum()), -1)
  dist = np.abs(train[:, None] - unseen[None]).max(-1)
  assert dist.min() > 1e-3, 'a val_unseen scene equals a train scene'
  # val_seen episodes are in train scenes (identical geometry), with new episodes.
  seen = scenes.geom_pos[sids == 1].reshape(int((sids == 1).sum()), -1)
  assert (np.abs(seen[:, None] - train[None]).max(-1).min(-1) == 0).all()
  train_starts = {tuple(x) for x in np.round(eps.start[sids == 0], 4)}
  assert not ({tuple(x) for x in np.round(eps.start[sids == 1], 4)} & train_starts)


def test_episode_geometry(batch):
  sids, idx, scenes, eps = batch
  assert eps.valid.all(), f'invalid episodes at {np.nonzero(~eps.valid)[0]}'
  occ_fn = jax.jit(jax.vmap(lambda s: geodesic.occupancy_grid(s, CFG)))
  occ = np.asarray(occ_fn(jax.tree.map(jnp.asarray, scenes)))
  fields = jax.jit(jax.vmap(lambda o, g: geodesic.distance_field(o, g, CFG)))(
      jnp.asarray(occ), jnp.asarray(eps.goal))
  at = jax.jit(jax.vmap(jax.vmap(lambda f, p: geodesic.distance_at(f, p, CFG), (None, 0))))
  d_wp = np.asarray(at(fields, jnp.asarray(eps.waypoints)))                 # [B,Wp]
  d_start = np.asarray(at(fields, jnp.asarray(eps.start[:, None, :2])))[:, 0]
  for b in range(len(sids)):
    sc, ep = _row(scenes, b), _row(eps, b)
    n = int(ep.n_waypoints)
    assert 1 <= n <= CFG.max_waypoints
    for name, xy, room in (('start', ep.start[:2], ep.start_room), ('goal', ep.goal, ep.goal_room)):
      cell = (xy / CFG.grid_res).astype(int)
      assert not occ[b, cell[1], cell[0]], f'episode {b}: {name} {xy} is occupied'
      x0, y0, x1, y1 = sc.room_box[room]
      assert x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1, f'episode {b}: {name} not in room {room}'
    assert ep.start_room != ep.goal_room
    assert sc.obj_enabled[ep.goal_object] and sc.obj_room[ep.goal_object] == ep.goal_room
    assert ep.goal_category == sc.obj_category[ep.goal_object]
    assert np.linalg.norm(ep.goal - sc.obj_pos[ep.goal_object]) < 2.5
    assert episodes.MIN_GEODESIC <= ep.geodesic and np.isclose(ep.geodesic, d_start[b], atol=1e-4)
    # Waypoints: the goal last; kinds and refs consistent; doors chain start -> goal room.
    np.testing.assert_allclose(ep.waypoints[n - 1], ep.goal)
    assert ep.wp_kind[n - 1] == episodes.WP_GOAL and (ep.wp_kind[n:] == episodes.WP_NONE).all()
    room = ep.start_room
    for i in range(n - 1):
      if ep.wp_kind[i] == episodes.WP_DOOR:
        d = ep.wp_ref[i]
        assert sc.door_enabled[d] and room in sc.door_rooms[d]
        np.testing.assert_allclose(ep.waypoints[i], sc.door_pos[d])
        room = [r for r in sc.door_rooms[d] if r != room][0]
      else:
        assert ep.wp_kind[i] == episodes.WP_LANDMARK and sc.obj_enabled[ep.wp_ref[i]]
    assert room == ep.goal_room, f'episode {b}: doors lead to room {room}, goal in {ep.goal_room}'
    # In path order: the geodesic to the goal falls along the waypoints (doors sit a
    # little off the hugging shortest path, hence the slack).
    assert np.all(np.diff(np.concatenate([[d_start[b]], d_wp[b, :n]])) < 0.6)


def test_rejects_unreachable_picks():
  """Two rooms whose dividing wall has no gap: every start in the other room is
  unreachable, so the bounded redraw ends with valid=False, in the same fixed shapes."""
  S = CFG.apartment_size
  m = S / 2
  walls = [(0, 0, S, 0), (0, S, S, S), (0, 0, 0, S), (S, 0, S, S), (m, 0, m, S)]
  rooms = [(0, 0, m, S, 0), (m, 0, S, S, 1)]
  objects = [(1.5, 2.0, 0.0, 0, 1, 0, H.BOX, 0.4, 0.3), (6.0, 6.0, 0.0, 1, 2, 1, H.BOX, 0.4, 0.3)]
  sealed = H.make_scene(CFG, rooms, walls, [(m, m, 0, 1)], objects)
  ep = jax.jit(lambda k, s: episodes.sample_episode(k, s, CFG, max_attempts=3))(
      jax.random.PRNGKey(0), sealed)
  assert not bool(ep.valid)
  assert ep.start.shape == (3,) and ep.waypoints.shape == (CFG.max_waypoints, 2)
  with pytest.raises(ValueError, match='unknown split'):
    episodes.split_id('test_unseen')
  with pytest.raises(ValueError, match='out of range'):
    episodes.split_id(7)
