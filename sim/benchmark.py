"""Simulator throughput: frames per second of physics plus rendering, per backend.

`python -m experiments.bench sim [--batches 256 1024 4096] [--sizes 64 128] [--iters 3]
 [--steps 8] [--backends jax warp] [--chunk -1] [--preset small] [--out bench_sim.json]`

Axis legend: B worlds, T steps per timed call (lax.scan), H = W image size.

Per (backend, B, size) it times three jitted programs, each a lax.scan of T steps:
- render:  poses drift every step (so nothing is loop-invariant), frames rendered;
- physics: one action primitive per world per step (`sim.physics.step_primitive`);
- both:    physics step, then frames from the new robot poses (the simulator's step).
frames/s = B * T * iters / seconds, after one warm-up call (compilation excluded; the
warm-up's extra time is reported as compile seconds). Physics only does not depend on the
image size or the renderer: it is timed once per B and repeated in the later rows. Each
frame is consumed by a sum so XLA cannot drop it. Rows print as they finish and the JSON
is rewritten (atomically) after each, so a run cut short keeps what it measured. If
`sim.physics` is missing the physics columns say why and only rendering is timed.
"""
from __future__ import annotations

import argparse
import json
import os
import time
import traceback

import jax
import jax.numpy as jnp
import numpy as np

from sim import render as jax_render
from sim import scenes as scenes_lib
from sim.config import FORWARD, RIGHT, SimConfig, get_sim_config

PAIR_BUDGET = 2 ** 28   # ray-geom pairs per chunk when --chunk -1 (bounds unfused memory)


def _physics():
  """((init, step, pose_of), None) for a batch of worlds, or (None, reason) when physics is missing."""
  try:
    from sim import mjcf, physics  # pylint: disable=g-import-not-at-top
    step_primitive = physics.step_primitive
  except (ImportError, AttributeError) as e:
    return None, f'render only: sim.physics unavailable ({type(e).__name__}: {e})'

  def init(scenes, poses, cfg: SimConfig):
    template = mjcf.put_template(cfg)
    mx_b, axes = mjcf.batched_mjx_model(scenes, cfg, template)
    data = jax.vmap(lambda p: physics.make_data(template, p))(poses)
    return mx_b, axes, data

  def step(mx_b, axes, data, prim, cfg: SimConfig):
    return jax.vmap(step_primitive, in_axes=(axes, 0, 0, None))(mx_b, data, prim, cfg)

  return (init, step, physics.pose_of), None


def _start_poses(scenes, key) -> jax.Array:
  """f32[B,3]: centre of each scene's first room, random yaw."""
  box = scenes.room_box[:, 0]
  yaw = jax.random.uniform(key, box.shape[:1], minval=-np.pi, maxval=np.pi)
  return jnp.stack([(box[:, 0] + box[:, 2]) / 2, (box[:, 1] + box[:, 3]) / 2, yaw], -1)


