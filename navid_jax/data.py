"""On-disk trajectory dataset: collection and DAgger rounds append shards, training reads.

Axis legend: N trajectories of a shard, T steps (padded to the shard's longest), H, W
frame size, L instruction tokens, B batch.

Layout of `root`:
  index.json                     the committed shards, in append order (the only truth)
  shards/<shard_id>/<field>.npy  arrays, row n = trajectory n of the shard
  shards/<shard_id>/meta.json    text fields (instruction, episode_id, split, qa, ...)
A shard is written into `shards/.tmp-<id>-*/`, every file fsynced, renamed to its final
name, and only then added to index.json (temp file, fsync, os.replace). A writer killed at
any point leaves either nothing visible or a whole shard; readers ignore every directory
the index does not name. Appending an id already in the index is a no-op, so a restarted
DAgger round never duplicates samples. One writer at a time; any number of readers.

Per trajectory (arrays of a shard):
  frames uint8[N,T,H,W,3]   observation before step t (zeros after `length`)
  primitives int32[N,T]     expert primitive at step t (actions.PAD_PRIMITIVE after length)
  length int32[N]           steps of the trajectory
  action int32[N,T], query bool[N,T]  `actions.merge_array` of primitives (query steps)
  instr_ids int32[N,L], instr_len int32[N]   instruction token ids (padded with 0)
  round int32[N]            collection round (0 = oracle, r = DAgger round r)
  leg int8[N,T] (optional)  route leg the expert is on at step t (-1 after length), with
                            text clauses: the instruction's clause per leg, joined by newlines
  text: instruction, episode_id, split (str each); qa: list of [question, answer] pairs
  plus any extra array with leading axis N, or extra list of N strings, stored as given.
"""
from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import tempfile
from typing import Any, Iterator, Sequence

import numpy as np

from navid_jax import actions
from navid_jax.config import ActionConfig

FORMAT = 'navid_jax.dataset'
VERSION = 1
_ID_RE = re.compile(r'[A-Za-z0-9][A-Za-z0-9_.=-]{0,199}')
_STEP_PAD = {'frames': 0, 'primitives': actions.PAD_PRIMITIVE, 'action': actions.INVALID_INDEX,
             'query': False, 'leg': -1}


def _fsync_dir(path: str) -> None:
  fd = os.open(path, os.O_RDONLY)
  try:
    os.fsync(fd)
  finally:
    os.close(fd)


def write_json_atomic(path: str, blob: Any, indent: int | None = None, default=None) -> None:
  """Write `blob` as JSON to `path` atomically: a temp file beside it, fsync, os.replace,
  fsync of the folder. A writer killed at any point leaves the old file or the new one."""
  folder = os.path.dirname(os.path.abspath(path))
  fd, tmp = tempfile.mkstemp(prefix='.' + os.path.basename(path) + '-', suffix='.tmp', dir=folder)
  try:
    with os.fdopen(fd, 'w', encoding='utf-8') as f:
      json.dump(blob, f, ensure_ascii=False, indent=indent, default=default)
      f.flush()
      os.fsync(f.fileno())
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    _fsync_dir(folder)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


def _as_str_list(name: str, v: Any, n: int) -> list[str]:
  if isinstance(v, str):
    return [v] * n
  v = [x.item() if isinstance(x, np.generic) else x for x in list(v)]
  if len(v) != n or not all(isinstance(x, (str, int)) and not isinstance(x, bool) for x in v):
    raise ValueError(f'{name} must be a str or {n} strs (or ints), got {v!r:.120}')
  return [str(x) for x in v]


