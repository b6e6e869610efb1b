"""The geodesic expert: decisions on a hand-made scene, and full rollouts in the real
env (sim.env.move: MJX physics with contact and sliding) on val_unseen episodes, from
the episode start and from states a random "learner" drove into (walls included)."""
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import navtest_helpers as H  # noqa: E402

from sim import env, expert, geodesic, metrics, mjcf  # noqa: E402
from sim.config import FORWARD, LEFT, RIGHT, STOP, get_sim_config  # noqa: E402

CFG = get_sim_config('tiny')
NOISE_T = 40     # learner steps before the expert takes over
N_EP = 32        # val_unseen episodes (H.BATCH_SPEC)


def _plan(cfg, occ, waypoints):
  return expert.waypoint_fields(occ, waypoints, cfg)


@pytest.fixture(scope='module')
def hand():
  sc = H.two_room_scene(CFG)
  occ = geodesic.occupancy_grid(sc, CFG)
  goal = jnp.array([6.0, 2.0])
  wps = jnp.tile(goal, (CFG.max_waypoints, 1)).at[0].set(jnp.array([4.0, 4.0]))
  fields = jax.jit(lambda o, w: _plan(CFG, o, w))(occ, wps)
  act = jax.jit(lambda p, i: expert.expert_action(fields, occ, wps, 2, p, i, CFG))
  return sc, occ, wps, fields, act


def test_decisions_on_hand_scene(hand):
  _, occ, wps, fields, act = hand
  # At the goal: STOP, whatever the heading.
  a, i = act(jnp.array([6.1, 2.2, 1.0]), 1)
  assert int(a) == STOP and int(i) == 1
  # In room 0 facing the door (+x): forward; facing away (-x): a turn.
  a, _ = act(jnp.array([2.5, 4.0, 0.0]), 0)
  assert int(a) == FORWARD
  a, _ = act(jnp.array([2.5, 4.0, np.pi]), 0)
  assert int(a) in (LEFT, RIGHT)
  # Door on the left (+y from a heading of 0 at y = 2.5): turn left, not right.
  a, _ = act(jnp.array([3.2, 2.5, 0.0]), 0)
  assert int(a) == LEFT, int(a)
  # Within waypoint_radius of the door: the index advances to the goal.
  _, i = act(jnp.array([4.0, 4.2, 0.0]), 0)
  assert int(i) == 1
  # Pressed against the interior wall, facing it: not FORWARD (blocked), a turn.
  a, _ = act(jnp.array([4.0 - CFG.robot_radius - 0.06, 1.5, 0.0]), 0)
  assert int(a) in (LEFT, RIGHT)
  # Overtaken waypoint (already in room 1, nearer the goal than the door): skipped.
  _, i = act(jnp.array([5.5, 3.0, 0.0]), 0)
  assert int(i) == 1
  # Bad input: NaN pose -> STOP, index unchanged.
  a, i = act(jnp.array([np.nan, 1.0, 0.0]), 0)
  assert int(a) == STOP and int(i) == 0


def test_vmaps_over_worlds(hand):
  _, occ, wps, fields, act = hand
  poses = jnp.array([[2.5, 4.0, 0.0], [6.1, 2.2, 1.0], [2.5, 4.0, np.pi]])
  f = jax.jit(jax.vmap(lambda p: expert.expert_action(fields, occ, wps, 2, p, 0, CFG)))
  a, _ = f(poses)
  assert [int(x) for x in a] == [int(act(p, 0)[0]) for p in poses]


@pytest.fixture(scope='module')
def rollouts():
  """Expert rollouts in the real env: clean starts and after NOISE_T random learner steps."""
  sids, idx, scenes, eps = H.episode_batch(CFG)
  sel = np.nonzero(sids == 2)[0][:N_EP]
  pick = lambda t: jax.tree.map(lambda x: jnp.asarray(x[sel]), t)
  scenes, eps = pick(scenes), pick(eps)
  mx = mjcf.put_template(CFG)

  def one(scene, ep, noise, n_noise):
    occ = geodesic.occupancy_grid(scene, CFG)
    fields = expert.waypoint_fields(occ, ep.waypoints, CFG, geodesic.reach_grid(scene, CFG))
    move = lambda p, a: env.move(scene, p, a, CFG, mx)
    def learner(p, ta):
      t, a = ta
      return jnp.where(t < n_noise, move(p, a), p), None
    start, _ = jax.lax.scan(learner, ep.start, (jnp.arange(NOISE_T), noise))
    out = expert.run_expert(move, fields, occ, start, ep.waypoints, ep.n_waypoints, CFG)
    res = {r: metrics.trajectory_metrics(fields[ep.n_waypoints - 1], out['track'], out['length'],
                                         out['stopped'], start[:2], ep.waypoints, ep.n_waypoints,
                                         ep.geodesic, CFG, success_radius=r) for r in (1.0, 3.0)}
    return res, out['length'], start

  run = jax.jit(jax.vmap(one, (0, 0, 0, None)))
  noise = jax.random.choice(jax.random.PRNGKey(1), jnp.array([FORWARD] * 3 + [LEFT, RIGHT]),
                            (N_EP, NOISE_T))
  clean = run(scenes, eps, noise, 0)
  noisy = run(scenes, eps, noise, NOISE_T)
  return eps, jax.tree.map(np.asarray, clean), jax.tree.map(np.asarray, noisy)


def test_expert_succeeds_on_val_unseen(rollouts):
  eps, (res, length, _), _ = rollouts
  assert bool(np.all(np.asarray(eps.valid)))
  agg = metrics.aggregate(res[1.0])
  assert agg['success'] >= 0.99 and agg['spl'] >= 0.9, agg
  assert metrics.aggregate(res[3.0])['success'] >= 0.99
  # Honest efficiency: path plus the distance left is close to the shortest path.
  eff = (res[1.0]['tl'] + res[1.0]['ne']) / np.asarray(eps.geodesic)
  assert np.median(eff) < 1.08 and eff.max() < 1.25, eff
  assert (length <= CFG.max_steps + 1).all()


def test_expert_recovers_from_learner_states(rollouts):
  """After 40 random primitives (into walls and furniture, across rooms) the expert still
  reaches the goal from where the learner left it."""
  _, _, (res, _, start) = rollouts
  assert np.isfinite(start).all()
  agg = metrics.aggregate(res[1.0])
  assert agg['success'] >= 0.95, agg
