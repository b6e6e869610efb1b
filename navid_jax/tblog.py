"""TensorBoard scalar event files, written by hand (no TensorFlow / tensorboard dependency).

An event file `events.out.tfevents.<time>.<host>.<pid>` is a TFRecord stream: each record is
  uint64 length | uint32 masked_crc32c(length) | data | uint32 masked_crc32c(data)
(little endian; masked(c) = ((c >> 15) | (c << 17)) + 0xa282ead8 mod 2^32), and each data
is a serialised `tensorflow.Event` protobuf. Only the fields a scalar needs are written:

  Event   { double wall_time = 1; int64 step = 2; string file_version = 3; Summary summary = 5; }
  Summary { repeated Value value = 1; }
  Value   { string tag = 1; float simple_value = 2; }

The first record is the `file_version: "brain.Event:2"` event, as TensorFlow writes it.
Each `scalars` call appends one Event (all tags of a step) with a single write and flushes,
so a killed run leaves at most a torn last record, which TensorBoard's reader skips. A run
started again on the same directory opens a new file beside the old ones (TensorBoard reads
every event file of a directory). `read_scalars` parses the files back (checking CRCs).
"""
from __future__ import annotations

import glob
import math
import os
import socket
import struct
import time
from typing import Iterator, Mapping

_CRC_TABLE: list[int] = []
for _n in range(256):
  _c = _n
  for _ in range(8):
    _c = (_c >> 1) ^ 0x82F63B78 if _c & 1 else _c >> 1  # Castagnoli, reflected
  _CRC_TABLE.append(_c)


def crc32c(data: bytes) -> int:
  """CRC-32C (Castagnoli) of `data`, as an unsigned 32-bit int."""
  c = 0xFFFFFFFF
  for byte in data:
    c = _CRC_TABLE[(c ^ byte) & 0xFF] ^ (c >> 8)
  return c ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
  c = crc32c(data)
  return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def record(data: bytes) -> bytes:
  """One TFRecord framing `data`."""
  n = struct.pack('<Q', len(data))
  return n + struct.pack('<I', masked_crc32c(n)) + data + struct.pack('<I', masked_crc32c(data))


# ---- protobuf wire format (the few field types an Event needs) ---------------------------

def _varint(v: int) -> bytes:
  v &= (1 << 64) - 1  # int64: two's complement, as protobuf encodes negatives
  out = bytearray()
  while True:
    b = v & 0x7F
    v >>= 7
    if v:
      out.append(b | 0x80)
    else:
      out.append(b)
      return bytes(out)


def _len_field(num: int, payload: bytes) -> bytes:
  return _varint(num << 3 | 2) + _varint(len(payload)) + payload


def encode_event(wall_time: float, step: int, scalars: Mapping[str, float] | None = None,
                 file_version: str | None = None) -> bytes:
  """Serialised Event with a Summary of simple_value scalars (tag -> value)."""
  out = bytearray(_varint(1 << 3 | 1) + struct.pack('<d', float(wall_time)))
  out += _varint(2 << 3 | 0) + _varint(int(step))
  if file_version is not None:
    out += _len_field(3, file_version.encode())
  if scalars:
    summary = b''.join(
        _len_field(1, _len_field(1, str(tag).encode()) + _varint(2 << 3 | 5) + struct.pack('<f', float(v)))
        for tag, v in scalars.items())
    out += _len_field(5, summary)
  return bytes(out)


class EventWriter:
  """Appends scalar events to a new event file in `log_dir` (created if missing)."""

  def __init__(self, log_dir: str, filename_suffix: str = ''):
    os.makedirs(log_dir, exist_ok=True)
    name = f'events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}{filename_suffix}'
    self.path = os.path.join(log_dir, name)
    if os.path.exists(self.path):
      raise FileExistsError(f'event file {self.path!r} exists; expected a new file per writer')
    self._f = open(self.path, 'ab')
    self._write(encode_event(time.time(), 0, file_version='brain.Event:2'))

  def _write(self, event: bytes) -> None:
    self._f.write(record(event))
    self._f.flush()

  def scalars(self, step: int, values: Mapping[str, float], wall_time: float | None = None) -> None:
    """One event at `step` with every finite value of `values` (tag -> number); non-finite
    values are dropped (TensorBoard cannot plot them) and non-numbers raise."""
    keep = {}
    for tag, v in values.items():
      if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f'scalar {tag!r} must be a number, got {type(v).__name__} {v!r:.60}')
      if math.isfinite(v):
        keep[tag] = v
    if keep:
      self._write(encode_event(time.time() if wall_time is None else wall_time, step, keep))

  def close(self) -> None:
    if not self._f.closed:
      self._f.close()

  def __enter__(self) -> 'EventWriter':
    return self

  def __exit__(self, *exc) -> None:
    self.close()


# ---- reading back ------------------------------------------------------------------------

def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
  v, shift = 0, 0
  while True:
    b = buf[i]
    i += 1
    v |= (b & 0x7F) << shift
    shift += 7
    if not b & 0x80:
      return v, i


def _fields(buf: bytes) -> Iterator[tuple[int, int, object]]:
  """(field number, wire type, value) of a message: ints, bytes, or raw fixed bytes."""
  i = 0
  while i < len(buf):
    key, i = _read_varint(buf, i)
    num, wt = key >> 3, key & 7
    if wt == 0:
      v, i = _read_varint(buf, i)
    elif wt == 1:
      v, i = buf[i:i + 8], i + 8
    elif wt == 5:
      v, i = buf[i:i + 4], i + 4
    elif wt == 2:
      n, i = _read_varint(buf, i)
      v, i = buf[i:i + n], i + n
    else:
      raise ValueError(f'protobuf wire type {wt} not used by scalar events')
    yield num, wt, v


def read_records(path: str) -> Iterator[bytes]:
  """The data of each complete record of a TFRecord file; a CRC mismatch raises, a torn
  last record (a killed writer) ends the stream."""
  with open(path, 'rb') as f:
    blob = f.read()
  i = 0
  while i + 12 <= len(blob):
    head = blob[i:i + 8]
    (n,) = struct.unpack('<Q', head)
    if struct.unpack('<I', blob[i + 8:i + 12])[0] != masked_crc32c(head):
      raise ValueError(f'{path}: bad length CRC at byte {i}')
    if i + 16 + n > len(blob):
      return
    data = blob[i + 12:i + 12 + n]
    if struct.unpack('<I', blob[i + 12 + n:i + 16 + n])[0] != masked_crc32c(data):
      raise ValueError(f'{path}: bad data CRC at byte {i}')
    yield data
    i += 16 + n


def read_scalars(log_dir: str) -> dict[str, list[tuple[int, float]]]:
  """tag -> [(step, value)] over every event file of `log_dir`, in file then write order."""
  out: dict[str, list[tuple[int, float]]] = {}
  for path in sorted(glob.glob(os.path.join(log_dir, 'events.out.tfevents.*'))):
    for data in read_records(path):
      step, values = 0, []
      for num, _, v in _fields(data):
        if num == 2:
          step = v - (1 << 64) if v >= 1 << 63 else v
        elif num == 5:
          for vn, _, val in _fields(v):
            if vn != 1:
              continue
            tag, x = None, None
            for fn, _, fv in _fields(val):
              if fn == 1:
                tag = fv.decode()
              elif fn == 2:
                x = struct.unpack('<f', fv)[0]
            if tag is not None and x is not None:
              values.append((tag, x))
      for tag, x in values:
        out.setdefault(tag, []).append((step, x))
  return out
