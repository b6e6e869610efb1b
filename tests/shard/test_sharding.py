"""Sharding on 8 CPU devices: a 4x2 mesh trains like one device, checkpoints move between
meshes, DAgger collection over 8 devices equals one device, navid_7b shardings and the
memory plan. The 8-device checks run once, in a subprocess (`multi_device_checks.py`),
since the device count is fixed when jax starts; the rest runs here."""
import importlib.util
import json
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest
from jax.sharding import AbstractMesh, NamedSharding, PartitionSpec as P

from navid_jax import bench_memory, sharding
from navid_jax import train_state as ts
from navid_jax.config import get_config

HERE = pathlib.Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location('helpers', HERE.parent / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)


@pytest.fixture(scope='module')
def checks(tmp_path_factory):
  tmp = tmp_path_factory.mktemp('shard')
  out = tmp / 'checks.json'
  proc = subprocess.run([sys.executable, str(HERE / 'multi_device_checks.py'), str(out), str(tmp)],
                        env=helpers.cpu_devices_env(8), capture_output=True, text=True, timeout=1200)
  if proc.returncode:
    pytest.fail(f'multi_device_checks.py failed (rc {proc.returncode}):\n{proc.stderr[-4000:]}')
  res = json.loads(out.read_text())
  assert res['devices'] == 8 and res['platform'] == 'cpu'
  return res


def test_train_steps_on_4x2_mesh_equal_one_device(checks):
  r = checks['train']
  assert r['step'] == 2
  np.testing.assert_allclose(r['losses_mesh'], r['losses_one'], rtol=1e-5)
  assert abs(r['losses_one'][1] - r['losses_one'][0]) > 1e-4  # the first step moved the params
  assert r['param_diff'] < 5e-5 and r['opt_diff'] < 1e-6, r  # Adam steps of lr 3e-3: a bug moves ~1e-3
  # really sharded: 64x128 up_proj split over fsdp=2 along its largest axis, on all 8 devices
  assert r['big_leaf'] == dict(shape=[64, 128], shard=[64, 64], devices=8)
  assert r['out_sharding_kept'] == "P(None, 'fsdp')"
  assert 0 < r['sharded_leaves'] < r['param_leaves']   # norms and biases replicated
  assert r['donated']                                   # the step donated the old state


def test_checkpoint_from_4x2_restores_on_8x1_2x4_and_one_device(checks):
  r = checks['train']
  for name, devices, shard in (('8x1', 8, [64, 128]), ('1', 1, [64, 128]), ('2x4', 8, [64, 32])):
    got = r[f'restore_{name}']
    assert got['diff'] == 0.0 and got['extra'] == {'data_position': 7}, (name, got)
    assert got['shardings_match'] and got['devices'] == devices and got['fsdp_shard'] == shard, (name, got)


def test_dagger_collection_over_8_devices_equals_one_device(checks):
  r = checks['collect']
  assert r['keys'] and r['worlds'] == 6    # 6 worlds padded to 8 on the mesh, cut back
  diffs = {k: v for k, v in r.items() if k.startswith('diff_')}
  assert len(diffs) >= 8 and all(v == 0.0 for v in diffs.values()), diffs
  assert r['mean_vs_host'] < 1e-5          # the on-device reduction is the mean over real worlds
  assert r['queries'] > 0 and r['model_chosen'] > 0


def test_navid_7b_shardings_and_memory_plan(checks):
  r = checks['plan']
  assert r['large_leaves'] > 300 and r['big_unsharded'] == [], r['big_unsharded'][:5]
  # jax's own shard shapes of jit(init, out_shardings) on 8 devices == the plan's arithmetic
  assert r['params_dev'] == r['plan_params'] and r['opt_dev'] == r['plan_opt']
  assert r['params_total'] / 8 <= r['params_dev'] < 1.01 * r['params_total'] / 8
  # 16 devices, checked on an abstract mesh (no devices): NamedSharding.shard_shape == plan
  cfg, tcfg = get_config('navid_7b'), ts.get_train_config('navid_7b')
  state = ts.abstract_train_state(cfg, tcfg)
  mesh16 = AbstractMesh((1, 16), sharding.AXES)
  specs = sharding.tree_specs(state, 16)
  nbytes = lambda tree, sp: sum(
      int(np.prod(NamedSharding(mesh16, s).shard_shape(x.shape))) * np.dtype(x.dtype).itemsize
      for x, s in zip(jax.tree.leaves(tree), jax.tree.leaves(sp, is_leaf=lambda s: isinstance(s, P))))
  p16 = bench_memory.plan(cfg, tcfg, 16, 32, 4096, 400, activations=False)
  assert p16['params'] == nbytes(state.params, specs.params)
  assert p16['opt_state'] == nbytes(state.opt_state, specs.opt_state)
  assert abs(p16['params'] / r['plan_params'] - 0.5) < 0.01
  # frozen ViT: no gradients, no moments for it
  assert r['plan_grads'] < r['plan_params'] and abs(p16['opt_state'] - 2 * p16['grads']) < 0.01 * p16['grads']


