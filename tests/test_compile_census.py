"""tests/compile_census.py: the sums of a NAVID_COMPILE_LOG file by module, stage and function."""
import importlib.util
import pathlib

_spec = importlib.util.spec_from_file_location('compile_census', pathlib.Path(__file__).parent / 'compile_census.py')
census = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(census)

LOG = '\n'.join([
    '1.0\t11\ttests/a/test_x.py::test_one\tFinished tracing + transforming run for pjit in 0.5 sec',
    '1.1\t11\ttests/a/test_x.py::test_one\tFinished jaxpr to MLIR module conversion jit(run) in 0.25 sec',
    '1.2\t11\ttests/a/test_x.py::test_one\tCompiling jit(run) with global shapes and types (ShapedArray(int32[2]),).',
    '1.3\t11\ttests/a/test_x.py::test_one\tFinished XLA compilation of jit(run) in 2.0 sec',
    '1.4\t12\ttests/b/test_y.py::test_two\tCompiling jit(run) with global shapes and types (ShapedArray(int32[8]),).',
    '1.5\t12\ttests/b/test_y.py::test_two\tFinished XLA compilation of jit(run) in 1e+00 sec',
    '1.6\t12\ttests/b/test_y.py::test_two\tPersistent compilation cache hit for \'jit(step)\'',
    'a line of another shape',
]) + '\n'


def test_parse_sums_stages_and_counts_hits():
  rows, hits = census.parse(LOG.splitlines(True))
  assert [(m, st, fn, s) for m, _, st, fn, s in rows] == [
      ('tests/a/test_x.py', 'trace', 'run for pjit', 0.5), ('tests/a/test_x.py', 'lower', 'jit(run)', 0.25),
      ('tests/a/test_x.py', 'compile', 'jit(run)', 2.0), ('tests/b/test_y.py', 'compile', 'jit(run)', 1.0)]
  assert hits == {'tests/b/test_y.py': 1}
  # --shapes: each compile is told apart by its own process's argument shapes
  rows, _ = census.parse(LOG.splitlines(True), shapes_in_name=True)
  assert [fn for _, _, st, fn, _ in rows if st == 'compile'] == [
      'jit(run) (ShapedArray(int32[2]),).', 'jit(run) (ShapedArray(int32[8]),).']


def test_main_prints_modules_and_functions(tmp_path, capsys):
  p = tmp_path / 'log.txt'
  p.write_text(LOG)
  assert census.main([str(p), '--top', '5']) == 0
  out = capsys.readouterr().out
  mods = {l.split()[0]: l.split()[1:] for l in out.splitlines() if l.startswith(('tests/', 'total'))}
  assert mods['tests/a/test_x.py'] == ['0.5', '0.2', '2.0', '0'] and mods['tests/b/test_y.py'] == ['0.0', '0.0', '1.0', '1']
  assert mods['total'] == ['0.5', '0.2', '3.0', '1']
  assert any(l.split()[:2] == ['3.0', '2'] and 'jit(run)' in l for l in out.splitlines())
