"""The suite's compile census: `log_compiles` writes a NAVID_COMPILE_LOG file (installed by
tests/conftest.py and the 8-device subprocess when the variable is set); run as a script,
this sums it: seconds of tracing, lowering and XLA compilation by test module and by
function, and persistent-cache hits.

    NAVID_COMPILE_LOG=/tmp/compiles.txt python -m pytest -n 2 --dist loadscope tests
    python tests/compile_census.py /tmp/compiles.txt [--top 40]
"""
import argparse
import collections
import logging
import os
import re
import sys
import time

_PAT = re.compile(r'Finished (tracing \+ transforming|jaxpr to MLIR module conversion|XLA compilation of) '
                  r'(.+?) in ([0-9.eE+-]+) sec')


def log_compiles(path: str, test: str = '(no test)'):
  """Append one line per jax trace, lowering, XLA compile and persistent-cache hit of this
  process to `path`: time, pid, the handler's `test` (set it as tests start), the message.
  Returns the handler."""
  import jax

  class Lines(logging.Handler):
    def emit(self, record):
      msg = record.getMessage().splitlines()[0]
      if msg.startswith(('Finished', 'Compiling ')) or 'cache hit' in msg.lower():
        with open(path, 'a') as f:
          f.write(f'{time.time():.1f}\t{os.getpid()}\t{self.test}\t{msg[:300]}\n')

  handler = Lines(logging.DEBUG)
  handler.test = test
  jax.config.update('jax_log_compiles', True)
  for name in ('jax._src.dispatch', 'jax._src.interpreters.pxla', 'jax._src.compiler', 'jax._src.compilation_cache'):
    logging.getLogger(name).addHandler(handler)
    logging.getLogger(name).setLevel(logging.DEBUG)
  return handler


def parse(lines, shapes_in_name: bool = False):
  """(module, test, stage, function, seconds) per line that timed a stage; hits counted apart."""
  rows, hits, shapes = [], collections.Counter(), {}
  for line in lines:
    parts = line.rstrip('\n').split('\t', 3)
    if len(parts) != 4:
      continue
    _, pid, test, msg = parts
    if msg.startswith('Compiling '):  # the next compile of this process: name its argument shapes
      shapes[pid] = msg.split(' with global shapes and types ', 1)[-1][:70]
      continue
    m = _PAT.search(msg)
    if m:
      stage = {'tracing + transforming': 'trace', 'jaxpr to MLIR module conversion': 'lower'}.get(m[1], 'compile')
      name = m[2].strip() + (f' {shapes.pop(pid, "")}' if stage == 'compile' and shapes_in_name else '')
      rows.append((test.split('::')[0], test, stage, name, float(m[3])))
    elif 'cache hit' in msg.lower():
      hits[test.split('::')[0]] += 1
  return rows, hits


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument('log')
  ap.add_argument('--top', type=int, default=40)
  ap.add_argument('--shapes', action='store_true', help='tell compiles apart by their argument shapes')
  a = ap.parse_args(argv)
  with open(a.log) as f:
    rows, hits = parse(f, a.shapes)
  by_mod = collections.defaultdict(lambda: collections.Counter())
  for mod, _, stage, _, s in rows:
    by_mod[mod][stage] += s
  print(f'{"module":58s} {"trace":>7s} {"lower":>7s} {"compile":>8s} {"hits":>5s}')
  for mod, c in sorted(by_mod.items(), key=lambda kv: -sum(kv[1].values())):
    print(f'{mod:58s} {c["trace"]:7.1f} {c["lower"]:7.1f} {c["compile"]:8.1f} {hits[mod]:5d}')
  tot = sum(by_mod.values(), collections.Counter())
  print(f'{"total":58s} {tot["trace"]:7.1f} {tot["lower"]:7.1f} {tot["compile"]:8.1f} {sum(hits.values()):5d}')
  fn = collections.defaultdict(lambda: [0.0, 0, set()])
  for mod, _, stage, name, s in rows:
    if stage == 'compile':
      e = fn[name]
      e[0] += s
      e[1] += 1
      e[2].add(mod.replace('tests/', ''))
  print(f'\nXLA compiles by function (top {a.top}): seconds, count, modules')
  for name, (s, n, mods) in sorted(fn.items(), key=lambda kv: -kv[1][0])[:a.top]:
    print(f'{s:8.1f} {n:4d}  {name[:110 if a.shapes else 50]:{110 if a.shapes else 50}s} {", ".join(sorted(mods))[:120]}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
