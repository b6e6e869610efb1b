"""Smoke tests of the training benchmark (`python -m experiments.bench train`) on CPU, tiny
preset. The fast tests stub the jitted train step (no XLA compile of the model): batch
building, the FLOP model, the table/JSON/summary and error recording. The `slow` test runs
the real train step end to end."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navid_jax import bench_train, bench_train_data, model, sequence, train_state
from navid_jax.config import get_config

SMALL = ['--presets', 'tiny', '--batch', '1', '--iters', '1', '--warmup', '0', '--traj-len', '8',
         '--queries', '3', '--instr-len', '8', '--peak-n', '32']


@pytest.fixture
def stub_step(monkeypatch):
  """No compile: state = abstract params, step = identity with a zero loss. Records the
  shapes of the batches it sees."""
  seen = []

  def init(key, cfg, tcfg):
    return train_state.TrainState(jnp.zeros((), jnp.int32), model.abstract_params(cfg), None, None)

  def jit_step(cfg, tcfg):
    def step(state, batch):
      seen.append((batch.meta.ids.shape, batch.frames.shape))
      return state, {'loss': jnp.zeros(())}
    return step

  monkeypatch.setattr(train_state, 'init_train_state', init)
  monkeypatch.setattr(train_state, 'jit_train_step', jit_step)
  return seen


def test_query_steps_and_bad_values():
  st = bench_train_data.query_steps(64, 25)
  assert len(st) == 25 and st[0] == 0 and st[-1] == 63 and st == sorted(set(st))
  with pytest.raises(ValueError, match='queries must be in .*got 9'):
    bench_train_data.query_steps(8, 9)
  with pytest.raises(SystemExit):
    bench_train.parse_args(['--presets', 'nope'])
  with pytest.raises(SystemExit):
    bench_train.parse_args(['--batch', '0'])
  assert bench_train.parse_args(['--train-set', 'flat_optimizer=true']).train_set == ['flat_optimizer=true']
  with pytest.raises(SystemExit):
    bench_train.parse_args(['--train-set', 'flat_optimiser=true'])


def test_batches():
  cfg = get_config('tiny')
  tok = bench_train_data.synthetic_tokenizer(cfg.llm.vocab_size)
  tp = sequence.Template.build(tok, cfg)
  trajs = bench_train_data.synthetic_trajectories(tok, cfg, 2, 8, 3, 8)
  key = jax.random.key(0)
  b, st = bench_train_data.packed_batch(tp, cfg, trajs, key, 64)
  assert st['seq_len'] % 64 == 0 and b.meta.ids.shape == (2, st['seq_len'])
  assert b.frames.shape[:2] == (2, 8) and b.frames.dtype == jnp.uint8 and st['samples_per_step'] == 6
  # loss weights: each branch's answer-predicting tokens sum to 1
  assert np.isclose(float(jnp.sum(b.meta.loss_w * (b.meta.target >= 0))), 6.0)
  d = bench_train.mask_density(b.meta, cfg.history_capacity)
  assert 0 < d < 0.5  # branches do not see each other: most of the dense mask is empty
  most = int(np.max(np.sum(np.asarray(b.meta.target) >= 0, -1)))
  bench_train_data.packed_batch(tp, dataclasses.replace(cfg, loss_targets=most), trajs, key, 64)
  with pytest.raises(ValueError, match=f'loss_targets={most - 1}: a packed row has {most} target'):
    bench_train_data.packed_batch(tp, dataclasses.replace(cfg, loss_targets=most - 1), trajs, key, 64)
  samples = [(trajs[0], 0), (trajs[1], 2)]
  b2, st2 = bench_train_data.per_sample_batch(tp, cfg, samples, key, 64)
  assert b2.frames.shape[:2] == (2, 8) and st2['t_max'] == 7 and st2['samples_per_step'] == 2
  assert np.isclose(float(jnp.sum(b2.meta.loss_w * (b2.meta.target >= 0))), 2.0)


def test_step_flops_formula():
  cfg = get_config('tiny')
  counts = bench_train.flop_counts(model.abstract_params(cfg))
  assert counts['llm'] < model.num_params(model.abstract_params(cfg)['llm'])  # embeddings left out
  f1 = bench_train.step_flops(cfg, counts, 1, 100, 0)
  assert f1['vision'] == 0 and f1['llm'] == 6 * counts['llm'] * 100
  assert f1['attn'] == 12 * cfg.llm.depth * 100 ** 2 * cfg.llm.width
  f2 = bench_train.step_flops(cfg, counts, 2, 100, 3, mask_density=0.5)
  assert f2['llm'] == 2 * f1['llm'] and f2['vision'] > 0
  assert np.isclose(f2['useful'], f2['total'] - 0.5 * f2['attn']) and f2['computed'] == f2['total']
  f3 = bench_train.step_flops(cfg, counts, 2, 100, 3, mask_density=0.5, computed_density=0.75)
  assert np.isclose(f3['computed'], f3['total'] - 0.25 * f3['attn'])
  assert counts['lm_head'] == cfg.llm.width * cfg.llm.vocab_size
  f4 = bench_train.step_flops(dataclasses.replace(cfg, loss_targets=30), counts, 2, 100, 3)
  assert f4['llm'] == f2['llm'] - 6 * counts['lm_head'] * 2 * 70 and f4['attn'] == f2['attn']


def test_attention_plan():
  """The row says how the forward computes attention: dense (every pair), or blocked with
  its block and K and the share of the [T, T] pairs computed, which covers the allowed ones."""
  cfg = get_config('tiny')
  tok = bench_train_data.synthetic_tokenizer(cfg.llm.vocab_size)
  tp = sequence.Template.build(tok, cfg)
  trajs = bench_train_data.synthetic_trajectories(tok, cfg, 1, 24, 6, 8)
  b, st = bench_train_data.packed_batch(tp, cfg, trajs, jax.random.key(0), 64)
  dense = bench_train.variant_config(cfg, 'dense')
  assert bench_train.attention_plan(dense, b.meta, st['frames']) == dict(attention='dense', computed_density=1.0)
  p = bench_train.attention_plan(bench_train.variant_config(cfg, 'blocked:16'), b.meta, st['frames'])
  assert p['attention'] == 'blocked' and p['attn_block'] == 16
  assert p['attn_key_blocks'] == model.packed_key_blocks(cfg, 16, st['frames'])
  assert bench_train.mask_density(b.meta, cfg.history_capacity) < p['computed_density'] < 1


def test_main_writes_table_and_json(stub_step, tmp_path, capsys):
  out = tmp_path / 'bt.json'
  res = bench_train.main(SMALL + ['--buckets', '2', '--out', str(out)])
  saved = json.loads(out.read_text())
  assert saved['device'] == jax.devices()[0].device_kind
  rows = saved['rows']
  assert not [r for r in rows if 'error' in r]
  modes = [(r['mode'], r['bucket']) for r in rows]
  assert modes[0] == ('packed', 'all') and modes[-1] == ('per_sample', 'all (pass)')
  assert sum(m == 'per_sample' for m, _ in modes) == 3  # 2 buckets + the pass
  assert all(r['samples_per_s'] > 0 and r['mfu_pct'] > 0 for r in rows)
  assert rows[0]['samples_per_step'] == 3 and rows[1]['samples_per_step'] == 3  # batch * queries
  assert rows[0]['host_pack_ms'] > 0 and 'host_pack_ms' not in rows[1]  # the packed row's host share
  s = saved['summary']['tiny']
  assert s['speedup'] == pytest.approx(res['summary']['tiny']['speedup']) and s['flop_ratio'] > 0
  assert saved['matmul_peak']['flops_per_s'] > 0 and saved['matmul_peak_end']['flops_per_s'] > 0
  assert len(stub_step) == 3 and stub_step[0][1][1] == 8  # packed carries every frame
  text = capsys.readouterr().out
  # each row is also printed (flushed) as soon as it is measured, before the table
  assert sum(line.startswith('row: ') for line in text.splitlines()) == len(rows)
  assert text.index('row: ') < text.index('mfu_useful_pct')
  assert jax.devices()[0].device_kind in text and 'mfu_pct' in text


def test_packed_alone(stub_step, tmp_path):
  """--no-per-sample: the packed row (its MFU) only; no per-sample batch is built."""
  res = bench_train.main(SMALL + ['--no-per-sample', '--out', str(tmp_path / 'bt.json')])
  assert [(r['mode'], r['bucket']) for r in res['rows']] == [('packed', 'all')]
  assert stub_step and all(ids[0] == 1 for ids, _ in stub_step)  # only --batch 1 packed rows
  assert res['summary']['tiny']['speedup'] is None


def test_packed_profiled(stub_step, tmp_path):
  """--profile: the packed row carries a kernel table made from --iters more steps."""
  res = bench_train.main(SMALL + ['--no-per-sample', '--profile', '--out', str(tmp_path / 'bt.json')])
  (row,) = res['rows']
  k = row['kernels']
  assert k['iters'] == row['iters'] and k['busy_us_per_iter'] >= 0 and isinstance(k['kernels'], list)
  assert len(stub_step) == 2  # --warmup 0, --iters 1: one timed step, then one profiled


def test_attention_variants_one_process(stub_step, tmp_path):
  """--attention: one packed row per variant (its config's packed_attention and
  packed_block), the per-sample pass once, and each variant's speedup against it."""
  res = bench_train.main(SMALL + ['--buckets', '1', '--attention', 'dense,blocked:16', '--out', str(tmp_path / 'b.json')])
  rows = res['rows']
  assert [(r['mode'], r['variant']) for r in rows] == [('packed', 'dense'), ('per_sample', 'dense'),
                                                       ('per_sample', 'dense'), ('packed', 'blocked:16')]
  assert rows[0]['attention'] == 'dense' and rows[-1]['attn_block'] == 16
  assert rows[-1]['attention'] in ('blocked', 'dense')  # too short a pack to skip blocks: dense
  assert set(res['summary']) == {'tiny [dense]', 'tiny [blocked:16]'}
  assert all(s['speedup'] > 0 for s in res['summary'].values())
  for bad in ('sparse', 'dense:64', 'blocked:12'):
    with pytest.raises(SystemExit):
      bench_train.parse_args(['--attention', bad])
  cfg = get_config('tiny')
  assert bench_train.variant_config(cfg, '') is cfg
  v = bench_train.variant_config(cfg, 'blocked:64')
  assert (v.packed_attention, v.packed_block) == ('blocked', 64)
  assert bench_train.variant_config(v, 'dense').packed_block == 64