def _normalise(shard_id: str, traj: dict, cfg: ActionConfig
               ) -> tuple[dict[str, np.ndarray], dict[str, list]]:
  """Validate a shard's fields -> (arrays trimmed to the longest length, text fields)."""
  for k in ('frames', 'primitives', 'length', 'instruction', 'instr_ids'):
    if k not in traj:
      raise ValueError(f'trajectories lacks required field {k!r}; got {sorted(traj)}')
  frames = np.asarray(traj['frames'])
  if frames.dtype != np.uint8 or frames.ndim != 5 or frames.shape[-1] != 3:
    raise ValueError(f'frames must be uint8[N,T,H,W,3], got {frames.dtype}{list(frames.shape)}')
  n, t = frames.shape[:2]
  length = np.asarray(traj['length'])
  if length.shape != (n,) or not np.issubdtype(length.dtype, np.integer):
    raise ValueError(f'length must be int[{n}], got {length.dtype}{list(length.shape)}')
  if n == 0 or length.min() < 1 or length.max() > t:
    raise ValueError(f'lengths must be in 1..{t} (frames T) for N={n} >= 1 trajectories, '
                     f'got {length.tolist()[:16]}')
  tm = int(length.max())
  valid = np.arange(tm)[None] < length[:, None]
  prims = np.asarray(traj['primitives'])
  if prims.shape != (n, t):
    raise ValueError(f'primitives must be int[{n},{t}] like frames, got {list(prims.shape)}')
  prims = np.where(valid, prims[:, :tm], actions.PAD_PRIMITIVE).astype(np.int32)
  if 'action' in traj or 'query' in traj:
    if not ('action' in traj and 'query' in traj):
      raise ValueError('give both action and query (or neither: computed by actions.merge_array)')
    act, qry = (np.asarray(traj[k])[:, :tm] for k in ('action', 'query'))
  else:
    act, qry = actions.merge_array(prims, valid, cfg)
  if act.shape != (n, tm) or qry.shape != (n, tm):
    raise ValueError(f'action/query must be [{n},>={tm}], got {list(act.shape)}/{list(qry.shape)}')
  ids = traj['instr_ids']
  if isinstance(ids, np.ndarray):
    if 'instr_len' not in traj:
      raise ValueError('instr_ids given as a padded array needs instr_len int[N]')
    ilen = np.asarray(traj['instr_len'], np.int32)
  else:
    rows = [list(r) for r in ids]
    ilen = np.array([len(r) for r in rows], np.int32)
    ids = np.zeros((len(rows), max(ilen, default=0)), np.int32)
    for i, r in enumerate(rows):
      ids[i, :len(r)] = r
  ids = np.asarray(ids, np.int32)
  if ids.ndim != 2 or ids.shape[0] != n or ilen.shape != (n,) or (ilen > ids.shape[1]).any():
    raise ValueError(f'instr_ids must be int[{n},L] with instr_len[{n}] <= L, got '
                     f'{list(ids.shape)} and {ilen.tolist()[:16]}')
  rnd = np.broadcast_to(np.asarray(traj.get('round', 0), np.int32), (n,)).copy()
  arrays = dict(frames=np.where(valid[..., None, None, None], frames[:, :tm], 0).astype(np.uint8),
                primitives=prims, length=length.astype(np.int32), action=act.astype(np.int32),
                query=qry.astype(bool), instr_ids=ids, instr_len=ilen, round=rnd)
  default_ids = [f'{shard_id}:{i}' for i in range(n)]
  text = {'instruction': _as_str_list('instruction', traj['instruction'], n),
          'episode_id': _as_str_list('episode_id', traj.get('episode_id', default_ids), n),
          'split': _as_str_list('split', traj.get('split', 'train'), n)}
  qa = traj.get('qa', [[] for _ in range(n)])
  if len(qa) != n:
    raise ValueError(f'qa must hold one list of (question, answer) pairs per trajectory ({n}), '
                     f'got {len(qa)}')
  text['qa'] = [[[str(q), str(a)] for q, a in pairs] for pairs in qa]
  if 'leg' in traj:
    leg = np.asarray(traj['leg'])
    if leg.ndim != 2 or leg.shape[0] != n or leg.shape[1] < tm or not np.issubdtype(leg.dtype, np.integer):
      raise ValueError(f'leg must be int[{n},>={tm}] (a route leg per step), got {leg.dtype}{list(leg.shape)}')
    arrays['leg'] = np.where(valid, leg[:, :tm], -1).astype(np.int8)
  known = set(arrays) | set(text) | {'instr_len'}
  for k, v in traj.items():
    if k in known:
      continue
    if isinstance(v, np.ndarray) and v.dtype != object and v.shape[:1] == (n,):
      arrays[k] = v
    elif isinstance(v, (list, tuple)) and len(v) == n and all(isinstance(x, str) for x in v):
      text[k] = list(v)
    else:
      raise ValueError(f'extra field {k!r} must be an array with leading axis {n} or {n} strs, '
                       f'got {type(v).__name__} {getattr(v, "shape", "")}')
  return arrays, text


