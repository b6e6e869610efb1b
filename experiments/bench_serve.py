"""Serving benchmark (`python -m experiments.bench serve`): steps/s and p50/p99 latency of
the deployment server over loopback HTTP for 1, 8 and 32 concurrent robots.

What runs: the real server (`experiments.serve`, `navid_jax.serving`) in this process on
127.0.0.1, a `--preset` model with random weights (small on a GPU, tiny elsewhere;
`--dtype` compute and weight dtype), and C client threads (`experiments.robot_client.Client`,
one keep-alive connection each) that each send `--steps` frames: /step when no frames are
pending, else /frames, as a robot does. Frames are pre-encoded JPEGs of `--frame-size` px
(default: the model's size; larger ones are resized by the server, its decode included).
The agent executes a fixed non-stop action at each query (index 1 + t mod (A-1): 1..M
primitives, a query about every second step, as in `bench agent`'s throughput rows); the
model still runs its full query and candidate scoring. A session that reaches its step
cap is deleted and replaced (counted in `sessions`).

Per concurrency: steps/s = frame requests / wall time from the start barrier to the last
reply; latency = client-side wall time of each frame request (p50, p99), beside the
server's own `latency_ms` (decode + queue + device); mean rows per device tick.
Compilation (every tick size: `--buckets`, default powers of 2 up to `--max-batch`;
a tick pads its rows to the next size) happens before timing.
"""
from __future__ import annotations

import argparse
import threading
import time
from typing import Any

import jax
import numpy as np

from experiments import robot_client, serve
from navid_jax import agent as agent_lib
from navid_jax import data, serving
from navid_jax.bench_navid import BENCH_INSTRUCTION, bench_tokenizer, random_navid_params
from navid_jax.config import PRESETS, override

COLS = ('concurrency', 'requests', 'queries', 'sessions', 'wall_s', 'steps_per_s', 'p50_ms', 'p99_ms',
        'server_p50_ms', 'server_p99_ms', 'mean_tick_rows', 'errors')


class NonStopAgent(agent_lib.Agent):
  """The agent with action 1 + t mod (A-1) executed at every query (never stop); the model's
  own query pass and choice are computed as usual (`forced_action`)."""

  def act_fn(self, params, state, frame_BHW3, key, forced_action=None):
    return super().act_fn(params, state, frame_BHW3, key, 1 + state.t % (self.A - 1))


def _client_loop(url: str, instruction: str, frames: list[bytes], steps: int, barrier: threading.Barrier,
                 out: dict):
  c = robot_client.Client(url)
  lat, srv, queries, sessions, errors = [], [], 0, 0, []
  try:
    sid, pending = c.create(instruction)['session_id'], 0
    sessions += 1
    barrier.wait()
    for k in range(steps):
      path = f'/sessions/{sid}/{"frames" if pending else "step"}'
      t0 = time.perf_counter()
      status, reply = c.request('POST', path, frames[k % len(frames)], 'image/jpeg')
      lat.append((time.perf_counter() - t0) * 1e3)
      if status != 200:
        errors.append(f'{status}: {reply.get("error")}')
        break
      srv.append(reply['latency_ms'])
      queries += path.endswith('step')
      pending = reply['pending']
      if reply['done']:
        c.delete(sid)
        sid, pending = c.create(instruction)['session_id'], 0
        sessions += 1
    c.delete(sid)
  except Exception as e:  # noqa: BLE001  recorded in the row
    errors.append(f'{type(e).__name__}: {e}')
    if barrier.n_waiting:
      barrier.abort()
  finally:
    c.close()
    out.update(lat=lat, srv=srv, queries=queries, sessions=sessions, errors=errors, end=time.perf_counter())


def measure(url: str, mgr: serving.SessionManager, concurrency: int, steps: int, frames: list[bytes],
            instruction: str) -> dict[str, Any]:
  """One row: `concurrency` client threads x `steps` frame requests against the server at url."""
  ticks0, rows0 = mgr.ticks, mgr.tick_rows
  barrier = threading.Barrier(concurrency + 1)
  outs = [dict() for _ in range(concurrency)]
  threads = [threading.Thread(target=_client_loop, args=(url, instruction, frames, steps, barrier, o)) for o in outs]
  for t in threads:
    t.start()
  try:
    barrier.wait(timeout=600)
  except threading.BrokenBarrierError:
    pass
  t0 = time.perf_counter()
  for t in threads:
    t.join()
  wall = max([o['end'] for o in outs] + [t0]) - t0
  lat = np.concatenate([o['lat'] for o in outs] + [np.zeros(0)])
  srv = np.concatenate([o['srv'] for o in outs] + [np.zeros(0)])
  errors = sorted((e for o in outs for e in o['errors']), key=lambda e: e.startswith('BrokenBarrier'))
  pct = lambda x, q: float(np.percentile(x, q)) if x.size else float('nan')
  ticks = mgr.ticks - ticks0
  return dict(concurrency=concurrency, requests=int(srv.size), queries=sum(o['queries'] for o in outs),
              sessions=sum(o['sessions'] for o in outs), wall_s=wall,
              steps_per_s=srv.size / wall if wall > 0 else float('nan'), p50_ms=pct(lat, 50), p99_ms=pct(lat, 99),
              server_p50_ms=pct(srv, 50), server_p99_ms=pct(srv, 99),
              mean_tick_rows=(mgr.tick_rows - rows0) / ticks if ticks else float('nan'),
              errors=len(errors), error_messages=errors[:5])


