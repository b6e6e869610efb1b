"""An example robot (`python -m experiments.robot_client --url http://127.0.0.1:8000`): it
drives the simulator through the deployment server's HTTP API only, as a real robot would:
render the camera frame, send it compressed, execute the primitives it gets back, send the
frames it sees along the way.

    python -m experiments.robot_client [--url URL] [--split val_unseen] [--episodes 2]
        [--preset tiny] [--format jpeg|png] [--quality 90] [--max-steps N]

The loop per episode (the order of `navid_jax.serving`): POST /sessions with the
instruction; POST /step with the first frame -> an answer of k primitives (the first
already counted); execute a primitive, observe; while the last reply says frames are
pending, POST /frames with the new frame (the reply names the next primitive: the
answer's next one, or stop where the step cap falls); else POST /step. The episode ends
at the executed stop. PNG frames reach the model bit-exact (the tests compare with the
agent called directly); JPEG (the default, as on a robot's uplink) is lossy.
"""
from __future__ import annotations

import argparse
import http.client
import io
import json
import sys
import time
import urllib.parse
from typing import Any

import numpy as np

PRIMITIVE_IDS = {'stop': 0, 'forward': 1, 'left': 2, 'right': 3}   # sim.config's ids


class HTTPError(Exception):
  """A non-2xx reply: status and the server's message."""

  def __init__(self, status: int, body: dict):
    super().__init__(f'HTTP {status}: {body.get("error", body)}')
    self.status, self.body = status, body


def encode_frame(frame_HW3: np.ndarray, fmt: str = 'png', quality: int = 90) -> bytes:
  """uint8 [H,W,3] -> PNG or JPEG bytes."""
  from PIL import Image
  if fmt not in ('png', 'jpeg'):
    raise ValueError(f"format must be 'png' or 'jpeg', got {fmt!r}")
  buf = io.BytesIO()
  Image.fromarray(np.asarray(frame_HW3, np.uint8)).save(buf, format=fmt.upper(), **(
      {'quality': int(quality)} if fmt == 'jpeg' else {}))
  return buf.getvalue()


class Client:
  """The server's API over one keep-alive HTTP connection (one client per thread)."""

  def __init__(self, url: str = 'http://127.0.0.1:8000', timeout: float = 120.0, fmt: str = 'png',
               quality: int = 90):
    u = urllib.parse.urlsplit(url)
    if u.scheme != 'http' or not u.hostname:
      raise ValueError(f'url must be http://HOST:PORT, got {url!r}')
    self.host, self.port, self.timeout = u.hostname, u.port or 80, timeout
    self.fmt, self.quality = fmt, quality
    self._conn: http.client.HTTPConnection | None = None

  def request(self, method: str, path: str, body: bytes | None = None,
              content_type: str | None = None) -> tuple[int, dict]:
    """(status, JSON reply); reconnects once if the server closed the connection."""
    headers = {'Content-Type': content_type} if content_type else {}
    for attempt in (0, 1):
      if self._conn is None:
        self._conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout)
      try:
        self._conn.request(method, path, body=body, headers=headers)
        r = self._conn.getresponse()
        data = r.read()
        if r.getheader('Connection', '').lower() == 'close':
          self.close()
        return r.status, json.loads(data) if data else {}
      except (http.client.RemoteDisconnected, ConnectionResetError, BrokenPipeError):
        self.close()
        if attempt:
          raise
    raise AssertionError('unreachable')

  def _ok(self, method: str, path: str, body: bytes | None = None, content_type: str | None = None) -> dict:
    status, reply = self.request(method, path, body, content_type)
    if not 200 <= status < 300:
      raise HTTPError(status, reply)
    return reply

  def health(self) -> dict:
    return self._ok('GET', '/health')

  def create(self, instruction: str, max_steps: int | None = None) -> dict:
    body: dict[str, Any] = {'instruction': instruction}
    if max_steps is not None:
      body['config'] = {'max_steps': int(max_steps)}
    return self._ok('POST', '/sessions', json.dumps(body).encode(), 'application/json')

  def _image(self, path: str, frame_HW3: np.ndarray) -> dict:
    return self._ok('POST', path, encode_frame(frame_HW3, self.fmt, self.quality), f'image/{self.fmt}')

  def step(self, sid: str, frame_HW3: np.ndarray) -> dict:
    return self._image(f'/sessions/{sid}/step', frame_HW3)

  def frames(self, sid: str, frame_HW3: np.ndarray) -> dict:
    return self._image(f'/sessions/{sid}/frames', frame_HW3)

  def get(self, sid: str) -> dict:
    return self._ok('GET', f'/sessions/{sid}')

  def delete(self, sid: str) -> dict:
    return self._ok('DELETE', f'/sessions/{sid}')

  def close(self) -> None:
    if self._conn is not None:
      self._conn.close()
      self._conn = None


