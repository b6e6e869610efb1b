"""Where a jitted call's device time goes: a kernel table from JAX's own profiler.

`kernel_table(fn, iters)` runs `fn` under `jax.profiler.trace`, reads the trace back with
`jax.profiler.ProfileData` (no TensorBoard plugin needed) and sums the duration of every
event on the device's stream lines by name: on a GPU these are the CUDA kernels and
copies (cuDNN, cuBLAS, XLA fusions), on the CPU the XLA thunks of the compute threads.
Per-iteration times and shares make it plain whether a step is bound by a few large
kernels or by many small ones (launch overhead).
"""
from __future__ import annotations

import collections
import glob
import os
import tempfile
from typing import Any, Callable

import jax


def _stream_lines(plane) -> list:
  lines = list(plane.lines)
  gpu = [ln for ln in lines if ln.name.startswith('Stream')]
  if gpu:
    return gpu
  return [ln for ln in lines if ln.name.startswith('tf_XLA')]  # CPU: the XLA compute threads


def read_events(trace_dir: str) -> dict[str, list[float]]:
  """{event name: [duration in microseconds, ...]} over the device planes of the newest
  trace under `trace_dir` (the host CPU plane when there is no device plane)."""
  files = sorted(glob.glob(os.path.join(trace_dir, '**', '*.xplane.pb'), recursive=True),
                 key=os.path.getmtime)
  if not files:
    raise FileNotFoundError(f'no *.xplane.pb under {trace_dir!r}: did the trace run?')
  data = jax.profiler.ProfileData.from_file(files[-1])
  planes = [p for p in data.planes if p.name.startswith('/device:')]
  if not planes:
    planes = [p for p in data.planes if p.name == '/host:CPU']
  out: dict[str, list[float]] = collections.defaultdict(list)
  for plane in planes:
    for line in _stream_lines(plane):
      for ev in line.events:
        out[ev.name].append(ev.duration_ns / 1e3)
  return dict(out)


# What a GPU event is, from its name, first match wins: cuDNN / Pallas attention kernels, then
# matrix products (cuBLAS's nvjet / cutlass / xmma kernels, XLA's Triton gemm fusions), then
# data movement (memcpy / memset, copy and transpose fusions), then reductions (layer norms,
# softmax, sums: XLA's reduce fusions), then the remaining XLA fusions (elementwise work), then
# anything else. On a CPU XLA folds the matmuls into fusions of other names, so there the kinds
# say little.
KERNEL_KINDS = (
    ('attention', ('sdpa', 'flash', 'fmha', 'attention')),
    ('gemm', ('gemm', 'nvjet', 'cublas', 'cutlass', 'xmma', 'matmul', 'dot')),
    ('copy', ('memcpy', 'memset', 'copy', 'transpose', 'dynamic-slice', 'dynamic_slice')),
    ('reduce', ('reduce', 'reduction')),
    ('elementwise', ('fusion', 'loop_', 'wrapped_')),
)


def kernel_kind(name: str) -> str:
  """The kind of a device event (KERNEL_KINDS' names, or 'other')."""
  low = name.lower()
  for kind, marks in KERNEL_KINDS:
    if any(m in low for m in marks):
      return kind
  return 'other'


def kernel_table(fn: Callable[[], Any], iters: int = 5, top: int = 12,
                 name_width: int = 96) -> dict[str, Any]:
  """Profile `iters` calls of `fn` (already compiled: call it once before). Returns
  {'iters', 'events_per_iter', 'busy_us_per_iter', 'kinds': {kind: {calls_per_iter,
  us_per_iter, share}} (every event, summed by `kernel_kind`), 'kernels': [{name, kind,
  calls_per_iter, us_per_iter, share}, ...] (the `top` largest by time)}. `busy` is the sum
  of event durations, not wall time: the gap between it and the step's wall time is idle
  device."""
  if iters < 1:
    raise ValueError(f'iters must be >= 1, got {iters}')
  with tempfile.TemporaryDirectory() as d:
    with jax.profiler.trace(d):
      for _ in range(iters):
        jax.block_until_ready(fn())
    events = read_events(d)
  total = sum(sum(v) for v in events.values())
  ranked = sorted(events.items(), key=lambda kv: -sum(kv[1]))
  def row(v: list[float]) -> dict:
    return dict(calls_per_iter=round(len(v) / iters, 2), us_per_iter=round(sum(v) / iters, 1),
                share=round(sum(v) / total, 4) if total else 0.0)

  kernels = [dict(name=name[:name_width], kind=kernel_kind(name), **row(v)) for name, v in ranked[:top]]
  by_kind: dict[str, list[float]] = collections.defaultdict(list)
  for name, v in events.items():
    by_kind[kernel_kind(name)] += v
  kinds = {k: row(v) for k, v in sorted(by_kind.items(), key=lambda kv: -sum(kv[1]))}
  return dict(iters=iters, events_per_iter=round(sum(len(v) for v in events.values()) / iters, 1),
              busy_us_per_iter=round(total / iters, 1), kinds=kinds, kernels=kernels)


def format_table(title: str, table: dict[str, Any]) -> str:
  """The table as text lines for a log."""
  lines = [f'{title}: {table["events_per_iter"]} device events and {table["busy_us_per_iter"]} us '
           f'busy per call (over {table["iters"]} calls)',
           f'  {"us/call":>9} {"share":>6} {"n/call":>7}  kind (every event)']
  for kind, k in table['kinds'].items():
    lines.append(f'  {k["us_per_iter"]:>9.1f} {100 * k["share"]:>5.1f}% {k["calls_per_iter"]:>7}  {kind}')
  lines.append(f'  {"us/call":>9} {"share":>6} {"n/call":>7}  kernel (the largest)')
  for k in table['kernels']:
    lines.append(f'  {k["us_per_iter"]:>9.1f} {100 * k["share"]:>5.1f}% {k["calls_per_iter"]:>7}  '
                 f'{k["kind"]:<11} {k["name"]}')
  return '\n'.join(lines)


def profiled(title: str, fn: Callable[[], Any], iters: int) -> dict[str, Any]:
  """{'kernels': table} for a benchmark row, the table printed; a profiler that fails (no
  CUPTI, say) gives {'kernels_error': why} instead, so the row keeps its timing."""
  try:
    table = kernel_table(fn, iters)
  except Exception as e:  # noqa: BLE001
    print(f'{title}: profiler failed: {e!r}'[:400], flush=True)
    return {'kernels_error': repr(e)[:400]}
  print(format_table(title, table), flush=True)
  return {'kernels': table}
