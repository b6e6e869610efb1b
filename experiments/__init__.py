"""Entry points (`python -m experiments.NAME`) and the glue between `sim` and `navid_jax`."""
import os


def enable_compile_cache() -> None:
  """Persistent XLA compilation cache (NAVID_JAX_CACHE, default ~/.cache/navid_jax/xla):
  a second run skips most compiles."""
  import jax
  path = os.environ.get('NAVID_JAX_CACHE', os.path.join(os.path.expanduser('~'), '.cache', 'navid_jax', 'xla'))
  jax.config.update('jax_compilation_cache_dir', path)
  jax.config.update('jax_persistent_cache_min_compile_time_secs', 1.0)


def run_tool(parse, run, argv: list[str]) -> int:
  """The `main` of a run-directory tool: parse argv, the compile cache on, `run(args)`; a
  missing run or checkpoint (FileNotFoundError) exits naming it; with `--out` the result is
  written as JSON atomically."""
  a = parse(argv)
  enable_compile_cache()
  try:
    res = run(a)
  except FileNotFoundError as e:
    raise SystemExit(f'error: {e}') from None
  if a.out:
    from navid_jax import data  # the package's own helpers only when a tool runs
    data.write_json_atomic(a.out, res, indent=1)
    print(f'wrote {a.out}')
  return 0
