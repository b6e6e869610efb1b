"""The deployment server (`python -m experiments.serve --run-dir DIR`): robots stream JPEG or
PNG frames over HTTP and get back the parsed language action, as in the paper's real-robot
setup. Sessions, batching and the device live in `navid_jax.serving`; this module is the
HTTP layer (stdlib `http.server`, one thread per connection, keep-alive) and the entry.

    python -m experiments.serve --run-dir runs/tiny [--checkpoint best] [--preset tiny]
        [--host 127.0.0.1 --port 8000] [--max-batch 8] [--idle-timeout 300]

API (schema: `OPENAPI`, also at GET /openapi.json); every error is JSON {"error", "status"}:
  POST   /sessions               {"instruction": str, "config": {"max_steps": int}?} -> session
  POST   /sessions/{id}/step     body: one JPEG/PNG frame -> the answer (a query)
  POST   /sessions/{id}/frames   body: the frame seen after an executed primitive -> next primitive
  GET    /sessions/{id}          state, step count, pending frames, last answer
  DELETE /sessions/{id}
  GET    /health, GET /openapi.json
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from navid_jax import serving
from navid_jax.serving import ServeError

_DRAIN_LIMIT = 64 * 2**20   # a too-large body up to this size is read and dropped, so the
                            # client sees the 413 instead of a connection reset
_SESSION = re.compile(r'^/sessions/([^/]+)(/step|/frames)?$')
_FIXED = {'/health': 'GET', '/openapi.json': 'GET', '/sessions': 'POST'}   # path -> its one method

_ERROR = {'$ref': '#/components/schemas/Error'}
_IMAGE_BODY = {'required': True, 'description': 'One RGB frame, any size (the largest centred square '
               'is resized to the model input); the format is read from the bytes.',
               'content': {'image/jpeg': {'schema': {'type': 'string', 'format': 'binary'}},
                           'image/png': {'schema': {'type': 'string', 'format': 'binary'}}}}
_ID = [{'name': 'id', 'in': 'path', 'required': True, 'schema': {'type': 'string'},
        'description': 'session id from POST /sessions (unguessable, 32 url-safe characters)'}]


def _json(schema_ref: str, desc: str) -> dict:
  schema = {'$ref': f'#/components/schemas/{schema_ref}'}
  return {'description': desc, 'content': {'application/json': {'schema': schema}}}


def _errors(*codes: int) -> dict:
  text = {400: 'malformed request (JSON syntax, corrupt or empty image, bad Content-Length)',
          404: 'unknown, deleted or evicted session', 409: 'wrong order (frames pending, none pending, '
          'episode done) or a request for the session already in progress', 411: 'no Content-Length',
          413: 'body or image over the size limit', 415: 'body is not a JPEG or PNG image',
          422: 'invalid field (instruction not text, empty or over the character limit; config)',
          503: 'every session slot in use', 504: 'no device result in time'}
  return {str(c): {'description': text[c], 'content': {'application/json': {'schema': _ERROR}}} for c in codes}


OPENAPI: dict[str, Any] = {
    'openapi': '3.1.0',
    'info': {'title': 'NaVid-JAX deployment server', 'version': '1.0.0',
             'description': 'Video-based VLN agent: stream monocular RGB frames, get the next language '
                            'action. After an answer of k primitives, the robot executes them and posts '
                            'the frame it sees after each of the first k-1 to /frames, then the next '
                            'frame to /step, so the history equals what training showed.'},
    'paths': {
        '/health': {'get': {'summary': 'Liveness, capacity and model facts',
                            'responses': {'200': _json('Health', 'server state')}}},
        '/openapi.json': {'get': {'summary': 'This schema', 'responses': {'200': {'description': 'OpenAPI 3.1'}}}},
        '/sessions': {'post': {
            'summary': 'Start an episode',
            'requestBody': {'required': True, 'content': {'application/json': {
                'schema': {'$ref': '#/components/schemas/NewSession'}}}},
            'responses': {'201': _json('Session', 'the new session'), **_errors(400, 411, 413, 422, 503)}}},
        '/sessions/{id}': {
            'parameters': _ID,
            'get': {'summary': 'Session state', 'responses': {'200': _json('Session', 'state'), **_errors(404)}},
            'delete': {'summary': 'End a session and free its slot',
                       'responses': {'200': _json('Deleted', 'deleted'), **_errors(404)}}},
        '/sessions/{id}/step': {'post': {
            'summary': 'The next action for this frame (a model query)', 'parameters': _ID,
            'requestBody': _IMAGE_BODY,
            'responses': {'200': _json('Answer', 'the whole answer; its first primitive is counted as executed'),
                          **_errors(400, 404, 409, 411, 413, 415, 504)}}},
        '/sessions/{id}/frames': {'post': {
            'summary': 'The frame seen after executing a primitive of the last answer (not its last)',
            'parameters': _ID, 'requestBody': _IMAGE_BODY,
            'responses': {'200': _json('FrameAck', 'the next primitive to execute'),
                          **_errors(400, 404, 409, 411, 413, 415, 504)}}},
    },
    'components': {'schemas': {
        'Error': {'type': 'object', 'required': ['error', 'status'],
                  'properties': {'error': {'type': 'string'}, 'status': {'type': 'integer'}}},
        'NewSession': {'type': 'object', 'required': ['instruction'], 'additionalProperties': False,
                       'properties': {'instruction': {'type': 'string', 'minLength': 1,
                                                      'maxLength': 2000,
                                                      'description': "past the model's max_instruction_len "
                                                                     'tokens its end is kept, as in training'},
                                      'config': {'type': 'object', 'additionalProperties': False, 'properties': {
                                          'max_steps': {'type': 'integer', 'minimum': 1,
                                                        'description': "primitive step cap, <= the server's"}}}}},
        'Session': {'type': 'object', 'properties': {
            'session_id': {'type': 'string'}, 'status': {'enum': ['ready', 'executing', 'done']},
            'instruction': {'type': 'string'}, 'instruction_tokens': {'type': 'integer'},
            'truncated': {'type': 'boolean', 'description': 'the instruction was longer than the model reads'},
            'step': {'type': 'integer', 'description': 'primitives handed out'},
            'frames': {'type': 'integer', 'description': 'frames in the history'},
            'pending': {'type': 'integer', 'description': 'frames expected at /frames before the next /step'},
            'done': {'type': 'boolean'}, 'stop_reason': {'enum': ['stop', 'step_cap', 'invalid_answer', None]},
            'max_steps': {'type': 'integer'}, 'busy': {'type': 'boolean'}, 'idle_s': {'type': 'number'},
            'age_s': {'type': 'number'}, 'last': {'type': ['object', 'null']},
            'latency_ms': {'type': 'number'}}},
        'Answer': {'type': 'object', 'required': ['action', 'amount', 'unit', 'primitives', 'text', 'step',
                                                  'latency_ms'], 'properties': {
            'action': {'enum': ['stop', 'forward', 'left', 'right']},
            'amount': {'type': 'integer', 'description': 'cm (forward) or degrees (turns); 0 for stop'},
            'unit': {'enum': ['cm', 'degrees', None]},
            'primitives': {'type': 'array', 'items': {'enum': ['stop', 'forward', 'left', 'right']},
                           'description': 'what to execute, in order'},
            'text': {'type': 'string', 'description': "the model's answer sentence"},
            'step': {'type': 'integer'}, 'pending': {'type': 'integer'}, 'done': {'type': 'boolean'},
            'stop_reason': {'enum': ['stop', 'step_cap', 'invalid_answer', None]}, 'invalid': {'type': 'boolean'},
            'latency_ms': {'type': 'number', 'description': 'server time from request to answer'},
            'session_id': {'type': 'string'}}},
        'FrameAck': {'type': 'object', 'properties': {
            'primitive': {'enum': ['stop', 'forward', 'left', 'right'],
                          'description': 'the next primitive (stop where the step cap falls)'},
            'step': {'type': 'integer'}, 'pending': {'type': 'integer'}, 'done': {'type': 'boolean'},
            'stop_reason': {'enum': ['stop', 'step_cap', 'invalid_answer', None]},
            'latency_ms': {'type': 'number'}, 'session_id': {'type': 'string'}}},
        'Deleted': {'type': 'object', 'properties': {'session_id': {'type': 'string'}, 'deleted': {'type': 'boolean'},
                                                     'step': {'type': 'integer'}}},
        'Health': {'type': 'object', 'properties': {'status': {'type': 'string'}, 'sessions': {'type': 'integer'},
                                                    'free_slots': {'type': 'integer'},
                                                    'max_batch': {'type': 'integer'},
                                                    'image_size': {'type': 'integer'},
                                                    'device': {'type': 'string'}}},
    }},
}


class Handler(BaseHTTPRequestHandler):
  """Routes of `OPENAPI` onto the server's `SessionManager` (`self.server.manager`)."""
  protocol_version = 'HTTP/1.1'
  server_version = 'navid-jax-serve/1.0'
  timeout = 60          # seconds a silent connection is kept
  disable_nagle_algorithm = True   # replies are small writes: no 40 ms delayed-ACK stalls

  def log_message(self, fmt, *args):
    if getattr(self.server, 'verbose', False):
      sys.stderr.write(f'{self.address_string()} {fmt % args}\n')

  def _send(self, status: int, body: dict, headers: dict | None = None) -> None:
    data = json.dumps(body).encode()
    self.send_response(status)
    self.send_header('Content-Type', 'application/json')
    self.send_header('Content-Length', str(len(data)))
    for k, v in (headers or {}).items():
      self.send_header(k, v)
    self.end_headers()
    self.wfile.write(data)

  def _body(self) -> bytes:
    self._read = True
    if self.headers.get('Transfer-Encoding'):
      self.close_connection = True
      raise ServeError(411, 'chunked bodies are not accepted; send a Content-Length header')
    raw = self.headers.get('Content-Length')
    if raw is None:
      raise ServeError(411, 'missing Content-Length header; send the body with its length')
    try:
      n = int(raw)
      if n < 0:
        raise ValueError
    except ValueError:
      self.close_connection = True
      raise ServeError(400, f'Content-Length {raw[:32]!r} is not a non-negative integer') from None
    limit = self.server.manager.cfg.max_body_bytes
    if n > limit:
      self.close_connection = True
      if n <= _DRAIN_LIMIT:
        while n > 0:
          chunk = self.rfile.read(min(n, 2**20))
          if not chunk:
            break
          n -= len(chunk)
      raise ServeError(413, f'body of {int(raw)} bytes is over the limit of {limit} bytes')
    data = self.rfile.read(n)
    if len(data) != n:
      self.close_connection = True
      raise ServeError(400, f'body ended after {len(data)} of {n} bytes')
    return data

  def _json_body(self) -> dict:
    data = self._body()
    try:
      obj = json.loads(data.decode('utf-8'))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
      raise ServeError(400, f'malformed JSON body: {e}') from None
    if not isinstance(obj, dict):
      raise ServeError(400, f'JSON body must be an object, got {type(obj).__name__}')
    return obj

  def _dispatch(self, method: str) -> None:
    t0 = time.perf_counter()
    mgr = self.server.manager
    path = self.path.split('?', 1)[0]
    self._read = False
    try:
      if method in ('GET', 'DELETE') and self.headers.get('Content-Length', '0') != '0':
        self._body()   # read and ignored, so the next request on this connection parses
      if path in _FIXED:
        allowed = _FIXED[path]
        if method != allowed:
          raise ServeError(405, f'{method} {path} not allowed; use {allowed}')
        if path == '/health':
          return self._send(200, mgr.health())
        if path == '/openapi.json':
          return self._send(200, OPENAPI)
        body = self._json_body()
        extra = sorted(set(body) - {'instruction', 'config'})
        if extra:
          raise ServeError(422, f"unknown field(s) {extra}; expected 'instruction' and optional 'config'")
        if 'instruction' not in body:
          raise ServeError(422, "missing field 'instruction'")
        return self._send(201, mgr.create(body['instruction'], body.get('config')))
      m = _SESSION.match(path)
      if not m:
        raise ServeError(404, f'no route {method} {path[:80]!r}; see GET /openapi.json')
      sid, action = m.group(1), m.group(2)
      if action is None:
        if method == 'GET':
          return self._send(200, mgr.info(sid))
        if method == 'DELETE':
          return self._send(200, mgr.delete(sid))
        raise ServeError(405, f'{method} /sessions/{{id}} not allowed; use GET or DELETE')
      if method != 'POST':
        raise ServeError(405, f'{method} /sessions/{{id}}{action} not allowed; use POST')
      data = self._body()
      mgr.info(sid)  # 404 before the image is decoded
      frame = serving.decode_frame(data, mgr.size, mgr.cfg.max_image_pixels)
      fn = mgr.step if action == '/step' else mgr.frames
      return self._send(200, fn(sid, frame, t0))
    except ServeError as e:
      headers = {'Retry-After': '5'} if e.status == 503 else {'Allow': _allow(path)} if e.status == 405 else {}
      if e.status in (411, 413) or self._unread():
        headers['Connection'] = 'close'
      return self._send(e.status, {'error': e.message, 'status': e.status}, headers)
    except Exception as e:  # noqa: BLE001  the server keeps serving
      return self._send(500, {'error': f'internal error: {type(e).__name__}: {str(e)[:300]}', 'status': 500},
                        {'Connection': 'close'} if self._unread() else None)

  def _unread(self) -> bool:
    """A body was sent but not read: the connection cannot carry another request."""
    return not self._read and self.headers.get('Content-Length', '0') != '0'

  def do_GET(self):
    self._dispatch('GET')

  def do_POST(self):
    self._dispatch('POST')

  def do_DELETE(self):
    self._dispatch('DELETE')

  def do_PUT(self):
    self._dispatch('PUT')