def _renderer(backend: str, scenes, cfg: SimConfig, b: int, chunk: int):
  """frames(scenes, poses) -> uint8[B,H,W,3] for one backend."""
  if backend == 'jax':
    if chunk < 0:
      chunk = max(1, PAIR_BUDGET // (cfg.image_size ** 2 * cfg.num_geoms))
    chunk = None if chunk == 0 or chunk >= b else chunk
    return lambda s, p: jax_render.render_batch(s, p, cfg, chunk=chunk, rgb_only=True), chunk
  if backend == 'warp':
    import mujoco  # pylint: disable=g-import-not-at-top
    from sim import mjcf, render_warp  # pylint: disable=g-import-not-at-top
    if not render_warp.warp_available():
      raise RuntimeError('warp-lang not installed')
    one = jax.tree.map(lambda x: np.asarray(x[0]), scenes)
    template = mjcf.scene_to_mjmodel(one, cfg)
    cam = mujoco.mj_name2id(template, mujoco.mjtObj.mjOBJ_CAMERA, 'eye')
    r = render_warp.make_warp_renderer(template, np.arange(cfg.num_geoms), cfg, b, cam)
    return lambda s, p: render_warp.render_warp(r, s, p, cfg).rgb, None
  raise ValueError(f'unknown backend {backend!r}; expected jax or warp')


def _time(fn, args, iters: int) -> tuple[float, float]:
  """(seconds per call, compile seconds) of a jitted fn; the first call is the warm-up."""
  t0 = time.perf_counter()
  jax.block_until_ready(fn(*args))
  first = time.perf_counter() - t0
  t0 = time.perf_counter()
  for _ in range(iters):
    out = fn(*args)
  jax.block_until_ready(out)
  per_call = (time.perf_counter() - t0) / iters
  return per_call, max(first - per_call, 0.0)


def bench_one(backend: str, b: int, size: int, args, phys, physics_cache: dict | None = None) -> dict:
  """One table row: frames/s of render, physics and both for B worlds at size px.

  physics_cache: {B: physics_fps} shared by the rows of one run (physics only is the same
  program at every size and backend); a row that reuses it has physics_compile_s 0."""
  cfg = get_sim_config(args.preset, image_size=size)
  key = jax.random.key(args.seed)
  scenes = jax.jit(lambda k: scenes_lib.sample_scenes(k, b, cfg))(key)
  poses = _start_poses(scenes, jax.random.fold_in(key, 1))
  frames, chunk = _renderer(backend, scenes, cfg, b, args.chunk)
  t = args.steps
  row = {'backend': backend, 'worlds': b, 'px': size, 'steps_per_call': t, 'chunk': chunk,
         'geoms': cfg.num_geoms}

  @jax.jit
  def render_only(scenes, poses):
    def body(acc, i):
      p = poses + jnp.array([0.0, 0.0, 0.05]) * i                 # new view every step
      return acc + frames(scenes, p).astype(jnp.uint32).sum(), None
    return jax.lax.scan(body, jnp.uint32(0), jnp.arange(t, dtype=jnp.float32))[0]

  sec, comp = _time(render_only, (scenes, poses), args.iters)
  row['render_fps'], row['render_compile_s'] = b * t / sec, comp
  if phys is None:
    return row
  init, step, pose_of = phys
  mx_b, axes, data = init(scenes, poses, cfg)
  prims = jax.random.randint(jax.random.fold_in(key, 2), (t, b), FORWARD, RIGHT + 1)

  def run(with_render):
    @jax.jit
    def fn(mx_b, data, scenes):
      def body(carry, prim):
        data, acc = carry
        data = step(mx_b, axes, data, prim, cfg)
        if with_render:
          acc = acc + frames(scenes, jax.vmap(pose_of)(data)).astype(jnp.uint32).sum()
        return (data, acc), None
      (data, acc), _ = jax.lax.scan(body, (data, jnp.uint32(0)), prims)
      return data.qpos, acc
    return fn

  cache = {} if physics_cache is None else physics_cache
  row['physics_compile_s'] = 0.0
  if b not in cache:
    sec, row['physics_compile_s'] = _time(run(False), (mx_b, data, scenes), args.iters)
    cache[b] = b * t / sec
  row['physics_fps'] = cache[b]
  sec, comp = _time(run(True), (mx_b, data, scenes), args.iters)
  row['fps'], row['compile_s'] = b * t / sec, comp
  return row


def _table(rows: list[dict], device: str, note: str) -> str:
  cols = ('backend', 'worlds', 'px', 'render_fps', 'physics_fps', 'fps', 'chunk', 'compile_s')
  head = f'device: {device}' + (f'  ({note})' if note else '')
  lines = [head, ' | '.join(f'{c:>12}' for c in cols)]
  for r in rows:
    if 'error' in r:
      lines.append(f'{r["backend"]:>12} | {r["worlds"]:>12} | {r["px"]:>12} | error: {r["error"]}')
      continue
    cell = lambda v: f'{v:12,.0f}' if isinstance(v, float) else f'{str(v if v is not None else "-"):>12}'
    comp = sum(r.get(k, 0.0) for k in ('render_compile_s', 'physics_compile_s', 'compile_s'))
    lines.append(' | '.join(cell(r.get(c)) if c != 'compile_s' else f'{comp:12.1f}' for c in cols))
  return '\n'.join(lines)


def parse(argv: list[str]) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog='python -m experiments.bench sim', description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--batches', type=int, nargs='+', default=[256, 1024, 4096])
  p.add_argument('--sizes', type=int, nargs='+', default=[64, 128])
  p.add_argument('--iters', type=int, default=3, help='timed calls per program')
  p.add_argument('--steps', type=int, default=8, help='steps per call (lax.scan length)')
  p.add_argument('--backends', nargs='+', default=['jax', 'warp'], choices=['jax', 'warp'])
  p.add_argument('--chunk', type=int, default=-1,
                 help='worlds per render chunk (lax.map); -1 auto (PAIR_BUDGET), 0 none')
  p.add_argument('--preset', default='small', help='sim preset (sim.config.PRESETS)')
  p.add_argument('--no-physics', action='store_true', help='time rendering only')
  p.add_argument('--seed', type=int, default=0)
  p.add_argument('--out', default='bench_sim.json', help='JSON results path')
  a = p.parse_args(argv)
  if min(a.batches) <= 0 or min(a.sizes) <= 0 or a.iters <= 0 or a.steps <= 0:
    p.error(f'batches, sizes, iters and steps must be positive, got {a.batches} {a.sizes} '
            f'{a.iters} {a.steps}')
  return a


def _write_json(path: str, payload: dict) -> None:
  """Writes payload to path atomically (a temporary file, then os.replace)."""
  tmp = f'{path}.tmp'
  with open(tmp, 'w') as f:
    json.dump(payload, f, indent=1)
  os.replace(tmp, path)


def main(argv: list[str]) -> list[dict]:
  args = parse(argv)
  dev = jax.devices()[0]
  device = f'{dev.platform}:{dev.device_kind} x{jax.device_count()}'
  phys, note = (None, 'render only: --no-physics') if args.no_physics else _physics()
  print(_table([], device, note), flush=True)
  rows, physics_cache = [], {}
  payload = lambda: {'device': device, 'jax': jax.__version__, 'preset': args.preset,
                     'physics': phys is not None, 'note': note, 'steps_per_call': args.steps,
                     'iters': args.iters, 'rows': rows}
  for backend in args.backends:
    for size in args.sizes:
      for b in args.batches:
        t0 = time.perf_counter()
        try:
          row = bench_one(backend, b, size, args, phys, physics_cache)
        except Exception as e:  # one failing row (OOM, missing warp) must not end the run
          row = {'backend': backend, 'worlds': b, 'px': size,
                 'error': f'{type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ""}',
                 'trace': traceback.format_exc(limit=3)}
        row['row_s'] = time.perf_counter() - t0
        rows.append(row)
        print(_table(rows[-1:], device, note).splitlines()[-1] + f'   ({row["row_s"]:.0f} s)', flush=True)
        _write_json(args.out, payload())
  print(_table(rows, device, note))
  print(f'wrote {args.out}')
  return rows
