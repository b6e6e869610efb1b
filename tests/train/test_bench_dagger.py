"""Smoke test of the DAgger collection benchmark (`experiments.bench_dagger`) on CPU, tiny
preset, with pipeline.worlds / rollout_agent stubbed (no sim or agent compile): the
counts and rates, the table, the JSON, and an error at one batch size leaving the rest.
The real collector is exercised by tests/train/test_pipeline_e2e.py (DAgger round)."""
import json

import numpy as np
import pytest

from experiments import bench_dagger, pipeline


@pytest.fixture
def stubs(monkeypatch):
  calls = []

  def worlds(split, indices, scfg, seed=0, qa=False):
    n = len(indices)
    return pipeline.Worlds({'x': np.arange(n)}, {'y': np.arange(n) * 2}, [f'go {i}' for i in indices], [[]] * n)

  def rollout_agent(ag, params, w, scfg, key, beta=0.0, mesh=None):
    b, t = len(w.texts), scfg.max_steps
    if b == 3:
      raise MemoryError('out of memory at 3 worlds')
    calls.append((b, beta, t))
    lengths = 1 + (np.arange(b) * 5) % t                 # world i lives 1 + 5i (mod T) steps
    valid = np.arange(t)[None] < lengths[:, None]
    queried = valid & (np.arange(t)[None] % 2 == 0)      # a query every second step
    return dict(valid=valid, queried=queried, primitives=np.where(valid, 1, 0))

  monkeypatch.setattr(pipeline, 'worlds', worlds)
  monkeypatch.setattr(pipeline, 'rollout_agent', rollout_agent)
  return calls


def test_rows_and_outputs(stubs, tmp_path, capsys):
  out = tmp_path / 'bd.json'
  res = bench_dagger.main(['--batches', '4', '3', '2', '--max-steps', '8', '--iters', '2', '--out', str(out)])
  assert [c[0] for c in stubs] == [4, 4, 4, 2, 2, 2]          # first call + 2 timed, per size
  assert all(c[1] == 1.0 and c[2] == 8 for c in stubs)        # random weights: the expert drives
  r4, r3, r2 = res['rows']
  # B = 4: lengths 1, 6, 3 (11 mod 8), 8 -> 18 live steps, 1 + 3 + 2 + 4 = 10 queries; world 3 never stopped.
  assert (r4['env_steps'], r4['queries'], r4['finished'], r4['mean_len']) == (18, 10, 0.75, 4.5)
  assert r4['query_steps_per_s'] * r4['wall_s'] == pytest.approx(10)
  assert r4['episodes_per_s'] * r4['wall_s'] == pytest.approx(4)
  assert r4['env_steps_per_s'] * r4['wall_s'] == pytest.approx(18)
  assert 'MemoryError: out of memory at 3 worlds' in r3['error'] and 'wall_s' not in r3
  assert (r2['env_steps'], r2['queries']) == (7, 4)
  on_disk = json.loads(out.read_text())
  assert on_disk['device'].startswith('cpu') and len(on_disk['rows']) == 3 and on_disk['args']['beta'] == 1.0
  text = capsys.readouterr().out
  assert 'device: cpu' in text and 'query_steps_per_s' in text and 'episodes_per_s' in text


def test_bad_arguments():
  for bad in (['--batches', '0'], ['--beta', '1.5'], ['--iters', '0'], ['--preset', 'huge']):
    with pytest.raises(SystemExit):
      bench_dagger.parse_args(bad)
  assert bench_dagger.parse_args(['--run-dir', 'x']).beta == 0.75