class Dataset:
  """Append-only trajectory store at `root` (created if missing). Indices 0..n-1 number
  trajectories in append order, stable as shards are added."""

  def __init__(self, root: str | os.PathLike, action_cfg: ActionConfig = ActionConfig()):
    self.root = os.path.abspath(os.fspath(root))
    self.action_cfg = action_cfg
    os.makedirs(os.path.join(self.root, 'shards'), exist_ok=True)
    self._arrays: dict[str, dict[str, np.ndarray]] = {}
    self._text: dict[str, dict[str, list]] = {}
    self.refresh()

  # ----------------------------------------------------------------- index
  def refresh(self) -> None:
    """Re-read index.json (another process may have appended)."""
    path = os.path.join(self.root, 'index.json')
    acfg = dataclasses.asdict(self.action_cfg)
    if os.path.exists(path):
      with open(path, encoding='utf-8') as f:
        idx = json.load(f)
      if idx.get('format') != FORMAT or idx.get('version') != VERSION:
        raise ValueError(f'{path!r}: format {idx.get("format")!r} v{idx.get("version")!r}, '
                         f'expected {FORMAT!r} v{VERSION}')
      if idx['actions'] != acfg:
        raise ValueError(f'{self.root!r} was written with action config {idx["actions"]}, '
                         f'opened with {acfg}')
    else:
      idx = {'format': FORMAT, 'version': VERSION, 'actions': acfg, 'frame_shape': None, 'shards': []}
    self._index = idx
    self._ids = {s['id']: i for i, s in enumerate(idx['shards'])}
    self._starts = np.cumsum([0] + [s['num_trajectories'] for s in idx['shards']])

  @property
  def shards(self) -> list[dict]:
    """Committed shard records: id, num_trajectories, num_samples, max_len, rounds, splits."""
    return [dict(s) for s in self._index['shards']]

  @property
  def num_trajectories(self) -> int:
    return int(self._starts[-1])

  @property
  def num_samples(self) -> int:
    """Query steps (one language action each) over all trajectories."""
    return int(sum(s['num_samples'] for s in self._index['shards']))

  def __len__(self) -> int:
    return self.num_trajectories

  def has_shard(self, shard_id: str) -> bool:
    return shard_id in self._ids

  # ----------------------------------------------------------------- write
  def append_shard(self, shard_id: str, trajectories: dict) -> bool:
    """Commit one shard (fields in the module docstring). Returns False, writing nothing,
    if `shard_id` is committed already. Atomic: visible whole or not at all."""
    if not isinstance(shard_id, str) or not _ID_RE.fullmatch(shard_id):
      raise ValueError(f'shard_id {shard_id!r} invalid; expected [A-Za-z0-9][A-Za-z0-9_.=-]*, '
                       f'<= 200 chars')
    if shard_id in self._ids:
      return False
    arrays, text = _normalise(shard_id, trajectories, self.action_cfg)
    fshape = list(arrays['frames'].shape[2:])
    if self._index['frame_shape'] not in (None, fshape):
      raise ValueError(f'shard {shard_id!r} frames are {fshape}, '
                       f'dataset has {self._index["frame_shape"]}')
    shards_dir = os.path.join(self.root, 'shards')
    tmp = tempfile.mkdtemp(prefix=f'.tmp-{shard_id}-', dir=shards_dir)
    try:
      for k, v in arrays.items():
        with open(os.path.join(tmp, k + '.npy'), 'wb') as f:
          np.save(f, np.ascontiguousarray(v), allow_pickle=False)
          f.flush()
          os.fsync(f.fileno())
      write_json_atomic(os.path.join(tmp, 'meta.json'), {'id': shard_id, 'text': text})
      os.chmod(tmp, 0o755)
      final = os.path.join(shards_dir, shard_id)
      if os.path.exists(final):  # left by a writer killed before its index update: not committed
        shutil.rmtree(final)
      os.rename(tmp, final)
      _fsync_dir(shards_dir)
    except BaseException:
      shutil.rmtree(tmp, ignore_errors=True)
      raise
    splits: dict[str, int] = {}
    for s in text['split']:
      splits[s] = splits.get(s, 0) + 1
    rec = {'id': shard_id, 'num_trajectories': int(arrays['length'].shape[0]),
           'num_samples': int(arrays['query'].sum()), 'max_len': int(arrays['frames'].shape[1]),
           'rounds': sorted(set(arrays['round'].tolist())), 'splits': splits}
    idx = dict(self._index, frame_shape=fshape, shards=self._index['shards'] + [rec])
    write_json_atomic(os.path.join(self.root, 'index.json'), idx)
    self.refresh()
    return True

  def cleanup(self) -> list[str]:
    """Delete shard directories the index does not name (killed writers' leftovers).
    Only while no writer runs. Returns the names removed."""
    shards_dir = os.path.join(self.root, 'shards')
    gone = [d for d in os.listdir(shards_dir) if d not in self._ids]
    for d in gone:
      shutil.rmtree(os.path.join(shards_dir, d), ignore_errors=True)
    return gone

  # ------------------------------------------------------------------ read
  def _shard(self, k: int) -> tuple[dict[str, np.ndarray], dict[str, list]]:
    sid = self._index['shards'][k]['id']
    if sid not in self._arrays:
      d = os.path.join(self.root, 'shards', sid)
      self._arrays[sid] = {f[:-4]: np.load(os.path.join(d, f), mmap_mode='r', allow_pickle=False)
                           for f in sorted(os.listdir(d)) if f.endswith('.npy')}
      with open(os.path.join(d, 'meta.json'), encoding='utf-8') as f:
        self._text[sid] = json.load(f)['text']
    return self._arrays[sid], self._text[sid]

  def _locate(self, i: int) -> tuple[int, int]:
    n = self.num_trajectories
    if not 0 <= i < n:
      raise IndexError(f'trajectory index {i} out of range 0..{n - 1}')
    k = int(np.searchsorted(self._starts, i, side='right')) - 1
    return k, i - int(self._starts[k])

  def trajectory(self, i: int) -> dict:
    """Trajectory i, step arrays cut to its length (frames [T_i,H,W,3], ...), instr_ids
    cut to instr_len, text fields as str / list."""
    k, r = self._locate(int(i))
    arrs, text = self._shard(k)
    n = int(arrs['length'][r])
    out = {key: np.array(a[r, :n] if key in _STEP_PAD else a[r]) for key, a in arrs.items()}
    out['instr_ids'] = out['instr_ids'][:int(out['instr_len'])]
    out.update({key: v[r] for key, v in text.items()})
    return out

  def __iter__(self) -> Iterator[dict]:
    for i in range(self.num_trajectories):
      yield self.trajectory(i)

  def gather(self, indices: Sequence[int], pad_to: int | None = None) -> dict:
    """A batch: step arrays padded to `pad_to` steps (default: the longest of the batch;
    ValueError if one is longer), instr_ids to the widest; text fields as lists [B]; only
    the fields all of them have (shards written before a field existed lack it)."""
    trajs = [self.trajectory(i) for i in indices]
    if not trajs:
      raise ValueError('gather needs at least one index')
    tmax = max(int(t['length']) for t in trajs)
    t_pad = tmax if pad_to is None else pad_to
    if tmax > t_pad:
      raise ValueError(f'trajectory of {tmax} steps does not fit pad_to={pad_to}')
    lmax = max(int(t['instr_len']) for t in trajs)
    out: dict[str, Any] = {}
    for key in [k for k in trajs[0] if all(k in t for t in trajs)]:  # fields every shard has
      vals = [t[key] for t in trajs]
      if key in _STEP_PAD:
        pad = lambda v: np.pad(v, [(0, t_pad - len(v))] + [(0, 0)] * (v.ndim - 1),
                               constant_values=_STEP_PAD[key])
        out[key] = np.stack([pad(v) for v in vals])
      elif key == 'instr_ids':
        out[key] = np.stack([np.pad(v, (0, lmax - len(v))) for v in vals]).astype(np.int32)
      elif isinstance(vals[0], np.ndarray):
        out[key] = np.stack(vals)
      else:
        out[key] = vals
    return out

  def load_all(self) -> dict:
    """Every trajectory as one padded batch (`gather` of 0..n-1)."""
    return self.gather(range(self.num_trajectories))

  # --------------------------------------------------------------- batches
  def _eligible(self, size: int, split: str | None) -> np.ndarray:
    if split is None:
      return np.arange(size)
    keep = []
    for k in range(len(self._index['shards'])):
      start = int(self._starts[k])
      if start >= size:
        break
      if self._index['shards'][k]['splits'].get(split):
        sp = self._shard(k)[1]['split']
        keep += [start + r for r, s in enumerate(sp) if s == split and start + r < size]
    return np.asarray(keep, np.int64)

  def batches(self, seed: int, batch_size: int, position: dict | None = None,
              split: str | None = None) -> Iterator[tuple[np.ndarray, dict]]:
    """Endless (indices int64[B], position after this batch) over epochs.

    Epoch e is `epoch_order(seed, e, eligible)` cut into full batches (the remainder is
    dropped), eligible = trajectories 0..size-1 (of `split` if given), size = the dataset
    size when the epoch began, kept in the position, so appending shards mid-epoch leaves
    the epoch's order unchanged and they join from the next epoch. Resume by passing the
    last position yielded: {'epoch', 'offset' (trajectories into the epoch), 'size'}."""
    pos = dict(position or {'epoch': 0, 'offset': 0, 'size': 0})
    if set(pos) != {'epoch', 'offset', 'size'} or min(pos.values()) < 0:
      raise ValueError(f'position must be {{epoch, offset, size}} of ints >= 0, got {position}')
    if batch_size < 1:
      raise ValueError(f'batch_size must be >= 1, got {batch_size}')
    order, key = None, None
    while True:
      size = pos['size'] or self.num_trajectories
      if size > self.num_trajectories:
        raise ValueError(f'position size {size} exceeds the dataset ({self.num_trajectories} '
                         f'trajectories): a different dataset?')
      if key != (pos['epoch'], size):
        cand = self._eligible(size, split)
        if len(cand) < batch_size:
          raise ValueError(f'batch_size {batch_size} exceeds the {len(cand)} eligible trajectories '
                           f'(split={split!r}, size={size})')
        order, key = epoch_order(seed, pos['epoch'], cand), (pos['epoch'], size)
      o = pos['offset']
      if o + batch_size > len(order) - len(order) % batch_size:
        pos = {'epoch': pos['epoch'] + 1, 'offset': 0, 'size': 0}
        continue
      pos = {'epoch': pos['epoch'], 'offset': o + batch_size, 'size': size}
      yield order[o:o + batch_size], dict(pos)


def epoch_order(seed: int, epoch: int, candidates: np.ndarray) -> np.ndarray:
  """The permutation of `candidates` (int64[n]) used in `epoch`; a pure function of its args."""
  rng = np.random.default_rng([int(seed), int(epoch)])
  return np.asarray(candidates, np.int64)[rng.permutation(len(candidates))]
