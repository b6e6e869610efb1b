"""Fork a run directory at one of its checkpoints (`python -m experiments.fork`).

`python -m experiments.fork --from RUN --to NEW [--step best|latest|N]` makes NEW a run
directory that stands where RUN stood at step N: that checkpoint alone (parameters,
optimiser state, data position, PRNG), the tokenizer, the dataset as it was then (the
oracle shards and the shards of DAgger rounds finished by step N; a later round's data is
left out, so a round is collected again by the forked policy), `dagger.json` up to step N
and `log.jsonl` up to step N. `NEW/fork.json` says where it came from.

Then `python -m experiments.train --run-dir NEW ...` or `python -m experiments.dagger
--run-dir NEW --set train.total_steps=N ...` continue from step N, as they would have in
RUN; RUN is not touched. The use: a run whose closed-loop behaviour peaked at an earlier
evaluation (the best checkpoint by SPL) and degraded later; DAgger should start from the
peak. Data shard files are hard links where the file system allows (shards are never
written in place: new ones are added, the index is replaced atomically), copies otherwise.
NEW appears whole or not at all: it is built in a temporary directory beside it and
renamed into place.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import sys
import tempfile

from experiments import dagger_loop, run_dirs
from navid_jax import data, train_state


def _link_or_copy(src: str, dst: str) -> None:
  try:
    os.link(src, dst)
  except OSError:  # another file system, or links not allowed
    shutil.copy2(src, dst)


def fork(src: str | os.PathLike, dst: str | os.PathLike, step: str | int = 'best') -> dict:
  """Make `dst` the run `src` at checkpoint `step`; returns what fork.json records."""
  src, dst = os.path.abspath(os.fspath(src)), os.path.abspath(os.fspath(dst))
  if dst == src or dst.startswith(src + os.sep):
    raise ValueError(f'--to {dst!r} must lie outside --from {src!r}')
  if os.path.exists(dst) and (not os.path.isdir(dst) or os.listdir(dst)):
    raise FileExistsError(f'--to {dst!r} exists and is not an empty directory; choose a new one')
  s = run_dirs.resolve_step(src, step)  # 'best' | 'latest' | a committed step, or a named error
  step_dir = os.path.join(src, train_state.CKPT_SUBDIR, str(s))
  if not os.path.isdir(step_dir):
    raise FileNotFoundError(f'checkpoint {s} of {src!r} has no directory {step_dir!r}')
  rounds = [r for r in dagger_loop.load_progress(src) if r['train_steps'] <= s]
  keep_rounds = {0} | {r['round'] for r in rounds}

  parent = os.path.dirname(dst)
  os.makedirs(parent, exist_ok=True)
  tmp = tempfile.mkdtemp(prefix=f'.{os.path.basename(dst)}.fork-', dir=parent)
  try:
    for name in ('tokenizer.json',):
      if os.path.exists(os.path.join(src, name)):
        shutil.copy2(os.path.join(src, name), os.path.join(tmp, name))
    shutil.copytree(step_dir, os.path.join(tmp, train_state.CKPT_SUBDIR, str(s)))
    shards = []
    index_path = os.path.join(src, 'data', 'index.json')
    if os.path.exists(index_path):
      with open(index_path, encoding='utf-8') as f:
        index = json.load(f)
      shards = [sh for sh in index['shards'] if set(sh['rounds']) <= keep_rounds]
      os.makedirs(os.path.join(tmp, 'data', 'shards'))
      for sh in shards:
        d_src, d_dst = os.path.join(src, 'data', 'shards', sh['id']), os.path.join(tmp, 'data', 'shards', sh['id'])
        os.makedirs(d_dst)
        for fname in os.listdir(d_src):
          _link_or_copy(os.path.join(d_src, fname), os.path.join(d_dst, fname))
      data.write_json_atomic(os.path.join(tmp, 'data', 'index.json'), dict(index, shards=shards))
    if rounds:
      data.write_json_atomic(os.path.join(tmp, 'dagger.json'), {'rounds': rounds}, indent=1)
      with open(os.path.join(tmp, 'dagger.md'), 'w') as f:
        f.write(dagger_loop.format_table(rounds))
    log_src = os.path.join(src, 'log.jsonl')
    if os.path.exists(log_src):
      with open(log_src, encoding='utf-8') as f, open(os.path.join(tmp, 'log.jsonl'), 'w', encoding='utf-8') as g:
        for line in f:
          if line.strip() and json.loads(line).get('step', 0) <= s:
            g.write(line)
    rec = dict(source=src, step=s, requested=str(step), dagger_rounds=[r['round'] for r in rounds],
               shards=len(shards), trajectories=int(sum(sh['num_trajectories'] for sh in shards)),
               made=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds'))
    data.write_json_atomic(os.path.join(tmp, 'fork.json'), rec, indent=1)
    os.chmod(tmp, 0o755)
    if os.path.isdir(dst):
      os.rmdir(dst)  # empty (checked above)
    os.rename(tmp, dst)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return rec


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog='python -m experiments.fork', description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--from', dest='src', required=True, help='the run directory to fork')
  p.add_argument('--to', dest='dst', required=True, help='the new run directory (absent or empty)')
  p.add_argument('--step', default='best', help="'best' (by SPL, the default), 'latest' or a committed step")
  a = p.parse_args(argv)
  try:
    rec = fork(a.src, a.dst, a.step)
  except (FileNotFoundError, FileExistsError, ValueError) as e:  # the user's paths and step, named
    print(f'error: {e}', file=sys.stderr)
    return 2
  print(f"forked {rec['source']} at step {rec['step']} into {os.path.abspath(a.dst)}: {rec['shards']} data shards "
        f"({rec['trajectories']} trajectories), DAgger rounds kept {rec['dagger_rounds'] or 'none'}")
  return 0


if __name__ == '__main__':
  sys.exit(main())