def test_each_variant_traces_its_own_program():
  """The attention switches are static config: one jitted function of (params, batch, cfg)
  with cfg static traces dense, blocked and dense again as distinct programs (the blocked
  one holds a cond per LLM layer, the dense one none), and the second dense is a cache hit."""
  cfg = get_config('tiny')
  tok = bench_train_data.synthetic_tokenizer(cfg.llm.vocab_size)
  tp = sequence.Template.build(tok, cfg)
  trajs = bench_train_data.synthetic_trajectories(tok, cfg, 1, 24, 6, 8)
  b, st = bench_train_data.packed_batch(tp, cfg, trajs, jax.random.key(0), 64)
  params = model.abstract_params(cfg)
  traced = []

  def loss(p, bt, c):
    traced.append(c.packed_attention)
    return model.loss_fn(p, c, bt)[0]

  f = jax.jit(loss, static_argnums=2)
  conds = {}
  for var in ('dense', 'blocked:16', 'dense'):
    text = f.lower(params, b, bench_train.variant_config(cfg, var)).as_text()
    conds.setdefault(var, []).append(text.count('stablehlo.case') + text.count('stablehlo.if'))
  assert conds['blocked:16'][0] - conds['dense'][0] == cfg.llm.depth and conds['dense'][0] == conds['dense'][1]
  assert traced == ['dense', 'blocked']