# ---- in this process (one device) ----------------------------------------------------------

def test_parse_mesh_and_errors():
  assert sharding.parse_mesh('data=4,fsdp=2', 8) == {'data': 4, 'fsdp': 2}
  assert sharding.parse_mesh('fsdp=-1', 16) == {'data': 1, 'fsdp': 16}
  assert sharding.parse_mesh('', 1) == {'data': 1, 'fsdp': 1}
  for bad, msg in (('data=3', 'expected 8'), ('model=8', "AXIS in \\('data', 'fsdp'\\)"),
                   ('data=x', "'x' of 'data' is not an integer"), ('data=-1,fsdp=-1', 'only one axis'),
                   ('data=0', '>= 1 or -1'), ('data=3,fsdp=-1', 'not a multiple of 3')):
    with pytest.raises(ValueError, match=msg):
      sharding.parse_mesh(bad, 8)
  m = sharding.make_mesh('data=1')
  assert dict(m.shape) == {'data': 1, 'fsdp': 1}


def test_rules_by_name_and_shape():
  spec = lambda name, shape, n=8, **kw: sharding.spec_for(name, shape, n, sharding.ShardingRules(**kw))
  assert spec('llm/layers_0/mlp/up_proj/kernel', (4096, 11008)) == P(None, 'fsdp')
  assert spec('llm/embed_tokens/embedding', (32011, 4096)) == P(None, 'fsdp')  # vocab indivisible
  assert spec('llm/lm_head/kernel', (4096, 32011)) == P('fsdp', None)
  # stacked ViT blocks: never the block axis, even where it is largest and divisible
  assert spec('vision/layers/mlp/fc1/kernel', (64, 48, 56), min_elems=1) == P(None, None, 'fsdp')
  assert spec('opt_state/1/0/mu/vision/layers/self_attn/qkv', (39, 1408, 3, 16, 88)) == \
      P(None, 'fsdp', None, None, None)
  assert spec('llm/norm/weight', (4096,), min_elems=1) == P()                  # norms replicated
  assert spec('vision/layers/mlp/fc1/bias', (39, 6144), min_elems=1) == P()   # biases replicated
  assert spec('llm/layers_0/mlp/up_proj/kernel', (64, 128)) == P()            # small: replicated
  assert spec('x/kernel', (4096, 4096), n=1) == P()
  assert spec('x/kernel', (4095, 4093)) == P()                                 # nothing divisible
  with pytest.raises(ValueError, match='must be >= 1'):
    sharding.ShardingRules(min_elems=0)
  with pytest.raises(ValueError, match='action'):
    sharding.ShardingRules(rules=(('.*', 'shard'),))


def test_pad_batch_and_shard_batch_errors():
  tree = {'a': np.arange(6).reshape(3, 2), 'b': np.arange(3)}
  padded, b = sharding.pad_batch(tree, 4)
  assert b == 3 and padded['a'].shape == (4, 2) and padded['b'].tolist() == [0, 1, 2, 2]
  mesh = sharding.make_mesh('data=1')
  placed = sharding.shard_batch(tree, mesh)
  np.testing.assert_array_equal(placed['a'], tree['a'])
  with pytest.raises(ValueError, match='leading axis'):
    sharding.shard_batch({'x': np.float32(1.0)}, mesh)


def test_initialize_distributed_reads_the_environment():
  assert not sharding.initialize_distributed({})
  assert not sharding.initialize_distributed({'JAX_NUM_PROCESSES': '1', 'JAX_PROCESS_ID': '0'})
  with pytest.raises(ValueError, match='JAX_COORDINATOR_ADDRESS'):
    sharding.initialize_distributed({'JAX_NUM_PROCESSES': '2', 'JAX_PROCESS_ID': '0'})
  with pytest.raises(ValueError, match=r'JAX_PROCESS_ID=2 must lie in \[0, 2\)'):
    sharding.initialize_distributed({'JAX_NUM_PROCESSES': '2', 'JAX_PROCESS_ID': '2',
                                     'JAX_COORDINATOR_ADDRESS': 'h:1'})
  with pytest.raises(ValueError, match='must be integers'):
    sharding.initialize_distributed({'JAX_NUM_PROCESSES': 'two'})


def test_memory_plan_smoke_tiny(tmp_path):
  out = tmp_path / 'mem.json'
  res = bench_memory.main(['--preset', 'tiny', '--devices', '1,2', '--batch', '4', '--seq-len', '64',
                           '--frames', '2', '--out', str(out)])
  one, two = res['rows']
  assert json.loads(out.read_text())['rows'][1]['devices'] == 2
  for r in (one, two):
    assert r['total'] == sum(r[k] for k in bench_memory.PARTS) and r['activations'] > 0 and r['block_peak'] > 0
  assert one['params'] == 4 * one['params_count']            # fp32, replicated on one device
  assert 0.4 < two['activations'] / one['activations'] < 0.6  # half the rows per device
  with pytest.raises(ValueError, match='does not split over 3 devices'):
    bench_memory.plan(get_config('tiny'), ts.get_train_config('tiny'), 3, 4, 64, 2)
