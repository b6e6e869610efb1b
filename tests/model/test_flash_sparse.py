"""The Pallas block-sparse flash attention (`flash_sparse`): forward and gradients against
`layers.attention` with the dense mask (packed masks, GQA, rows with no allowed key, a [T,S]
BlockMask over a batch), the dense fallback through `attention`, the GPU shape check, the
packed forward's `pallas` switch; on a GPU, the compiled Triton kernels against XLA.
Off GPU the kernels run in interpret mode: the same kernel code."""
import dataclasses
import importlib.util
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navid_jax import bench_train, flash_sparse, layers, model, sequence
from navid_jax.config import get_config, override

_spec = importlib.util.spec_from_file_location('helpers', pathlib.Path(__file__).parents[1] / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)


def _qkv(seed, b, t, s, n, k, h, dtype):
  rng = np.random.default_rng(seed)
  return tuple(jnp.asarray(rng.standard_normal(shape, np.float32)).astype(dtype)
               for shape in ((b, t, n, h), (b, s, k, h), (b, s, k, h), (b, t, n, h)))


def _packed_mask(seed, b, t, pad=6):
  """bool [B,T,T] of the packed kind, random structure per row: a causal prefix, then
  branches of random length that each see a random window of the prefix and themselves
  (causally), then `pad` rows (padding) that see nothing."""
  rng = np.random.default_rng(seed)
  m = np.zeros((b, t, t), bool)
  n = t - pad
  for r in range(b):
    p = int(rng.integers(n // 4, n // 2))
    m[r, :p, :p] = np.tril(np.ones((p, p), bool))
    start = p
    while start < n:
      end = min(n, start + int(rng.integers(max(4, t // 16), max(8, t // 6))))
      hi = int(rng.integers(1, p + 1))
      m[r, start:end, int(rng.integers(0, hi)):hi] = True
      m[r, start:end, start:end] = np.tril(np.ones((end - start,) * 2, bool))
      start = end
  return m


def _need(mask, block):
  b, t, s = mask.shape
  m = np.pad(mask, ((0, 0), (0, -t % block), (0, -s % block)))
  return m.reshape(b, m.shape[1] // block, block, m.shape[2] // block, block).any((2, 4))


@jax.jit
def _both(q, k, v, w, mask, bm):
  """(out, (dq, dk, dv)) of sum(attention * w) for the kernels (bm) and the dense mask."""
  def run(att):
    f = lambda q, k, v: jnp.sum(att(q, k, v).astype(jnp.float32) * w)
    return att(q, k, v), jax.grad(f, argnums=(0, 1, 2))(q, k, v)
  return (run(lambda q, k, v: flash_sparse.sparse_flash_attention(q, k, v, bm)),
          run(lambda q, k, v: layers.attention(q, k, v, mask)))


def _close(got, want, dtype):
  got, want = np.asarray(got, np.float32), np.asarray(want, np.float32)
  if dtype == jnp.float32:
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)
  else:
    assert np.abs(got - want).max() <= 3e-2 * np.abs(want).max(), np.abs(got - want).max()


@pytest.mark.parametrize('dtype,n,k,h,shape', [
    (jnp.float32, 4, 2, 16, 'packed'),     # GQA, T = 90: padded to whole blocks of 16
    (jnp.bfloat16, 4, 2, 16, 'packed'),
    (jnp.float32, 4, 4, 24, 'random'),     # MHA, T = 40 != S = 72, head dim padded to 32
])
def test_kernels_match_dense_forward_and_grads(dtype, n, k, h, shape):
  if shape == 'packed':
    t = s = 90
    mask = _packed_mask(0, 2, t)
  else:
    t, s = 40, 72
    rng = np.random.default_rng(1)
    mask = np.tril(np.ones((t, s), bool), k=s - t)[None].repeat(2, 0) & (rng.random((2, t, s)) > 0.3)
    mask[:, :, 16:48] = False                     # two key blocks nothing sees: skipped
    mask[1, 7] = False
  need = _need(mask, 16)
  kmax = int(need.sum(-1).max())
  assert need.sum(-1).min() < need.shape[-1]      # some query block skips some key block
  q, kk, v, w = _qkv(t + s + n, 2, t, s, n, k, h, dtype)
  bm = layers.block_mask(jnp.asarray(mask), 16, kmax)
  assert bool(bm.ok) and bm.idx.shape[-1] == kmax
  (o_f, g_f), (o_d, g_d) = _both(q, kk, v, w, jnp.asarray(mask), bm)
  assert o_f.dtype == q.dtype and o_f.shape == q.shape
  _close(o_f, o_d, dtype)
  for a, b in zip(g_f, g_d):
    assert a.dtype == dtype
    _close(a, b, dtype)
  empty = ~mask.any(-1)                           # rows with no allowed key: zeros, no gradient
  assert empty.any()
  assert float(jnp.abs(o_f[jnp.asarray(empty)].astype(jnp.float32)).max()) == 0.0
  assert float(jnp.abs(g_f[0][jnp.asarray(empty)].astype(jnp.float32)).max()) == 0.0


def test_one_mask_over_the_batch_and_the_dense_fallback():
  """A [T,S] mask (BlockMask batch 1) serves both rows; where the kept blocks miss an allowed
  pair (ok False) the kernels alone would drop it, and `attention` runs the dense path."""
  t = 64
  mask = _packed_mask(3, 1, t, pad=4)[0]
  q, kk, v, w = _qkv(5, 2, t, t, 4, 2, 16, jnp.float32)
  bm = layers.block_mask(jnp.asarray(mask), 16, kernel='pallas')
  assert isinstance(bm, layers.PallasBlockMask) and bm.idx.shape[0] == 1
  (o_f, g_f), (o_d, g_d) = _both(q, kk, v, w, jnp.asarray(mask), bm)
  _close(o_f, o_d, jnp.float32)
  for a, b in zip(g_f, g_d):
    _close(a, b, jnp.float32)
  # through attention: the kernels are in the program, inside the cond of blocked-or-dense
  text = str(jax.make_jaxpr(lambda q, k, v: layers.attention(q, k, v, bm))(q, kk, v))
  assert 'pallas_call' in text and ' cond[' in text
  kmax = int(_need(mask[None], 16).sum(-1).max())
  short = layers.block_mask(jnp.asarray(mask), 16, kmax - 1, kernel='pallas')
  assert not bool(short.ok)
  alone = jax.jit(flash_sparse.sparse_flash_attention)(q, kk, v, short)
  assert float(jnp.abs(alone - o_d).max()) > 1e-3   # pairs off the kept blocks are missing
  got = jax.jit(layers.attention)(q, kk, v, short)
  np.testing.assert_allclose(np.asarray(got), np.asarray(o_d), atol=1e-6)


def test_gpu_shape_check_and_the_switches():
  for block, h in ((16, 16), (32, 64), (64, 64), (128, 128), (64, 24), (64, 80)):
    assert flash_sparse.gpu_unfit(block, h) == ''
    flash_sparse.check_gpu_fit(block, h)
  for block, h, what in ((24, 64, 'block=24 (head dim 64)'), (8, 64, 'block=8 (head dim 64)'),
                         (256, 64, 'block=256'), (48, 32, 'block=48'),
                         (64, 160, 'head dim 160 (block=64)')):
    with pytest.raises(ValueError, match='sparse_flash_attention cannot compile for the GPU: ' + re.escape(what)):
      flash_sparse.check_gpu_fit(block, h)
  with pytest.raises(ValueError, match='dtype float64'):
    flash_sparse.check_gpu_fit(64, 64, np.float64)
  # compiled (not interpret) mode refuses an unfit block before it builds a kernel
  q, kk, v, _ = _qkv(0, 1, 48, 48, 2, 1, 16, jnp.float32)
  bm = layers.block_mask(jnp.asarray(np.tril(np.ones((48, 48), bool))), 24)
  with pytest.raises(ValueError, match=r'block=24 \(head dim 16\)'):
    flash_sparse.sparse_flash_attention(q, kk, v, bm, interpret=False)
  with pytest.raises(ValueError, match=r"block_mask kernel='triton' unknown; expected one of"):
    layers.block_mask(bm.dense, 16, kernel='triton')
  assert type(layers.block_mask(bm.dense, 16)) is layers.BlockMask
  assert bench_train.parse_variants('dense,pallas,pallas:64') == ['dense', 'pallas', 'pallas:64']
  with pytest.raises(ValueError, match="'pallas:BLOCK'"):
    bench_train.parse_variants('dense:64')
  cfg = bench_train.variant_config(get_config('tiny'), 'pallas:64')
  assert (cfg.packed_attention, cfg.packed_block) == ('pallas', 64)


def test_packed_forward_pallas_equals_blocked():
  """`packed_attention=pallas` reaches the kernels in the packed training forward (one
  pallas_call per LLM layer), with remat on, and gives the gather's loss and gradients."""
  cfg, params = helpers.tiny()
  f = 10
  _, _, meta, hist, cur = helpers.tiny_packed_episode(cfg, params, f)
  pcfg = override(cfg, ['packed_attention=pallas', 'remat=true'])   # what --set model.... does
  assert model.packed_attention_plan(pcfg, meta.ids.shape[-1], f) is not None
  w = jnp.asarray(np.random.default_rng(1).standard_normal((1, meta.ids.shape[-1], cfg.llm.width)), jnp.float32)
  real = jnp.asarray(np.asarray(meta.kind) != sequence.PAD)[..., None]

  def loss(p, c):
    hidden = model.forward_sequence(dict(params, llm=p), c, meta, hist, cur, return_logits=False)[1]
    return jnp.sum(jnp.where(real, hidden.astype(jnp.float32) * w, 0.0))

  text = str(jax.make_jaxpr(lambda p: loss(p, pcfg))(params['llm']))
  assert text.count('pallas_call') == cfg.llm.depth
  got = {}
  for c in (dataclasses.replace(cfg, packed_attention='blocked'), pcfg):
    got[c.packed_attention] = jax.jit(jax.value_and_grad(lambda p: loss(p, c)))(params['llm'])
  np.testing.assert_allclose(got['pallas'][0], got['blocked'][0], rtol=1e-5)
  for a, b in zip(jax.tree_util.tree_leaves(got['pallas'][1]), jax.tree_util.tree_leaves(got['blocked'][1])):
    np.testing.assert_allclose(a, b, atol=1e-5 * max(1.0, float(jnp.abs(b).max())))


@pytest.mark.gpu
def test_compiled_kernels_match_xla_on_gpu(monkeypatch):
  """The Triton kernels (not interpret mode) at a realistic size: T = S = 1024, block 64,
  head dim 64, bf16, 8 heads; forward and gradients against XLA's dense attention."""
  monkeypatch.setenv(layers.ATTENTION_ENV, 'xla')
  t, n, k, h = 1024, 8, 8, 64
  mask = _packed_mask(7, 2, t, pad=24)
  need = _need(mask, 64)
  q, kk, v, w = _qkv(11, 2, t, t, n, k, h, jnp.bfloat16)
  bm = layers.block_mask(jnp.asarray(mask), 64, int(need.sum(-1).max()))
  assert bool(bm.ok) and need.sum(-1).min() < need.shape[-1]

  def run(att):
    fn = lambda q, k, v: jnp.sum(att(q, k, v).astype(jnp.float32) * w.astype(jnp.float32))
    return jax.jit(att)(q, kk, v), jax.jit(jax.grad(fn, argnums=(0, 1, 2)))(q, kk, v)

  o_f, g_f = run(lambda q, k, v: flash_sparse.sparse_flash_attention(q, k, v, bm, interpret=False))
  o_d, g_d = run(lambda q, k, v: layers.attention(q, k, v, jnp.asarray(mask)))
  _close(o_f, o_d, jnp.bfloat16)
  for a, b in zip(g_f, g_d):
    _close(a, b, jnp.bfloat16)
  empty = jnp.asarray(~mask.any(-1))
  assert float(jnp.abs(o_f[empty].astype(jnp.float32)).max()) == 0.0
