"""What the agent answers where the expert says stop / forward / left / right
(`python -m experiments.kind_table`).

For a run's checkpoint, on the first N episodes of a split, two rollouts of the compiled
agent: the expert driving (beta 1: the states of the expert's own path) and the agent
driving (beta 0: its own states, which decide SR). At every query the expert's label and the
agent's answer are reduced to their kinds (counts aside), and the table gives, for each kind
the expert says, the share of each kind the agent answers and the number of such queries.
Beside it, `pipeline.expert_agreement`'s summary (`agree`, `agree_kind`, `agree_turn_side`,
`agree_turn_other_side`, ...) for both rollouts. A model that cannot tell left from right in
its frames answers a left label with right about as often as with left.

With `--mirror` the policy sees the mirrored world (`MirroredView`): every frame flipped
left-right, the instruction's sides swapped, its answers mapped back (left <-> right) before
they act; the expert's labels stay the real world's. A policy that reads the side from the
geometry gives the same table mirrored or not; one that has learned a handedness of the
generator's houses turns the wrong way in the mirror (its same-side share falls below the
other side's).

  python -m experiments.kind_table --run-dir RUN --checkpoint latest --split val_unseen \\
      --episodes 128 [--preset tiny] [--max-steps T] [--mirror] [--out FILE.json]
"""
from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

from experiments import run_tool, pipeline, run_dirs, training
from navid_jax import actions
from navid_jax import agent as agent_lib
from navid_jax.config import ActionConfig
from sim import episodes as ep_lib
from sim import instructions

KINDS = (actions.STOP, actions.FORWARD, actions.LEFT, actions.RIGHT)
WHO = (('expert', 1.0), ('agent', 0.0))


class MirroredView(agent_lib.Agent):
  """`base`'s policy in the mirrored world: act() flips each frame left-right before the
  policy sees it, maps a forced (expert) action into the mirror and the policy's primitive,
  action and scores back out of it (left <-> right, counts kept). The instruction is the
  caller's to mirror (`instructions.mirror_text`). Its state is the policy's own, in the
  mirror: the queue and the previous primitive are mirrored-world primitives."""

  def __init__(self, base: agent_lib.Agent):
    super().__init__(base.cfg, base.tok, base.acfg)
    self.mtab = jnp.asarray(actions.mirror_table(base.cfg.actions))

  def _mirror_index(self, a):
    return jnp.where(a >= 0, self.mtab[jnp.clip(a, 0, self.A - 1)], a)

  def act_fn(self, params, state, frame_BHW3, key, forced_action=None):
    if forced_action is not None:
      forced_action = self._mirror_index(forced_action)
    state, prim, info = super().act_fn(params, state, jnp.flip(frame_BHW3, axis=2), key, forced_action)
    prim = jnp.where(prim == actions.LEFT, actions.RIGHT, jnp.where(prim == actions.RIGHT, actions.LEFT, prim))
    info = info._replace(action=self._mirror_index(info.action), scores=info.scores[:, self.mtab])
    return state, prim, info


def kind_table(labels: np.ndarray, answers: np.ndarray, acfg: ActionConfig) -> dict:
  """{expert kind name: {'queries': n, agent kind name (and 'invalid'): share of the n}} of
  action indices (`answers` may hold INVALID_INDEX)."""
  kl, ka = actions.kinds_of(labels, acfg), actions.kinds_of(answers, acfg)
  out = {}
  for k in KINDS:
    row = ka[kl == k]
    shares = {actions.KIND_NAMES[j]: float(np.mean(row == j)) if row.size else float('nan') for j in KINDS}
    shares['invalid'] = float(np.mean(row == actions.INVALID_KIND)) if row.size else float('nan')
    out[actions.KIND_NAMES[k]] = dict(queries=int(row.size), **shares)
  return out


def format_table(name: str, table: dict) -> str:
  cols = [actions.KIND_NAMES[j] for j in KINDS] + ['invalid']
  lines = [f'{name}: rows the expert\'s kind, columns the agent\'s answer (share of the row)',
           '| expert says | ' + ' | '.join(cols) + ' | queries |', '|---' * (len(cols) + 2) + '|']
  for k, row in table.items():
    lines.append(f'| {k} | ' + ' | '.join(f'{row[c]:.3f}' for c in cols) + f' | {row["queries"]} |')
  return '\n'.join(lines)


def parse(argv: list[str]) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog='python -m experiments.kind_table', description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--run-dir', required=True, help='training run directory')
  p.add_argument('--checkpoint', default='latest', help="'best', 'latest' or a step number")
  p.add_argument('--split', default='val_unseen', choices=ep_lib.SPLITS)
  p.add_argument('--episodes', type=int, default=32, help='the first N episodes of the split')
  p.add_argument('--preset', default=None, choices=sorted(training.SIM_PRESET),
                 help="sim preset (default: the one that renders the model's frame size)")
  p.add_argument('--max-steps', type=int, default=None, help='step cap; default: the sim preset')
  p.add_argument('--seed', type=int, default=0, help='episode sampling and the rollouts\' key')
  p.add_argument('--mirror', action='store_true',
                 help='the policy sees the mirrored world (frames flipped, sides swapped; MirroredView)')
  p.add_argument('--out', default=None, help='write the tables and summaries as JSON here')
  a = p.parse_args(argv)
  if a.episodes < 1:
    p.error(f'--episodes {a.episodes}: expected at least 1')
  if a.max_steps is not None and a.max_steps < 1:
    p.error(f'--max-steps {a.max_steps}: expected at least 1')
  return a


def run(a: argparse.Namespace, log=print) -> dict:
  policy, scfg = run_dirs.load_agent(a.run_dir, a.checkpoint, a.preset, a.max_steps)
  ag, acfg = policy.agent, policy.agent.cfg.actions
  w = pipeline.worlds(a.split, list(range(a.episodes)), scfg, a.seed)
  view = ''
  if a.mirror:
    ag, view = MirroredView(ag), ', mirrored view'
    w = w._replace(texts=[instructions.mirror_text(t) for t in w.texts])
  res = dict(policy=policy.name, source=policy.source, split=a.split, episodes=a.episodes, seed=a.seed,
             mirror=bool(a.mirror), max_steps=scfg.max_steps)
  for who, beta in WHO:
    roll = pipeline.rollout_agent(ag, policy.params, w, scfg, jax.random.key(a.seed), beta=beta,
                                  keep_frames=False)
    q = np.asarray(roll['queried'], bool)
    table = kind_table(np.asarray(roll['labels'])[q], np.asarray(roll['model_actions'])[q], acfg)
    res[who] = dict(table=table, summary=pipeline.expert_agreement(roll, acfg))
    log(format_table(f'{policy.name} on {a.split} ({a.episodes} episodes{view}), the {who} driving', table))
    s = res[who]['summary']
    log(f'  agree {s["agree"]:.3f}  agree_kind {s["agree_kind"]:.3f}  turn: same side '
        f'{s["agree_turn_side"]:.3f}, other side {s["agree_turn_other_side"]:.3f} '
        f'({s["agree_turn_queries"]} turn labels)\n')
  return res


def main(argv: list[str]) -> int:
  return run_tool(parse, run, argv)


if __name__ == '__main__':
  sys.exit(main(sys.argv[1:]))
