"""`experiments.kind_table.MirroredView`: the policy in the mirrored world acts on flipped
frames and its answers come back with left and right swapped; a forced (expert) action goes
into the mirror first. Checked against the plain agent given the flipped frames."""
import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from experiments.kind_table import MirroredView
from navid_jax import actions
from navid_jax import agent as agent_lib

_spec = importlib.util.spec_from_file_location('helpers', pathlib.Path(__file__).parents[1] / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)


def test_mirrored_view_is_the_agent_on_flipped_frames_with_sides_swapped():
  tok = helpers.tokenizer()
  cfg, params = helpers.tiny(history_capacity=4)
  ag = agent_lib.Agent(cfg, tok, agent_lib.AgentConfig(max_steps=60))
  mv = MirroredView(ag)
  mtab = actions.mirror_table(cfg.actions)
  instr = [tok.encode_instruction(t, cfg.max_instruction_len) for t in helpers.TEXTS[:3]]
  frames = jax.random.randint(jax.random.key(2), (4, 3, 32, 32, 3), 0, 256).astype(jnp.uint8)
  # real-world forced actions: left 30, none, right 15; then none (the models' own choices)
  forced = [np.array([5, -1, 7], np.int32)] + [np.full((3,), -1, np.int32)] * 3
  s_m, s_a = mv.reset(params, instr), ag.reset(params, instr)
  swap = {actions.LEFT: actions.RIGHT, actions.RIGHT: actions.LEFT}
  turned = 0
  for t in range(4):
    f = jnp.asarray(forced[t])
    s_m, p_m, i_m = mv.act(params, s_m, frames[t], jax.random.key(t), f)
    f_a = jnp.asarray(np.where(forced[t] >= 0, mtab[np.clip(forced[t], 0, None)], -1))
    s_a, p_a, i_a = ag.act(params, s_a, jnp.flip(frames[t], axis=2), jax.random.key(t), f_a)
    p_a, a_a = np.asarray(p_a), np.asarray(i_a.action)
    np.testing.assert_array_equal(np.asarray(p_m), [swap.get(int(p), int(p)) for p in p_a])
    np.testing.assert_array_equal(np.asarray(i_m.action), np.where(a_a >= 0, mtab[np.clip(a_a, 0, None)], a_a))
    np.testing.assert_allclose(np.asarray(i_m.scores), np.asarray(i_a.scores)[:, mtab], atol=1e-6)
    turned += int(np.isin(np.asarray(p_m), [actions.LEFT, actions.RIGHT]).sum())
    if t == 0:  # the forced left 30 / right 15 execute as their real-world primitives
      assert int(p_m[0]) == actions.LEFT and int(p_m[2]) == actions.RIGHT
  assert turned >= 2
  np.testing.assert_array_equal(np.asarray(s_m.prev), np.asarray(s_a.prev))  # the state is the mirror's own