class Sim:
  """One simulated world at a time: jitted batched env functions (B = 1) of a sim config."""

  def __init__(self, scfg):
    import jax
    from sim import env as env_lib
    self.scfg = scfg
    self.env = env_lib.make_batched(scfg)
    self._metrics = jax.jit(jax.vmap(lambda st: env_lib.episode_metrics(st, scfg)))

  def worlds(self, split: str, indices, seed: int = 0) -> list[tuple[Any, str]]:
    """[(env state [1], instruction)] of episodes `indices` of a split (`pipeline.worlds`,
    sampled in one call)."""
    import jax
    from experiments import pipeline
    w = pipeline.worlds(split, list(indices), self.scfg, seed)
    one = lambda tree, i: jax.tree_util.tree_map(lambda x: x[i:i + 1], tree)
    return [(self.env.reset(one(w.scenes, i), one(w.episodes, i)), w.texts[i]) for i in range(len(w.texts))]

  def observe(self, state) -> np.ndarray:
    return np.asarray(self.env.observe(state))[0]

  def step(self, state, primitive: str):
    import jax.numpy as jnp
    return self.env.step(state, jnp.asarray([PRIMITIVE_IDS[primitive]], jnp.int32))

  def metrics(self, state) -> dict[str, float]:
    import jax
    return {k: float(v[0]) for k, v in jax.device_get(self._metrics(state)).items()}


def run_episode(client: Client, sim: Sim, state, instruction: str, max_steps: int | None = None,
                delete: bool = True) -> tuple[Any, dict]:
  """Drive one episode through the server -> (final env state, record: session id,
  answers (the /step replies), primitives executed, latencies in ms, stop reason)."""
  sid = client.create(instruction, max_steps)['session_id']
  answers, executed, lat = [], [], []
  reply = client.step(sid, sim.observe(state))
  answers.append(reply)
  lat.append(reply['latency_ms'])
  nxt = reply['primitives'][0]
  while True:
    state = sim.step(state, nxt)
    executed.append(nxt)
    if nxt == 'stop' or bool(np.asarray(state.done)[0]):
      break
    frame = sim.observe(state)
    if reply['pending']:
      reply = client.frames(sid, frame)
      nxt = reply['primitive']
    else:
      reply = client.step(sid, frame)
      answers.append(reply)
      nxt = reply['primitives'][0]
    lat.append(reply['latency_ms'])
  info = client.get(sid)
  if delete:
    client.delete(sid)
  return state, dict(session_id=sid, instruction=instruction, answers=answers, primitives=executed,
                     latency_ms=lat, stop_reason=info['stop_reason'], steps=info['step'])


def main(argv: list[str] | None = None) -> int:
  ap = argparse.ArgumentParser(prog='python -m experiments.robot_client', description=__doc__.split('\n')[0])
  ap.add_argument('--url', default='http://127.0.0.1:8000')
  ap.add_argument('--split', default='val_unseen')
  ap.add_argument('--episodes', type=int, default=2)
  ap.add_argument('--seed', type=int, default=0)
  ap.add_argument('--preset', default=None, help="sim preset (default: the one rendering the server's image size)")
  ap.add_argument('--max-steps', type=int, default=None, help="step cap (default: the sim preset's)")
  ap.add_argument('--format', default='jpeg', choices=['jpeg', 'png'])
  ap.add_argument('--quality', type=int, default=90, help='JPEG quality')
  args = ap.parse_args(argv)
  if args.episodes < 1:
    print(f'error: --episodes must be >= 1, got {args.episodes}', file=sys.stderr)
    return 2
  from experiments import enable_compile_cache
  from sim import config as sim_config
  enable_compile_cache()
  client = Client(args.url, fmt=args.format, quality=args.quality)
  try:
    health = client.health()
  except OSError as e:
    print(f'error: no server at {args.url}: {e}', file=sys.stderr)
    return 2
  if args.preset is None:
    names = [n for n, c in sim_config.PRESETS.items() if c.image_size == health['image_size']]
    preset = names[0] if names else 'tiny'
  else:
    preset = args.preset
  overrides = {} if args.max_steps is None else {'max_steps': args.max_steps}
  try:
    scfg = sim_config.get_sim_config(preset, **overrides)
  except ValueError as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  cap = min(scfg.max_steps, health['max_steps'])
  sim = Sim(scfg)
  print(f'server {args.url}: {health.get("policy", "?")} on {health["device"]}; sim preset {preset} '
        f'({scfg.image_size} px), step cap {cap}, {args.format} frames', flush=True)
  for i, (start, text) in enumerate(sim.worlds(args.split, range(args.episodes), args.seed)):
    t0 = time.perf_counter()
    state, rec = run_episode(client, sim, start, text, max_steps=cap)
    m = sim.metrics(state)
    lat = np.asarray(rec['latency_ms'])
    print(f'{args.split}:{i} {len(rec["primitives"])} primitives, {len(rec["answers"])} queries, '
          f'stop: {rec["stop_reason"]}; SR {m["success"]:.0f} SPL {m["spl"]:.2f} NE {m["ne"]:.2f} m; '
          f'latency p50 {np.percentile(lat, 50):.1f} ms p99 {np.percentile(lat, 99):.1f} ms; '
          f'{time.perf_counter() - t0:.1f} s', flush=True)
  client.close()
  return 0


if __name__ == '__main__':
  sys.exit(main())
