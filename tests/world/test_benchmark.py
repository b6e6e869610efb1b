"""Smoke test of sim.benchmark: a tiny CPU run writes a table row and the JSON."""
import json

from sim import benchmark


def test_tiny_render_only_run(tmp_path, capsys):
  out = tmp_path / 'bench_sim.json'
  rows = benchmark.main(['--batches', '2', '--sizes', '16', '--iters', '1', '--steps', '1',
                         '--backends', 'jax', '--preset', 'tiny', '--no-physics',
                         '--out', str(out)])
  assert len(rows) == 1 and 'error' not in rows[0], rows
  assert rows[0]['render_fps'] > 0 and 'physics_fps' not in rows[0]
  saved = json.loads(out.read_text())
  assert saved['physics'] is False and saved['rows'][0]['worlds'] == 2
  assert 'device: cpu' in capsys.readouterr().out
