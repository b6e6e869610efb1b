"""Shared test setup: persistent compilation cache, CPU default, GPU marker."""
import os
import pathlib

import jax
import pytest

_CACHE = pathlib.Path(os.environ.get('NAVID_JAX_CACHE', pathlib.Path(__file__).resolve().parent.parent / '.jax_cache'))
jax.config.update('jax_compilation_cache_dir', str(_CACHE))
jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.5)
jax.config.update('jax_persistent_cache_min_entry_size_bytes', 0)


# Modules by their cost on a cold 2-core CI machine (compiles dominate), largest first.
# With `-n 2 --dist loadscope` each module is one unit of work handed out in collection
# order: the long ones go first so that no worker starts one of them last, alone.
_HEAVY_FIRST = ('train/test_pipeline_e2e.py', 'shard/test_sharding.py', 'train/test_evaluate.py',
                'agent/test_agent.py', 'train/test_bench_train.py', 'train/test_seq2seq.py',
                'world/test_expert.py', 'agent/test_bench_agent.py', 'world/test_benchmark.py',
                'serve/test_serve.py')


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