def test_failing_config_recorded(stub_step, monkeypatch, tmp_path):
  def boom(*a, **k):
    raise MemoryError('RESOURCE_EXHAUSTED: fake OOM')

  monkeypatch.setattr(bench_train, 'packed_batch', boom)
  res = bench_train.main(SMALL + ['--buckets', '1', '--out', str(tmp_path / 'bt.json')])
  rows = res['rows']
  assert rows[0]['mode'] == 'packed' and 'fake OOM' in rows[0]['error']
  assert [r['bucket'] for r in rows[1:]] == ['0: t 0..7', 'all (pass)']
  assert res['summary']['tiny']['speedup'] is None



def test_per_sample_oom_halves_rows(stub_step, monkeypatch, tmp_path):
  """A per-sample bucket out of device memory: the whole pass runs again at half the rows
  (the GPU run of 100 rows needed 51 GiB for `base`), down to the size that fits; the
  pass figure and the speedup come from that size. --no-oom-halving records the error."""
  real = bench_train.time_steps

  def fits(step, state, batch, iters, warmup):
    rows = batch.meta.ids.shape[0]
    if rows > 1:  # the per-sample batches (packed: --batch 1, one row)
      raise RuntimeError(f'RESOURCE_EXHAUSTED: Out of memory while trying to allocate ({rows} rows)')
    return real(step, state, batch, iters, warmup)

  monkeypatch.setattr(bench_train, 'time_steps', fits)
  res = bench_train.main(SMALL + ['--buckets', '1', '--sample-batch', '4', '--out', str(tmp_path / 'a.json')])
  rows = res['rows']
  errs = [r for r in rows if 'error' in r]
  assert [r['batch'] for r in errs] == [4, 2]
  assert 'the pass runs again at 2' in errs[0]['error'] and 'the pass runs again at 1' in errs[1]['error']
  ok = [r for r in rows if r['mode'] == 'per_sample' and 'error' not in r]
  assert [(r['batch'], r['bucket']) for r in ok] == [(1, '0: t 0..7'), (1, 'all (pass)')]
  assert res['summary']['tiny']['speedup'] > 0
  res = bench_train.main(SMALL + ['--buckets', '1', '--sample-batch', '4', '--no-oom-halving',
                                  '--out', str(tmp_path / 'b.json')])
  assert [r['batch'] for r in res['rows'] if 'error' in r] == [4]
  assert 'runs again' not in res['rows'][-1]['error'] and res['summary']['tiny']['speedup'] is None

