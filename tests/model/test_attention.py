"""The one attention function: implementation choice (NAVID_ATTENTION) and, on a GPU, the
cuDNN flash path against the XLA path (forward and gradients, masks, GQA, odd lengths)."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navid_jax import layers


def _qkv(seed, b, t, s, n, k, h, dtype):
  # numpy draws: eager jax.random compiles a program per shape (seconds each on a busy CI core)
  rng = np.random.default_rng(seed)
  return tuple(jnp.asarray(rng.standard_normal(shape, np.float32).astype(dtype))
               for shape in ((b, t, n, h), (b, s, k, h), (b, s, k, h)))


def test_auto_is_xla_off_gpu_and_bad_choices_are_named(monkeypatch):
  q, k, v = _qkv(0, 1, 4, 4, 2, 1, 8, jnp.bfloat16)
  want = 'cudnn' if jax.default_backend() == 'gpu' else 'xla'
  monkeypatch.delenv(layers.ATTENTION_ENV, raising=False)
  assert layers.attention_impl(q, k, v) == want    # the default is auto
  monkeypatch.setenv(layers.ATTENTION_ENV, 'auto')
  assert layers.attention_impl(q, k, v) == want
  # fp32 never goes to cuDNN, whatever the backend
  assert layers.attention_impl(q.astype(jnp.float32), k.astype(jnp.float32), v.astype(jnp.float32)) == 'xla'
  monkeypatch.setenv(layers.ATTENTION_ENV, 'flash')
  with pytest.raises(ValueError, match=r"NAVID_ATTENTION='flash' unknown; expected one of"):
    layers.attention(q, k, v)
  monkeypatch.setenv(layers.ATTENTION_ENV, 'cudnn')
  q3, k3, v3 = _qkv(0, 1, 3, 5, 2, 1, 8, jnp.float32)
  with pytest.raises(ValueError, match='NAVID_ATTENTION=cudnn cannot run here: '):
    layers.attention(q3, k3, v3, jnp.ones((3, 5), bool))
  monkeypatch.setenv(layers.ATTENTION_ENV, 'auto')
  # odd T and S (ViT-g's 257 tokens) go to cuDNN too, padded to even
  assert layers.attention_impl(*(x.astype(jnp.bfloat16) for x in (q3, k3, v3))) == want
  monkeypatch.setenv(layers.ATTENTION_ENV, 'xla')
  assert layers.attention_impl(q, k, v) == 'xla'


@pytest.mark.parametrize('t,s,masked', [(3, 5, True), (3, 5, False), (4, 7, True), (5, 4, False), (6, 6, True)])
def test_pad_to_even_leaves_the_attention_unchanged(t, s, masked):
  """Odd T/S padded by one (what the cuDNN path does): the first T rows equal the
  unpadded attention, here both through the XLA path; the padded key is never attended.
  At full fp32 matmul precision: a GPU's default (TF32) rounds the two shapes' products
  differently, by ~6e-4 (seen on an H100), which is not what this test is about."""
  q, kk, v = _qkv(t + s, 2, t, s, 4, 2, 8, jnp.float32)
  mask = jnp.asarray(np.random.default_rng(t).random((2, t, s)) > 0.3) if masked else None
  q2, k2, v2, m2 = jax.jit(layers.pad_to_even)(q, kk, v, mask)  # jitted: one compile, not one per op
  assert q2.shape[1] % 2 == 0 and k2.shape[1] % 2 == 0 and m2.shape[1:] == (q2.shape[1], k2.shape[1])
  m2 = np.asarray(m2)
  assert not m2[:, :, s:].any() and not m2[:, t:].any()
  with jax.default_matmul_precision('highest'):
    att = jax.jit(layers.attention)
    got = att(q2, k2, v2, m2)[:, :t]
    want = att(q, kk, v, mask)
  np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6)


def _case(t, s, n, k, h, masked):
  q, kk, v = _qkv(t * 7 + s, 2, t, s, n, k, h, jnp.bfloat16)
  mask = None
  if masked:
    rng = np.random.default_rng(t)
    m = np.tril(np.ones((t, s), bool), k=s - t)[None].repeat(2, 0)
    m &= rng.random((2, t, s)) > 0.2
    m[1, 3] = False  # a row with no allowed key: zeros, not NaN
    mask = jnp.asarray(m)
  return q, kk, v, mask


@pytest.mark.gpu
@pytest.mark.parametrize('t,s,n,k,h,masked', [(64, 64, 8, 2, 64, True), (10, 96, 4, 4, 128, True),
                                              (32, 32, 8, 8, 64, False), (256, 256, 16, 16, 88, False),
                                              (257, 257, 16, 16, 88, False), (13, 37, 4, 2, 64, True)])
def test_cudnn_matches_xla_forward_and_grads(monkeypatch, t, s, n, k, h, masked):
  q, kk, v, mask = _case(t, s, n, k, h, masked)

  def run(impl):
    monkeypatch.setenv(layers.ATTENTION_ENV, impl)
    f = jax.jit(lambda q, kk, v: layers.attention(q, kk, v, mask))
    loss = jax.jit(jax.grad(lambda q, kk, v: jnp.sum(jnp.sin(layers.attention(q, kk, v, mask).astype(jnp.float32))),
                            argnums=(0, 1, 2)))
    return f(q, kk, v).astype(jnp.float32), [g.astype(jnp.float32) for g in loss(q, kk, v)]

  (o_x, g_x), (o_c, g_c) = run('xla'), run('cudnn')
  scale = float(jnp.max(jnp.abs(o_x)))
  assert float(jnp.max(jnp.abs(o_c - o_x))) <= 2e-2 * scale
  if masked:
    assert float(jnp.max(jnp.abs(o_c[1, 3]))) == 0.0
  for gx, gc in zip(g_x, g_c):
    assert float(jnp.max(jnp.abs(gc - gx))) <= 3e-2 * float(jnp.max(jnp.abs(gx)))


def test_kv_len_leaves_out_the_keys_past_it():
  """kv_len[b]: row b attends to keys [0, kv_len[b]) only, the same as that mask (and as
  attention over the first kv_len keys); 0 is taken as 1 (key 0, as for an empty row)."""
  q, kk, v = _qkv(3, 3, 4, 9, 4, 2, 8, jnp.float32)
  mask = jnp.asarray(np.random.default_rng(1).random((3, 4, 9)) > 0.2)
  kv_len = jnp.asarray([9, 5, 2], jnp.int32)
  with jax.default_matmul_precision('highest'):
    att = jax.jit(layers.attention)
    got = np.asarray(att(q, kk, v, mask, None, kv_len))
    want = np.asarray(att(q, kk, v, mask & (jnp.arange(9) < kv_len[:, None, None])))
    np.testing.assert_allclose(got, want, atol=1e-6)
    for b, n in enumerate((9, 5, 2)):  # the keys past kv_len change nothing
      np.testing.assert_allclose(got[b], np.asarray(att(q[b:b + 1], kk[b:b + 1, :n], v[b:b + 1, :n],
                                                        mask[b:b + 1, :, :n]))[0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(att(q, kk, v, None, None, jnp.zeros((3,), jnp.int32))),
                               np.asarray(att(q, kk[:, :1], v[:, :1])), atol=1e-6)
  with pytest.raises(ValueError, match='BlockMask'):
    layers.attention(q, kk, v, layers.block_mask(mask, 8), kv_len_B=kv_len)


@pytest.mark.gpu
def test_cudnn_kv_len_matches_xla():
  """cuDNN's key lengths (its padding mask) with a bias mask: the XLA path's result."""
  q, kk, v, mask = _case(40, 128, 8, 2, 64, True)
  kv_len = jnp.asarray([100, 37], jnp.int32)
  outs = {}
  for impl in ('xla', 'cudnn'):
    with layers.attention_choice(impl):
      outs[impl] = jax.jit(lambda q, kk, v: layers.attention(q, kk, v, mask, kv_len_B=kv_len))(q, kk, v)
  o_x, o_c = (outs[i].astype(jnp.float32) for i in ('xla', 'cudnn'))
  assert float(jnp.max(jnp.abs(o_c - o_x))) <= 2e-2 * float(jnp.max(jnp.abs(o_x)))


def test_bench_traces_each_attention_choice_anew(monkeypatch):
  """NAVID_ATTENTION is read at trace time, and jax keeps a traced function across jax.jit
  wrappers of the same Python function: the benchmarks that time several choices in one
  process (bench model's LLM rows, bench navid's encoder rows) must trace each choice anew,
  or every row would time the first choice's program. Recorded here: the choice in force
  at every trace of an attention over more than one query (on CPU `auto` runs XLA too; what
  is checked is that it was traced under each)."""
  from navid_jax import bench_model, bench_navid
  from navid_jax.config import PRESETS
  seen = []
  real = layers.attention_impl

  def spy(q, k, v):
    if q.shape[1] > 1 and isinstance(q, jax.core.Tracer):  # not the rows' own labels
      seen.append(os.environ.get(layers.ATTENTION_ENV))
    return real(q, k, v)

  monkeypatch.setattr(layers, 'attention_impl', spy)
  monkeypatch.delenv(layers.ATTENTION_ENV, raising=False)
  bench_model.bench_llm(PRESETS['tiny'].llm, 'tiny', prefill=(16,), iters=1, warmup=0, cache_slack=16,
                        attention=('xla', 'auto'))
  assert 'xla' in seen and 'auto' in seen and seen.index('auto') > seen.index('xla')
  seen.clear()
  bench_navid.bench_navid(PRESETS['tiny'], 'tiny', iters=1, warmup=0, full_t=2, attention=('xla', 'auto'))
  assert 'xla' in seen and 'auto' in seen
