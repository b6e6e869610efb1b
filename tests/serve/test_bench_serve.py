"""Smoke test of the serving benchmark (`python -m experiments.bench serve`) on CPU: a tiny
model (one layer each), 1 and 2 robots x 3 frames over loopback HTTP, one tick size."""
import json

import jax
import pytest

from experiments import bench_serve


def test_bench_serve_rows_and_json(tmp_path):
  out = tmp_path / 'bench_serve.json'
  res = bench_serve.main(['--preset', 'tiny', '--set', 'llm.depth=1', 'vision.depth=1', '--concurrency', '1', '2',
                          '--steps', '3', '--max-batch', '2', '--buckets', '2', '--out', str(out)])
  saved = json.loads(out.read_text())
  assert saved['device'] == res['device'] and saved['device'].startswith(jax.devices()[0].platform)
  assert saved['tick_sizes'] == [2]
  rows = saved['rows']
  assert [r['concurrency'] for r in rows] == [1, 2]
  for r in rows:
    assert r['errors'] == 0, r['error_messages']
    assert r['requests'] == 3 * r['concurrency'] and 1 <= r['queries'] <= r['requests']
    assert r['steps_per_s'] > 0 and 0 < r['p50_ms'] <= r['p99_ms']
    assert r['sessions'] == r['concurrency']   # non-stop actions: no session ended early
  assert rows[0]['queries'] < rows[0]['requests']   # multi-primitive answers: some /frames requests


def test_bench_serve_bad_flags():
  with pytest.raises(SystemExit, match='exceeds --max-batch 2'):
    bench_serve.main(['--preset', 'tiny', '--concurrency', '4', '--max-batch', '2'])
  with pytest.raises(SystemExit, match="'huge'"):
    bench_serve.main(['--preset', 'huge'])
