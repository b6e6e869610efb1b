"""Entry points (`python -m experiments.NAME`) and the glue between `sim` and `navid_jax`."""
import os


def enable_compile_cache() -> None:
  """Persistent XLA compilation cache (NAVID_JAX_CACHE, default ~/.cache/navid_jax/xla):
  a second run skips most compiles."""
  import jax
  path = os.environ.get('NAVID_JAX_CACHE', os.path.join(os.path.expanduser('~'), '.cache', 'navid_jax', 'xla'))
  jax.config.update('jax_compilation_cache_dir', path)
  jax.config.update('jax_persistent_cache_min_compile_time_secs', 1.0)