def _cell(v: Any) -> str:
  return f'{v:.2f}' if isinstance(v, float) else str(v)


def format_table(rows: list[dict]) -> str:
  cells = [[_cell(r.get(c, '')) for c in COLS] for r in rows]
  widths = [max([len(c)] + [len(x[i]) for x in cells]) for i, c in enumerate(COLS)]
  line = lambda xs: '  '.join(x.ljust(w) for x, w in zip(xs, widths)).rstrip()
  return '\n'.join([line(COLS), line(['-' * w for w in widths])] + [line(x) for x in cells])


def main(argv: list[str] | None = None) -> dict[str, Any]:
  """CLI entry: prints the table, writes --out, returns the result dict."""
  on_gpu = jax.devices()[0].platform == 'gpu'
  ap = argparse.ArgumentParser(prog='bench serve', description=__doc__.split('\n')[0])
  ap.add_argument('--preset', default='small' if on_gpu else 'tiny', help='model preset (random weights)')
  ap.add_argument('--set', nargs='*', default=[], help="overrides of the preset, 'a.b=value'")
  ap.add_argument('--dtype', default='bfloat16' if on_gpu else None, choices=['float32', 'bfloat16', 'float16'],
                  help="compute and weight dtype (default: bfloat16 on a GPU, else the preset's)")
  ap.add_argument('--concurrency', type=int, nargs='+', default=[1, 8, 32], help='concurrent robots per row')
  ap.add_argument('--steps', type=int, default=64 if on_gpu else 8, help='frame requests per robot')
  ap.add_argument('--max-batch', type=int, default=None, help='device slots (default: the largest concurrency)')
  ap.add_argument('--buckets', type=int, nargs='*', default=None,
                  help='tick batch sizes to compile (default: powers of 2 up to --max-batch)')
  ap.add_argument('--batch-wait-ms', type=float, default=5.0,
                  help="a tick waits up to this long for every live session's frame (ServeConfig)")
  ap.add_argument('--frame-size', type=int, default=None, help="JPEG frame side in px (default: the model's)")
  ap.add_argument('--out', default='bench_serve.json')
  args = ap.parse_args(argv)
  if args.preset not in PRESETS:
    raise SystemExit(f'unknown preset {args.preset!r}; expected one of {sorted(PRESETS)}')
  if min(args.concurrency) < 1 or args.steps < 1:
    raise SystemExit(f'--concurrency values and --steps must be >= 1, got {args.concurrency}, {args.steps}')
  max_batch = args.max_batch or max(args.concurrency)
  if max(args.concurrency) > max_batch:
    raise SystemExit(f'--concurrency {max(args.concurrency)} exceeds --max-batch {max_batch}')
  cfg = override(PRESETS[args.preset], args.set + ([f'dtype={args.dtype}'] if args.dtype else []))
  dev = jax.devices()[0]
  device = f'{dev.platform}:{dev.device_kind}'
  print(f'device: {device}  (jax {jax.__version__}); preset {args.preset} ({cfg.dtype}), '
        f'{max_batch} slots', flush=True)
  params = random_navid_params(cfg, jax.random.key(0), cfg.dtype)
  tok = bench_tokenizer(cfg.llm.vocab_size)
  ag = NonStopAgent(cfg, tok, agent_lib.AgentConfig(max_steps=args.steps + 8))
  buckets = tuple(b for b in (args.buckets or ()) if b <= max_batch)   # () = ServeConfig's powers of 2
  mgr = serving.SessionManager(ag, params, serving.ServeConfig(max_batch=max_batch, buckets=buckets,
                                                                   batch_wait_ms=args.batch_wait_ms),
                               meta=dict(policy=f'random {args.preset}'))
  compile_s = mgr.warmup()
  print(f'compiled tick sizes {list(mgr.cfg.tick_sizes)} in {compile_s:.1f} s', flush=True)
  side = args.frame_size or cfg.vision.image_size
  rng = np.random.default_rng(0)
  frames = [robot_client.encode_frame(rng.integers(0, 256, (side, side, 3), np.uint8), 'jpeg') for _ in range(4)]
  srv = serve.make_server(mgr, '127.0.0.1', 0)
  th = threading.Thread(target=srv.serve_forever, daemon=True)
  th.start()
  rows = []
  try:
    ins = BENCH_INSTRUCTION   # past max_instruction_len tokens the server keeps the end, as bench agent does
    measure(srv.url, mgr, 1, 2, frames, ins)   # untimed: first requests, connections, session reset path
    for c in args.concurrency:
      row = dict(measure(srv.url, mgr, c, args.steps, frames, ins), preset=args.preset, dtype=cfg.dtype)
      rows.append(row)
      print('  '.join(f'{k}={_cell(row[k])}' for k in COLS), flush=True)
  finally:
    srv.shutdown()
    srv.server_close()
    mgr.close()
  result = dict(device=device, jax=jax.__version__, args=vars(args), compile_s=compile_s,
                tick_sizes=list(mgr.cfg.tick_sizes), frame_size=side, rows=rows)
  data.write_json_atomic(args.out, result, indent=1)
  print(f'\ndevice: {device}; loopback HTTP, JPEG {side} px frames, preset {args.preset} ({cfg.dtype})')
  print(format_table(rows))
  print(f'wrote {args.out}')
  return result


if __name__ == '__main__':
  main()
