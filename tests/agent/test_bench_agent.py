"""Smoke test of the agent benchmark (`python -m experiments.bench agent`) on CPU, tiny preset:
every mode at every history length gives a timing, the throughput rows give steps/s, the
JSON holds the cache layout and the floor, and a failing configuration is recorded, not raised."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navid_jax import bench_agent, bench_navid, model, sequence
from navid_jax.config import PRESETS

FLAGS = ['--preset', 'tiny', '--throughput-preset', 'tiny', '--iters', '1', '--warmup', '1']


@pytest.fixture(scope='module')
def result(tmp_path_factory):
  """One run: latency at h = 3 (all three modes), throughput at B = 1 (shares the latency
  section's compiled step), 2-step scans."""
  out = tmp_path_factory.mktemp('bench') / 'bench_agent.json'
  res = bench_agent.main(FLAGS + ['--hist', '3', '--batches', '1', '--scan-steps', '2', '--parts', '--profile',
                                  '--modes', 'greedy', 'greedy_in_tree', 'candidates', 'candidates_all', 'baseline',
                                  '--out', str(out)])
  (bench,) = bench_agent._BENCHES.values()  # the run's model and compiled steps
  return res, json.loads(out.read_text()), bench


def test_every_configuration_timed(result):
  res, saved, _ = result
  rows = saved['rows']
  assert not [r for r in rows if 'error' in r], [r['error'] for r in rows if 'error' in r]
  lat = {(r['mode'], r['hist']) for r in rows if r['section'] == 'latency' and 'hist' in r}
  parts = {r['mode']: r for r in rows if r['mode'].startswith('part_')}
  assert set(parts) == {'part_vision', 'part_encode_frames', 'part_llm_pass'}
  assert parts['part_llm_pass']['llm_tokens'] == saved['floor']['ours']['candidates']['llm_tokens']
  for r in parts.values():  # --profile: each part's kernel table, largest first
    k = r['kernels']
    assert k['busy_us_per_iter'] > 0 and k['kernels'], r['mode']
    us = [x['us_per_iter'] for x in k['kernels']]
    assert us == sorted(us, reverse=True) and 0 < sum(x['share'] for x in k['kernels']) <= 1.0001
  assert lat == {('ours_greedy', 3), ('ours_greedy_in_tree', 3), ('ours_candidates', 3), ('ours_candidates_all', 3),
                 ('baseline_greedy', 3)}
  # Random weights: greedy's answer is free text (the fallback decoded it), and the
  # in-tree row, with the fallback off, has no valid answer.
  valid = {r['mode']: r['answer_valid'] for r in rows if 'answer_valid' in r}
  assert set(valid) == {'ours_greedy', 'ours_greedy_in_tree'} and valid['ours_greedy_in_tree'] == 0
  assert all(r['one_pass'] == 0 for r in rows if 'one_pass' in r)
  thr = {(r['mode'], r['batch']) for r in rows if r['section'] == 'throughput'}
  assert thr == {('scan', 1), ('query', 1)}
  assert all(r['ms_median'] > 0 for r in rows)
  assert all(r['steps_per_s'] > 0 for r in rows if r['section'] == 'throughput')
  scan = next(r for r in rows if r['mode'] == 'scan')
  assert 0 < scan['queries_per_step'] <= 1  # forced 1..3-primitive actions: some steps only append
  assert saved['device'] == res['device'] and saved['device'].startswith(jax.devices()[0].platform)
  assert saved['summary']['ours_candidates_ms_at_3'] == next(
      r['ms_median'] for r in rows if r['mode'] == 'ours_candidates')
  assert saved['summary']['speedup_pruned_candidates_at_3'] > 0


def test_cache_and_floor_recorded(result):
  _, saved, _ = result
  c = saved['cache']
  assert 0 <= c['S'] - (c['P'] + c['R'] * c['Nh'] + c['Ls'] + max(c['Lf'], c['La'])) < 8 and c['R'] == c['C'] + 1
  assert c['Lc'] < c['La'] and c['Ln'] < c['Lf'] < c['A'] * c['Lc']  # trimmed; shared prefix; pruned
  cfg = PRESETS['tiny'].llm
  assert c['bytes_per_slot'] == cfg.depth * 2 * cfg.kv_heads * cfg.head_dim * 4  # fp32 tiny
  f = saved['floor']
  params = model.abstract_params(PRESETS['tiny'])
  assert f['param_bytes'] == bench_navid.param_bytes(params)
  assert f['floor_ms'] == pytest.approx(f['param_bytes'] / 3.0e12 * 1e3)
  assert f['ours']['candidates']['llm_passes'] == 1  # append + suffix + candidates in one pass
  assert f['ours']['greedy']['llm_passes'] == c['La']  # that pass + at most La - 1 decode steps
  assert f['ours']['greedy_in_tree']['llm_passes'] == 1
  assert f['ours']['greedy_in_tree']['llm_tokens'] == f['ours']['candidates_all']['llm_tokens']
  assert f['ours']['candidates_all']['llm_tokens'] - f['ours']['candidates']['llm_tokens'] == c['Lf'] - c['Ln']


def test_summary_figures():
  rows = [dict(section='latency', mode=m, hist=h, ms_median=v) for m, h, v in (
      ('ours_candidates', 10, 10.0), ('ours_candidates', 300, 12.0), ('baseline_greedy', 10, 50.0),
      ('baseline_greedy', 300, 600.0), ('ours_greedy', 300, 30.0), ('ours_candidates_all', 300, 15.0))]
  s = bench_agent.summary(rows, {'floor_ms': 5.0})
  assert s['ours_candidates_growth_10_to_300'] == pytest.approx(1.2)
  assert s['speedup_ours_candidates_vs_baseline_at_300'] == pytest.approx(50.0)
  assert s['speedup_ours_greedy_vs_baseline_at_300'] == pytest.approx(20.0)
  assert s['ours_candidates_over_floor_at_300'] == pytest.approx(2.4)
  assert s['speedup_pruned_candidates_at_300'] == pytest.approx(1.25) and 'speedup_pruned_candidates_at_10' not in s
  assert 'ours_greedy_growth_10_to_300' not in s  # no (a) at 10


def test_failing_configuration_is_recorded(tmp_path):
  """A history beyond llm.max_len: the agent refuses it; the run records the error and goes on."""
  out = tmp_path / 'bad.json'
  res = bench_agent.main(FLAGS + ['--hist', '5000', '--batches', '--out', str(out)])
  (row,) = res['rows']
  assert row['mode'] == 'setup' and 'max_len' in row['error']
  assert json.loads(out.read_text())['rows'][0]['error'] == row['error']


def test_bad_flags_name_the_value():
  with pytest.raises(SystemExit, match='-3'):
    bench_agent.main(FLAGS + ['--hist', '-3'])


def test_random_params_in_dtype():
  """The host path here; the on-device jit path (models over host_max_bytes) runs on the GPU."""
  cfg = PRESETS['tiny']
  p = bench_navid.random_navid_params(cfg, jax.random.key(0), 'bfloat16')
  assert {x.dtype for x in jax.tree_util.tree_leaves(p)} == {jnp.dtype('bfloat16')}
  assert jax.tree_util.tree_structure(p) == jax.tree_util.tree_structure(model.abstract_params(cfg))
  np.testing.assert_array_equal(np.asarray(p['llm']['norm']['weight'], np.float32), 1.0)
  np.testing.assert_array_equal(np.asarray(p['vision']['layers']['mlp']['fc1']['bias'], np.float32), 0.0)
  emb = np.asarray(p['llm']['embed_tokens']['embedding'], np.float32)
  assert 0.01 < emb.std() < 0.03


@pytest.fixture(scope='module')
def tiny_bench(result):
  return result[2]


def test_filled_state_is_the_agents_own(tiny_bench):
  """The benchmark's shortcut to history h (append-only act() calls, then a rewind) leaves
  the same ring as h act() calls that each query the model."""
  b, h = tiny_bench, 5
  ag = b.agents['candidates']
  filled = b.fill(b.reset(1), h)
  st = b.reset(1)
  for i in range(h):
    st, _, info = b.step['candidates'](b.params, bench_agent.rewind(st, i), b.frames[i % 4],
                                       jax.random.key(i))
    assert bool(info.queried[0])
  assert int(filled.t[0]) == int(st.t[0]) == h
  ring = slice(ag.ring0, ag.ring0 + ag.R * ag.nh)
  for got, want in zip(filled.cache.stacked(), st.cache.stacked()):  # k, then v
    np.testing.assert_allclose(np.asarray(got)[:, :, ring], np.asarray(want)[:, :, ring], atol=1e-5)
  for name in ('kind', 'frame', 'pos'):
    np.testing.assert_array_equal(getattr(filled.slots, name)[:, ring], getattr(st.slots, name)[:, ring])
  assert int(filled.qlen[0]) == 0 and not bool(filled.done[0])


def test_baseline_decodes_what_the_greedy_agent_decodes(tiny_bench):
  """(c) and (a) see identical tokens, positions and masks, so at the same frames they
  produce the same greedy answer: the baseline is the same policy without the cache."""
  b, h = tiny_bench, 3  # the fixture's history length: compiled already
  state = b.fill(b.reset(1), h)
  _, _, info = b.step['greedy'](b.params, state, b.frames[0], jax.random.key(0))
  tp = b.agents['greedy'].tp
  meta = sequence.build_step(tp, h, tp.nav_prompt(b.ins))
  meta = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], meta)
  ids, msk = bench_navid.instruction_arrays(b.cfg, b.ins, 1)
  episode = jnp.stack([b.frames[i % 4, 0] for i in range(h)] + [b.frames[0, 0]])[None]
  action, answer = b.baseline(b.params, episode, ids, msk, meta)
  np.testing.assert_array_equal(np.asarray(answer), np.asarray(info.answer))
  assert int(action[0]) == int(np.where(info.invalid, -1, info.action)[0])


