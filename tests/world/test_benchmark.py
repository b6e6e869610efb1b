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


def test_tiny_physics_run_times_physics_once_per_batch(tmp_path, capsys):
  out = tmp_path / 'bench_sim.json'
  # The same size twice: the second row's programs come from the compile cache, and physics
  # only must come from the row cache (timed once per batch size).
  rows = benchmark.main(['--batches', '2', '--sizes', '8', '8', '--iters', '1', '--steps', '1',
                         '--backends', 'jax', '--preset', 'tiny', '--out', str(out)])
  assert [r.get('error') for r in rows] == [None, None], rows
  assert all(r['fps'] > 0 and r['physics_fps'] > 0 and r['render_fps'] > 0 for r in rows)
  assert rows[1]['physics_fps'] == rows[0]['physics_fps'] and rows[1]['physics_compile_s'] == 0.0
  saved = json.loads(out.read_text())
  assert saved['physics'] is True and [r['px'] for r in saved['rows']] == [8, 8]
  assert not (tmp_path / 'bench_sim.json.tmp').exists()
  printed = capsys.readouterr().out
  assert printed.count('jax |') >= 4      # each row printed as it finished, then the table
