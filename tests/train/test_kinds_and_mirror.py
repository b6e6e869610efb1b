"""The action kinds and the mirrored world, host side: `experiments.kind_table`'s table and
`experiments.batches.mirror_trajectory` (the run-directory tests of both are in
test_pipeline_e2e.py, beside its trained runs)."""
import numpy as np
import pytest

from experiments import batches
from navid_jax import actions
from navid_jax.config import ActionConfig


def test_kind_table_rows_and_shares():
  from experiments import kind_table
  # indices: 0 stop, 1-3 forward, 4-6 left, 7-9 right; -1 an answer that did not parse
  t = kind_table.kind_table(np.array([5, 4, 8, 2, 0]), np.array([4, 8, -1, 3, 0]), ActionConfig())
  assert t['left'] == dict(queries=2, stop=0.0, forward=0.0, left=0.5, right=0.5, invalid=0.0)
  assert t['right']['queries'] == 1 and t['right']['invalid'] == 1.0
  assert t['forward']['forward'] == 1.0 and t['stop']['stop'] == 1.0
  assert '| left | 0.000 | 0.000 | 0.500 | 0.500 | 0.000 | 2 |' in kind_table.format_table('x', t)


def test_mirrored_trajectory_swaps_sides_and_flips_frames():
  """mirror_trajectory: frames flipped left-right, LEFT/RIGHT swapped in primitives and labels
  (counts kept, -1 kept), the texts mirrored; twice gives the trajectory back."""
  acfg = ActionConfig()
  assert list(actions.mirror_table(acfg)) == [0, 1, 2, 3, 7, 8, 9, 4, 5, 6]
  rng = np.random.default_rng(0)
  traj = dict(frames=rng.integers(0, 256, (3, 4, 5, 3), dtype=np.uint8),
              primitives=np.array([2, 1, 3], np.int32), action=np.array([5, -1, 9], np.int32),
              length=3, instruction='Turn left, then keep the sofa on your right.',
              qa=[('Is the lamp on your left?', 'yes, on the left')], clauses='turn left\nstop',
              instr_ids=np.array([1, 2]), instr_len=2, leg=np.array([0, 0, 1]))
  m = batches.mirror_trajectory(traj, acfg)
  np.testing.assert_array_equal(m['frames'], traj['frames'][:, :, ::-1])
  assert list(m['primitives']) == [3, 1, 2] and list(m['action']) == [8, -1, 6]
  assert m['instruction'] == 'Turn right, then keep the sofa on your left.'
  assert m['qa'] == [('Is the lamp on your right?', 'yes, on the right')] and m['clauses'] == 'turn right\nstop'  # the dataset's '\n'-joined form kept
  assert 'instr_ids' not in m and list(m['leg']) == [0, 0, 1] and m['length'] == 3
  back = batches.mirror_trajectory(m, acfg)
  np.testing.assert_array_equal(back['frames'], traj['frames'])
  assert list(back['action']) == list(traj['action']) and back['instruction'] == traj['instruction']


def test_row_loss_views_take_the_mirror_apart():
  """experiments.row_loss.view_of: 'frames' flips only the frames, 'text' swaps only the
  instruction's sides; labels and primitives stay the stored ones in both."""
  from experiments import row_loss
  acfg = ActionConfig()
  rng = np.random.default_rng(1)
  traj = dict(frames=rng.integers(0, 256, (2, 4, 5, 3), dtype=np.uint8), primitives=np.array([2, 3], np.int32),
              action=np.array([5, 8], np.int32), length=2, instruction='Turn left here.',
              instr_ids=np.array([1]), instr_len=1)
  assert row_loss.view_of(traj, 'real', acfg) is traj
  f = row_loss.view_of(traj, 'frames', acfg)
  np.testing.assert_array_equal(f['frames'], traj['frames'][:, :, ::-1])
  assert f['instruction'] == traj['instruction'] and list(f['action']) == [5, 8] and 'instr_ids' in f
  t = row_loss.view_of(traj, 'text', acfg)
  np.testing.assert_array_equal(t['frames'], traj['frames'])
  assert t['instruction'] == 'Turn right here.' and list(t['primitives']) == [2, 3] and 'instr_ids' not in t
  p = row_loss.view_of(traj, 'prev', acfg)
  assert list(p['primitives']) == [3, 2] and list(p['action']) == [5, 8] and p['instruction'] == traj['instruction']
  m = row_loss.view_of(traj, 'mirrored', acfg)
  assert list(m['action']) == [8, 5] and m['instruction'] == 'Turn right here.'
  with pytest.raises(ValueError, match="'flipped'"):
    row_loss.view_of(traj, 'flipped', acfg)
