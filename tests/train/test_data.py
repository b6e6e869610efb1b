"""The trajectory dataset: atomic, idempotent appends; crash leftovers ignored; exact
round trip; deterministic, resumable batch order that survives appends."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from navid_jax import actions
from navid_jax.data import Dataset, epoch_order


def make_shard(seed, n=3, t=7, hw=8, round_=0, split='train'):
  """n random trajectories padded to t steps, lengths 2..t; each ends with STOP."""
  rng = np.random.default_rng(seed)
  length = rng.integers(2, t + 1, n).astype(np.int32)
  length[0] = t
  prims = rng.integers(1, 4, (n, t)).astype(np.int32)
  prims[np.arange(n), length - 1] = actions.STOP
  instr = [f'walk to the sofa number {seed}-{i}' for i in range(n)]
  ids = [list(rng.integers(11, 300, rng.integers(3, 9))) for _ in range(n)]
  return {
      'frames': rng.integers(0, 256, (n, t, hw, hw, 3), dtype=np.uint8),
      'primitives': prims, 'length': length, 'instruction': instr, 'instr_ids': ids,
      'episode_id': [f'ep{seed}-{i}' for i in range(n)], 'split': split, 'round': round_,
      'qa': [[('what colour is the sofa?', 'red')]] + [[] for _ in range(n - 1)],
      'ref_path': rng.normal(size=(n, 5, 2)).astype(np.float32),
  }


def test_round_trip_and_merge(tmp_path):
  ds = Dataset(tmp_path / 'd')
  sh = make_shard(0)
  assert ds.append_shard('oracle-000', sh)
  ds2 = Dataset(tmp_path / 'd')  # a fresh reader
  assert ds2.num_trajectories == 3 and [s['id'] for s in ds2.shards] == ['oracle-000']
  n_query = 0
  for i, tr in enumerate(ds2):
    n = sh['length'][i]
    np.testing.assert_array_equal(tr['frames'], sh['frames'][i, :n])
    np.testing.assert_array_equal(tr['primitives'], sh['primitives'][i, :n])
    np.testing.assert_array_equal(tr['instr_ids'], sh['instr_ids'][i])
    np.testing.assert_array_equal(tr['ref_path'], sh['ref_path'][i])
    assert tr['instruction'] == sh['instruction'][i] and tr['episode_id'] == f'ep0-{i}'
    assert tr['split'] == 'train' and int(tr['round']) == 0
    # query steps / actions agree with the list-based merge
    merged = actions.merge(sh['primitives'][i, :n])
    assert [actions.action_from_index(a) for a in tr['action'][tr['query']]] == merged
    n_query += len(merged)
  assert ds2.trajectory(0)['qa'] == [['what colour is the sofa?', 'red']]
  assert ds2.num_samples == n_query
  b = ds2.gather([2, 0], pad_to=9)
  assert b['frames'].shape == (2, 9, 8, 8, 3) and b['primitives'][0, sh['length'][2]:].max() == -1
  assert b['episode_id'] == ['ep0-2', 'ep0-0'] and not b['query'][:, 7:].any()
  assert ds2.load_all()['frames'].shape[:2] == (3, 7)


def test_legs_cut_pad_and_mix_with_shards_without_them(tmp_path):
  """`leg` (the progress pack's route leg per step) is cut to each length and padded with -1;
  a batch over shards with and without it keeps only the fields every shard has."""
  ds = Dataset(tmp_path)
  old, new = make_shard(4), make_shard(5, t=9)
  new['leg'] = np.tile(np.arange(9, dtype=np.int32) // 3, (3, 1))
  new['clauses'] = ['Exit.\nPass the sofa.\nStop.'] * 3
  ds.append_shard('old', old)
  ds.append_shard('new', new)
  tr = ds.trajectory(4)
  np.testing.assert_array_equal(tr['leg'], np.arange(new['length'][1]) // 3)
  assert tr['clauses'].split('\n')[2] == 'Stop.' and 'leg' not in ds.trajectory(0)
  b = ds.gather([3, 4], pad_to=10)
  assert b['leg'].shape == (2, 10) and b['leg'][1, new['length'][1]:].max() == -1
  assert 'leg' not in ds.gather([0, 3]) and ds.gather([0, 3])['frames'].shape[1] == 9
  bad = dict(make_shard(6), leg=np.zeros((3, 2), np.int32))
  with pytest.raises(ValueError, match=r'leg must be int\[3,>=7\]'):
    ds.append_shard('bad', bad)


def test_idempotent_append_and_validation(tmp_path):
  ds = Dataset(tmp_path)
  assert ds.append_shard('r1-a', make_shard(1))
  assert not ds.append_shard('r1-a', make_shard(2))  # restarted round: no duplicate
  assert ds.num_trajectories == 3
  np.testing.assert_array_equal(ds.trajectory(0)['frames'], make_shard(1)['frames'][0])
  with pytest.raises(ValueError, match='shard_id'):
    ds.append_shard('../evil', make_shard(3))
  with pytest.raises(ValueError, match='frames'):
    ds.append_shard('bad', dict(make_shard(3), frames=np.zeros((3, 7, 8, 8, 3), np.float32)))
  with pytest.raises(ValueError, match='dataset has'):
    ds.append_shard('bad', make_shard(3, hw=16))
  with pytest.raises(ValueError, match='lengths'):
    ds.append_shard('bad', dict(make_shard(3), length=np.array([0, 2, 3])))
  assert ds.num_trajectories == 3 and not os.path.exists(tmp_path / 'shards' / 'bad')


def test_crash_leftovers_ignored(tmp_path):
  ds = Dataset(tmp_path)
  ds.append_shard('s0', make_shard(0))
  # A writer killed mid-shard, one killed between rename and index update, one mid-index.
  junk = tmp_path / 'shards' / '.tmp-s1-xyz'
  junk.mkdir()
  (junk / 'frames.npy').write_bytes(b'\x93NUMPY half')
  orphan = tmp_path / 'shards' / 's1'
  orphan.mkdir()
  (orphan / 'frames.npy').write_bytes(b'garbage')
  (tmp_path / '.index.json-abc.tmp').write_text('{"format": "trunc')
  ds = Dataset(tmp_path)
  assert [s['id'] for s in ds.shards] == ['s0'] and ds.num_trajectories == 3
  assert ds.append_shard('s1', make_shard(1))  # the orphan is replaced, not adopted
  np.testing.assert_array_equal(Dataset(tmp_path).trajectory(3)['frames'], make_shard(1)['frames'][0])
  assert sorted(ds.cleanup()) == ['.tmp-s1-xyz']


_WRITER = """
import sys, numpy as np
from navid_jax.data import Dataset
ds = Dataset(sys.argv[1])
for k in range(1000):
  n = 4
  fr = np.full((n, 30, 32, 32, 3), k % 251, np.uint8)
  ds.append_shard(f's{k:04d}', dict(frames=fr, primitives=np.ones((n, 30), np.int32),
                  length=np.full(n, 30), instruction=['go'] * n, instr_ids=[[5, 6]] * n, round=k))
  print(k, flush=True)
"""


def test_sigkill_writer_loses_nothing_committed(tmp_path):
  p = subprocess.Popen([sys.executable, '-c', _WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
  try:
    for _ in range(3):
      assert p.stdout.readline(), 'writer died early'
    time.sleep(np.random.default_rng().uniform(0, 0.05))
  finally:
    p.send_signal(signal.SIGKILL)
    p.wait()
  ds = Dataset(tmp_path)
  assert ds.num_trajectories >= 12
  for k, s in enumerate(ds.shards):
    assert s['id'] == f's{k:04d}'
    tr = ds.trajectory(4 * k + 3)
    assert tr['frames'].shape == (30, 32, 32, 3) and (tr['frames'] == k % 251).all()
    assert int(tr['round']) == k
  json.loads((tmp_path / 'index.json').read_text())


def test_batches_deterministic_resumable_and_stable_under_append(tmp_path):
  ds = Dataset(tmp_path)
  ds.append_shard('a', make_shard(0, n=5))
  ds.append_shard('b', make_shard(1, n=5, split='val'))
  ds.append_shard('c', make_shard(2, n=6))
  it = ds.batches(seed=3, batch_size=4)
  run = [next(it) for _ in range(10)]
  again = [next(ds.batches(seed=3, batch_size=4)) for _ in range(1)]
  np.testing.assert_array_equal(run[0][0], again[0][0])
  # 16 trajectories / 4 = 4 batches per epoch, each epoch a permutation
  epoch0 = np.concatenate([b for b, _ in run[:4]])
  assert sorted(epoch0) == list(range(16)) and run[4][1]['epoch'] == 1
  assert not np.array_equal(epoch0, np.concatenate([b for b, _ in run[4:8]]))
  # resume from any position reproduces the rest
  resumed = ds.batches(seed=3, batch_size=4, position=run[5][1])
  for b, pos in run[6:]:
    b2, pos2 = next(resumed)
    np.testing.assert_array_equal(b, b2)
    assert pos == pos2
  # appending mid-epoch keeps the epoch's order; the new shard joins next epoch
  ds.append_shard('d', make_shard(4, n=4))
  resumed = ds.batches(seed=3, batch_size=4, position=run[5][1])
  got = [next(resumed) for _ in range(3)]
  for (b, _), (b2, _) in zip(run[6:8], got[:2]):
    np.testing.assert_array_equal(b, b2)
  assert got[2][1] == {'epoch': 2, 'offset': 4, 'size': 20}
  # split filter, and a remainder that does not fill a batch is dropped
  val = [b for b, _ in zip(ds.batches(seed=0, batch_size=2, split='val'), range(2))]
  assert all(5 <= i < 10 for b, _ in val for i in b)
  np.testing.assert_array_equal(epoch_order(1, 2, np.arange(6)), epoch_order(1, 2, np.arange(6)))
  with pytest.raises(ValueError, match='batch_size 40'):
    next(ds.batches(seed=0, batch_size=40))
