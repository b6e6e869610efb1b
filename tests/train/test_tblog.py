"""The hand-written TensorBoard event writer, checked by independent readers: the protobuf
library (the Event schema of tensorflow/core/util/event.proto, built here as a
descriptor), google-crc32c for the record checksums, and tensorboard's own loader where
it is installed."""
import os
import struct

import numpy as np
import pytest

from navid_jax import tblog


def _event_class():
  """tensorflow.Event / Summary / Summary.Value (the fields scalars use), from a descriptor."""
  from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
  F = descriptor_pb2.FieldDescriptorProto
  fd = descriptor_pb2.FileDescriptorProto(name='navid_test_event.proto', package='tensorflow', syntax='proto3')
  summary = fd.message_type.add(name='Summary')
  value = summary.nested_type.add(name='Value')
  value.field.add(name='tag', number=1, type=F.TYPE_STRING, label=F.LABEL_OPTIONAL)
  value.field.add(name='simple_value', number=2, type=F.TYPE_FLOAT, label=F.LABEL_OPTIONAL, oneof_index=0)
  value.oneof_decl.add(name='value')
  summary.field.add(name='value', number=1, type=F.TYPE_MESSAGE, label=F.LABEL_REPEATED,
                    type_name='.tensorflow.Summary.Value')
  event = fd.message_type.add(name='Event')
  event.field.add(name='wall_time', number=1, type=F.TYPE_DOUBLE, label=F.LABEL_OPTIONAL)
  event.field.add(name='step', number=2, type=F.TYPE_INT64, label=F.LABEL_OPTIONAL)
  event.field.add(name='file_version', number=3, type=F.TYPE_STRING, label=F.LABEL_OPTIONAL, oneof_index=0)
  event.field.add(name='summary', number=5, type=F.TYPE_MESSAGE, label=F.LABEL_OPTIONAL, oneof_index=0,
                  type_name='.tensorflow.Summary')
  event.oneof_decl.add(name='what')
  pool = descriptor_pool.DescriptorPool()
  pool.Add(fd)
  return message_factory.GetMessageClass(pool.FindMessageTypeByName('tensorflow.Event'))


def _independent_records(path):
  """Records of a TFRecord file, CRCs checked with google-crc32c (not tblog's CRC)."""
  crc = pytest.importorskip('google_crc32c')
  masked = lambda b: ((((v := crc.value(b)) >> 15) | (v << 17)) + 0xA282EAD8) & 0xFFFFFFFF
  blob, i, out = open(path, 'rb').read(), 0, []
  while i < len(blob):
    head = blob[i:i + 8]
    (n,) = struct.unpack('<Q', head)
    assert struct.unpack('<I', blob[i + 8:i + 12])[0] == masked(head)
    data = blob[i + 12:i + 12 + n]
    assert struct.unpack('<I', blob[i + 12 + n:i + 16 + n])[0] == masked(data)
    out.append(data)
    i += 16 + n
  assert i == len(blob)
  return out


SCALARS = [(1, {'train/loss': 6.25, 'train/lr': 1e-3}), (10, {'train/loss': 2.5, 'eval/sr': 0.5}),
           (2 ** 40, {'train/loss': -1.5, 'nan': float('nan')})]


@pytest.fixture
def written(tmp_path):
  with tblog.EventWriter(str(tmp_path)) as w:
    for step, vals in SCALARS:
      w.scalars(step, vals, wall_time=1000.0 + step)
  return tmp_path, w.path


def test_crc32c_known_value():
  assert tblog.crc32c(b'123456789') == 0xE3069283   # the CRC-32C check value
  assert tblog.crc32c(b'') == 0


def test_events_parse_with_protobuf_and_google_crc32c(written):
  d, path = written
  assert os.path.basename(path).startswith('events.out.tfevents.')
  Event = _event_class()
  events = [Event.FromString(r) for r in _independent_records(path)]
  assert events[0].file_version == 'brain.Event:2'
  got = [(e.step, e.wall_time, {v.tag: v.simple_value for v in e.summary.value}) for e in events[1:]]
  assert [g[0] for g in got] == [s for s, _ in SCALARS]
  assert got[0][1] == 1001.0
  for (_, _, vals), (_, want) in zip(got, SCALARS):
    want = {k: v for k, v in want.items() if np.isfinite(v)}   # NaN dropped by the writer
    assert set(vals) == set(want)
    for k in want:
      assert vals[k] == pytest.approx(want[k], rel=1e-6)


def test_read_scalars_and_torn_tail(written):
  d, path = written
  sc = tblog.read_scalars(str(d))
  assert [s for s, _ in sc['train/loss']] == [1, 10, 2 ** 40]
  assert sc['eval/sr'] == [(10, 0.5)]
  with open(path, 'ab') as f:   # a killed writer: half a record at the end
    f.write(tblog.record(tblog.encode_event(0.0, 99, {'x': 1.0}))[:20])
  assert tblog.read_scalars(str(d))['train/loss'][-1][0] == 2 ** 40
  blob = bytearray(open(path, 'rb').read())
  blob[40] ^= 0xFF   # corrupt the first scalar event
  open(path, 'wb').write(bytes(blob))
  with pytest.raises(ValueError, match='CRC'):
    tblog.read_scalars(str(d))


def test_bad_scalar_raises(tmp_path):
  with tblog.EventWriter(str(tmp_path)) as w, pytest.raises(TypeError, match='loss'):
    w.scalars(0, {'loss': 'high'})


def test_tensorboard_reads_it(written):
  loader = pytest.importorskip('tensorboard.backend.event_processing.event_accumulator')
  d, _ = written
  acc = loader.EventAccumulator(str(d))
  acc.Reload()
  assert [e.step for e in acc.Scalars('train/loss')] == [1, 10, 2 ** 40]
  assert acc.Scalars('eval/sr')[0].value == pytest.approx(0.5)
