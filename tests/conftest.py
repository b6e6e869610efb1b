"""Shared test setup: persistent compilation cache, CPU default, GPU marker."""
import os
import pathlib

import jax
import pytest


def _default_xla_flag(name: str, value: str):
  """--name=value appended to XLA_FLAGS unless the caller set that flag."""
  if f'--{name}' not in os.environ.get('XLA_FLAGS', ''):
    os.environ['XLA_FLAGS'] = f"{os.environ.get('XLA_FLAGS', '')} --{name}={value}".strip()


# LLVM at -O2 in place of XLA's default -O3 for the CPU backend: the suite is mostly
# compiles of small programs it then runs briefly, and -O2 compiles them about 15% faster
# (a rollout: 33.6 s against 39.0 s) with the same run time. Set before jax makes its CPU
# client; a level the caller sets in XLA_FLAGS wins.
_default_xla_flag('xla_backend_optimization_level', '2')

# XLA's older elemental emitters in place of its CPU fusion emitters: on jaxlib 0.10 a cold
# suite takes 324 s against 447 s (2 cores, 2026-12-24; a rollout compiles in 10.2 s against
# 13.1 s and runs in 0.11 s against 0.08 s). Only on the jaxlib line it was measured on: XLA
# aborts on a flag it does not know, and a later one must be measured again. A setting the
# caller gives wins.
try:
  import jaxlib.version as _jv
  _JAXLIB = tuple(int(x) for x in _jv.__version__.split('.')[:2])
except (ImportError, ValueError):
  _JAXLIB = (0, 0)
if (0, 10) <= _JAXLIB < (0, 11):
  _default_xla_flag('xla_cpu_use_fusion_emitters', 'false')

_CACHE = pathlib.Path(os.environ.get('NAVID_JAX_CACHE', pathlib.Path(__file__).resolve().parent.parent / '.jax_cache'))
jax.config.update('jax_compilation_cache_dir', str(_CACHE))
jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.5)
jax.config.update('jax_persistent_cache_min_entry_size_bytes', 0)


# Modules by their cost on a cold 2-core CI machine (compiles dominate), largest first
# (measured with `--durations=0`, 2026-12-14). With `-n 2 --dist loadscope` each module is
# one unit of work handed out in collection order: the long ones go first so that no
# worker starts one of them last, alone.
_HEAVY_FIRST = ('train/test_pipeline_e2e.py', 'shard/test_sharding.py', 'agent/test_agent.py',
                'train/test_evaluate.py', 'train/test_bench_train.py', 'model/test_llm.py',
                'train/test_train_state.py', 'train/test_seq2seq.py', 'model/test_attention.py',
                'world/test_env.py', 'world/test_render.py', 'model/test_vision.py',
                'serve/test_serve.py', 'world/test_expert.py', 'agent/test_bench_agent.py',
                'world/test_benchmark.py')


def pytest_configure(config):
  # pytest-xdist >= 3.6 re-sorts loadscope's modules by their number of tests, which put the
  # 65 quick tests of test_actions first and the e2e module in the middle; keep our order.
  if hasattr(config.option, 'loadscopereorder'):
    config.option.loadscopereorder = False


def _rank(item) -> int:
  path = pathlib.Path(str(item.fspath)).as_posix()
  return next((i for i, m in enumerate(_HEAVY_FIRST) if path.endswith('tests/' + m)), len(_HEAVY_FIRST))


def pytest_collection_modifyitems(config, items):
  items.sort(key=_rank)  # stable: within a module, and among the rest, the order is kept
  has_gpu = any(d.platform == 'gpu' for d in jax.devices())
  skip = pytest.mark.skip(reason='needs a GPU')
  for item in items:
    if 'gpu' in item.keywords and not has_gpu:
      item.add_marker(skip)


# NAVID_COMPILE_LOG=FILE: every compile of the run, with the test that caused it, appended
# to FILE (`python tests/compile_census.py FILE` sums it).
if os.environ.get('NAVID_COMPILE_LOG'):
  import importlib.util
  _spec = importlib.util.spec_from_file_location('_compile_census', pathlib.Path(__file__).parent / 'compile_census.py')
  _census = importlib.util.module_from_spec(_spec)
  _spec.loader.exec_module(_census)
  _COMPILES = _census.log_compiles(os.environ['NAVID_COMPILE_LOG'])

  @pytest.hookimpl(tryfirst=True)
  def pytest_runtest_setup(item):
    _COMPILES.test = item.nodeid