def _allow(path: str) -> str:
  return _FIXED.get(path, 'POST' if path.endswith(('/step', '/frames')) else 'GET, DELETE')


class Server(ThreadingHTTPServer):
  daemon_threads = True
  allow_reuse_address = True
  request_queue_size = 128   # listen backlog: many robots connecting at once (socketserver's is 5)

  def __init__(self, addr, manager: serving.SessionManager, verbose: bool = False):
    super().__init__(addr, Handler)
    self.manager, self.verbose = manager, verbose

  @property
  def url(self) -> str:
    host, port = self.server_address[:2]
    return f'http://{host}:{port}'


def make_server(manager: serving.SessionManager, host: str = '127.0.0.1', port: int = 8000,
                verbose: bool = False) -> Server:
  """The HTTP server on (host, port) (port 0: any free one; see `.url`), not yet serving."""
  return Server((host, port), manager, verbose)


def main(argv: list[str] | None = None) -> int:
  from experiments import enable_compile_cache, run_dirs  # the evaluator's loader: one loading path
  ap = argparse.ArgumentParser(prog='python -m experiments.serve', description=__doc__.split('\n')[0])
  ap.add_argument('--run-dir', required=True, help='training run directory (python -m experiments.train)')
  ap.add_argument('--checkpoint', default='best', help="'best', 'latest' or a step number")
  ap.add_argument('--preset', default=None, help='sim preset of the run (sets the step cap; default: by image size)')
  ap.add_argument('--max-steps', type=int, default=None, help='primitive step cap per episode (default: the preset\'s)')
  ap.add_argument('--decode', default='candidates', choices=['candidates', 'greedy'])
  ap.add_argument('--host', default='127.0.0.1', help='bind address (default loopback only)')
  ap.add_argument('--port', type=int, default=8000)
  ap.add_argument('--max-batch', type=int, default=8, help='device slots = concurrent sessions')
  ap.add_argument('--idle-timeout', type=float, default=300.0, help='seconds before an idle session is evicted')
  ap.add_argument('--max-body-mb', type=float, default=8.0, help='request body limit')
  ap.add_argument('--batch-wait-ms', type=float, default=5.0,
                  help='a tick waits up to this long (plus a quarter of the last tick\'s time) for '
                       'every live session\'s frame')
  ap.add_argument('--no-warmup', action='store_true', help='compile on the first requests instead of at start')
  ap.add_argument('--verbose', action='store_true', help='log every request to stderr')
  args = ap.parse_args(argv)
  enable_compile_cache()
  try:
    policy, scfg = run_dirs.load_agent(args.run_dir, args.checkpoint, args.preset, args.max_steps, args.decode)
    cfg = serving.ServeConfig(max_batch=args.max_batch, idle_timeout_s=args.idle_timeout,
                              max_body_bytes=int(args.max_body_mb * 2**20), batch_wait_ms=args.batch_wait_ms)
  except (FileNotFoundError, ValueError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  mgr = serving.SessionManager(policy.agent, policy.params, cfg, meta=dict(policy=policy.name, **policy.source))
  if not args.no_warmup:
    print(f'compiling tick sizes {list(cfg.tick_sizes)} ...', flush=True)
    print(f'compiled in {mgr.warmup():.1f} s', flush=True)
  try:
    srv = make_server(mgr, args.host, args.port, args.verbose)
  except OSError as e:
    print(f'error: cannot listen on {args.host}:{args.port}: {e}', file=sys.stderr)
    mgr.close()
    return 2
  h = mgr.health()
  print(f'serving {policy.name} from {policy.source["run_dir"]} on {srv.url} ({h["device"]}, '
        f'{cfg.max_batch} slots, image {h["image_size"]} px, step cap {h["max_steps"]}); '
        f'schema at {srv.url}/openapi.json', flush=True)
  try:
    srv.serve_forever()
  except KeyboardInterrupt:
    pass
  finally:
    srv.server_close()
    mgr.close()
  return 0


if __name__ == '__main__':
  sys.exit(main())