def test_kernel_kind_names_gpu_kernels():
  """Kernel names as the H100 profiles of BENCHMARKS.md show them fall into their kinds."""
  from navid_jax import profiling
  cases = {
      'cudnn_generated_fort_native_sdpa_sm90_flash_bprop_wgmma_f16_knob_26_64x64x64': 'attention',
      'sparse_flash_dkdv': 'attention',
      'nvjet_sm90_tst_128x160_64x5_2x1_v_bz_TNT': 'gemm',
      'sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n_tilesize128x128x64': 'gemm',
      'gemm_fusion_dot_general_3': 'gemm',
      'memcpy128': 'copy', 'copy_fusion_12': 'copy', 'loop_transpose_fusion': 'copy',
      'input_reduce_fusion_7': 'reduce',
      'loop_multiply_fusion_25': 'elementwise', 'loop_broadcast_fusion_37': 'elementwise',
      'wrapped_convert': 'elementwise', 'rng_get_and_update_state': 'other',
  }
  for name, kind in cases.items():
    assert profiling.kernel_kind(name) == kind, name


def test_kernel_table_counts_a_known_call():
  """The profiler's table sees the calls: the largest event of a jitted matmul runs in
  every one of them; bad input is refused."""
  from navid_jax import profiling
  f = jax.jit(lambda x: jnp.tanh(x @ x).sum())
  x = jnp.ones((128, 128))
  f(x).block_until_ready()
  t = profiling.kernel_table(lambda: f(x), iters=3)
  assert t['iters'] == 3 and t['busy_us_per_iter'] > 0
  assert t['kernels'][0]['calls_per_iter'] >= 1  # the largest (the matmul's) runs in every call
  text = profiling.format_table('f', t)
  assert 'us/call' in text and 'kind (every event)' in text
  # the kinds cover every event: their times add up to the busy time, their shares to 1
  kinds = t['kinds']
  assert sum(k['us_per_iter'] for k in kinds.values()) == pytest.approx(t['busy_us_per_iter'], rel=1e-3, abs=0.5)
  assert sum(k['share'] for k in kinds.values()) == pytest.approx(1.0, abs=1e-3)
  assert sum(k['calls_per_iter'] for k in kinds.values()) == pytest.approx(t['events_per_iter'], abs=0.05)
  assert all(k['kind'] == profiling.kernel_kind(k['name']) for k in t['kernels'])
  with pytest.raises(ValueError, match='iters must be >= 1, got 0'):
    profiling.kernel_table(lambda: f(x), iters=0)
  with pytest.raises(FileNotFoundError, match='xplane'):
    profiling.read_events('/nonexistent-trace-dir')
