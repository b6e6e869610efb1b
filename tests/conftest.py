"""Shared test setup: persistent compilation cache, CPU default, GPU marker."""
import os
import pathlib

import jax
import pytest

_CACHE = pathlib.Path(os.environ.get('NAVID_JAX_CACHE', pathlib.Path(__file__).resolve().parent.parent / '.jax_cache'))
jax.config.update('jax_compilation_cache_dir', str(_CACHE))
jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.5)
jax.config.update('jax_persistent_cache_min_entry_size_bytes', 0)


def pytest_collection_modifyitems(config, items):
  has_gpu = any(d.platform == 'gpu' for d in jax.devices())
  skip = pytest.mark.skip(reason='needs a GPU')
  for item in items:
    if 'gpu' in item.keywords and not has_gpu:
      item.add_marker(skip)