@pytest.mark.slow
def test_real_train_step_end_to_end(tmp_path):
  """The real jitted AdamW step of the packed pass (a minute on a loaded 2-core CPU: one
  compile). The per-sample pass runs the same step function on other shapes; its rows and
  the speed-up arithmetic are covered with the stubbed step above."""
  res = bench_train.main(SMALL + ['--buckets', '1', '--set', 'llm.depth=1', '--set', 'vision.depth=1',
                                  '--no-per-sample', '--out', str(tmp_path / 'bt.json')])
  rows = res['rows']
  assert not [r.get('error') for r in rows if 'error' in r]
  packed = [r for r in rows if r['mode'] == 'packed' and 'loss' in r]
  assert packed and all(np.isfinite(r['loss']) and r['samples_per_s'] > 0 for r in packed)
  assert all(r['peak_mem_gib'] is None for r in packed)   # the CPU keeps no allocator peak
  assert res['summary']['tiny']['speedup'] is None   # no per-sample pass to compare with


def test_device_peak_memory_in_gib():
  class Dev:
    def __init__(self, stats):
      self.stats = stats

    def memory_stats(self):
      if isinstance(self.stats, Exception):
        raise self.stats
      return self.stats
  assert bench_train.device_peak_gib(Dev({'peak_bytes_in_use': 3 * 2 ** 30, 'bytes_in_use': 1})) == 3.0
  assert bench_train.device_peak_gib(Dev(None)) is None
  assert bench_train.device_peak_gib(Dev({'bytes_in_use': 5})) is None
  assert bench_train.device_peak_gib(Dev(NotImplementedError('no stats'))) is None
  if jax.devices()[0].platform == 'cpu':
    assert bench_train.device_peak_gib(jax.devices()[0]) is None


def test_base_mfu_goal_counts_computed_pairs():
  """A block-sparse kernel skips tiles that the dense-mask count still credits: the base MFU
  goal is judged on the computed pairs, and the matmul peak of the end is recorded too."""
  pk = dict(preset='base', mode='packed', bucket='all', samples_per_s=10.0, mfu_pct=57.0, mfu_useful_pct=33.0,
            mfu_computed_pct=38.0, attention='pallas', gflop_per_sample=1.0)
  assert bench_train.summarize([pk])['base']['goal_mfu_40'] is False
  assert bench_train.summarize([dict(pk, mfu_computed_pct=41.0)])['base']['goal_mfu_40'] is True
  r = bench_train.matmul_rate(16, jnp.float32, iters=2, warmup=1)
  assert r['flops_per_s'] > 0 and r['n'] == 16
