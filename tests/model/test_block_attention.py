"""Block-sparse attention of packed sequences (`layers.block_mask`): the same attention as
the dense mask, forward and gradients, on real packed masks; the dense fallback where a
query block needs more key blocks than it keeps; the packed forward's switch."""
import dataclasses
import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navid_jax import actions, config, layers, model, sequence
from navid_jax.config import get_config

_spec = importlib.util.spec_from_file_location('helpers', pathlib.Path(__file__).parents[1] / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)


def _packed_mask(cfg, n_branches=3, frames=12):
  tok = helpers.tokenizer()
  tp = sequence.Template.build(tok, cfg)
  ins = tok.encode_instruction(helpers.TEXTS[0], cfg.max_instruction_len)[:12]
  rows = [[(int(t), tp.nav_prompt(ins[:6 + r]), actions.answer_ids(tok, actions.action_from_index((int(t) + r) % 10)))
           for t in np.linspace(r, frames - 1, n_branches)] for r in range(2)]
  n = max(len(sequence.pack_trajectory(tp, br).ids) for br in rows)
  meta = sequence.stack([sequence.pack_trajectory(tp, br, n + 7) for br in rows])  # + 7: T not a multiple of the block
  return np.asarray(sequence.attention_mask(meta, meta, cfg.history_capacity))


def _qkv(t, n=4, k=2, h=8, seed=0):
  rng = np.random.default_rng(seed)
  return tuple(jnp.asarray(rng.standard_normal(s, np.float32)) for s in ((2, t, n, h), (2, t, k, h), (2, t, k, h)))


@jax.jit
def _both(q, k, v, mask, bm):
  f = lambda m: lambda q, k, v: jnp.sum(jnp.sin(layers.attention(q, k, v, m)))
  return [(jax.value_and_grad(f(m), argnums=(0, 1, 2))(q, k, v)) for m in (mask, bm)]


def test_blocked_equals_dense_on_packed_masks_and_falls_back_exactly():
  cfg, _ = helpers.tiny()
  mask = _packed_mask(cfg)
  t = mask.shape[-1]
  q, k, v = _qkv(t)
  need = np.pad(mask, ((0, 0), (0, -t % 16), (0, -t % 16))).reshape(2, -(-t // 16), 16, -(-t // 16), 16).any((2, 4))
  kmax = int(need.sum(-1).max())
  assert kmax < need.shape[-1] // 2          # sparse enough to be worth it
  for keep, ok in ((kmax, True), (kmax - 1, False)):
    bm = layers.block_mask(jnp.asarray(mask), 16, keep)
    assert bool(bm.ok) == ok and bm.idx.shape == (2, need.shape[1], keep)
    (vd, gd), (vb, gb) = _both(q, k, v, jnp.asarray(mask), bm)
    np.testing.assert_allclose(vb, vd, rtol=1e-5)
    for a, b in zip(gb, gd):
      np.testing.assert_allclose(a, b, atol=2e-5)
  # the kept blocks: every needed one, in key order, first
  bm = layers.block_mask(jnp.asarray(mask), 16, kmax)
  idx = np.asarray(bm.idx)
  for r in range(2):
    for i in range(need.shape[1]):
      want = np.nonzero(need[r, i])[0]
      np.testing.assert_array_equal(idx[r, i, :len(want)], want)
  # a row with no allowed key (padding) gives zeros, as the dense path does
  out = layers.attention(q, k, v, bm)
  pad_rows = ~mask.any(-1)
  assert pad_rows.any() and float(jnp.abs(out[jnp.asarray(pad_rows)]).max()) == 0.0


def test_block_mask_checks_and_switch():
  mask = jnp.asarray(np.tril(np.ones((10, 10), bool)))
  with pytest.raises(ValueError, match='block must be >= 1, got 0'):
    layers.block_mask(mask, 0)
  q, k, v = _qkv(10)
  bm = layers.block_mask(mask, 4)                        # [T,S] accepted, all blocks kept
  assert bm.dense.shape == (1, 10, 10) and bm.idx.shape == (1, 3, 3) and bool(bm.ok)
  np.testing.assert_allclose(layers.attention(q, k, v, bm), layers.attention(q, k, v, mask), atol=1e-6)
  with pytest.raises(ValueError, match=r'BlockMask of a \[10,10\] mask used for T=6 queries and S=6 keys'):
    layers.attention(q[:, :6], k[:, :6], v[:, :6], bm)
  cfg = get_config('tiny')
  assert cfg.packed_attention == 'auto' and cfg.packed_block == 32
  assert config.override(cfg, ['packed_attention=blocked', 'packed_block=128']).packed_block == 128
  with pytest.raises(ValueError, match=r"packed_attention='sparse' unknown"):
    config.override(cfg, ['packed_attention=sparse'])
  for bad in ('12', '0', 'big', 12, 4, 12.0, True):
    with pytest.raises(ValueError, match=f"packed_block={bad!r}: expected a multiple of 8, at least 8"):
      config.check_packed_block(bad)
  with pytest.raises(ValueError, match="packed_block=12: expected a multiple of 8"):
    dataclasses.replace(cfg, packed_block=12)
  assert config.check_packed_block('64') == 64 == config.check_packed_block(64)


def test_packed_attention_kind_per_backend(monkeypatch):
  """'auto' is the gather on CPU and the Pallas kernels on one GPU (dense where they cannot take
  the block, head dim or dtype, on several GPUs and on other backends); a named choice is kept."""
  cfg = get_config('tiny')
  assert get_config('small').packed_block == 128 and get_config('base').packed_block == 32
  for backend, want in (('cpu', 'blocked'), ('gpu', 'pallas'), ('tpu', 'dense')):
    monkeypatch.setattr(model.jax, 'default_backend', lambda b=backend: b)
    assert model.packed_attention_kind(cfg) == want
    for named in ('dense', 'blocked', 'pallas'):
      assert model.packed_attention_kind(dataclasses.replace(cfg, packed_attention=named)) == named
  monkeypatch.setattr(model.jax, 'default_backend', lambda: 'gpu')
  assert model.packed_attention_kind(dataclasses.replace(cfg, packed_block=24)) == 'dense'   # Triton: 16..128, pow2
  assert model.packed_attention_plan(dataclasses.replace(cfg, packed_block=24), 4096, 16) is None
  assert model.packed_attention_plan(cfg, 4096, 16) is not None
  monkeypatch.setattr(model.jax, 'device_count', lambda: 8)   # several GPUs: cuDNN, which partitions
  assert model.packed_attention_kind(cfg) == 'dense'
  assert model.packed_attention_kind(dataclasses.replace(cfg, packed_attention='pallas')) == 'pallas'


def _needed_key_blocks(mask, block):
  """Most key blocks any query block of a bool mask [B,T,S] needs (numpy)."""
  b, t, s = mask.shape
  m = np.pad(mask, ((0, 0), (0, -t % block), (0, -s % block)))
  return int(m.reshape(b, m.shape[1] // block, block, m.shape[2] // block, block).any((2, 4)).sum(-1).max())


def test_key_blocks_capped_by_the_frames_and_hold_real_packs():
  """K with the batch's frame count: never above the frame-free bound, smaller where the
  trajectory is shorter than two windows, and still enough for every query block of real
  packed masks (no dense fallback) at blocks of 16 to 128."""
  cfg, _ = helpers.tiny()
  tok = helpers.tokenizer()
  tp = sequence.Template.build(tok, cfg)
  ins = tok.encode_instruction(helpers.TEXTS[0], cfg.max_instruction_len)
  for block in (16, 32, 64, 128):
    free = model.packed_key_blocks(cfg, block)
    assert model.packed_key_blocks(cfg, block, 10 * cfg.history_capacity) == free
    assert model.packed_key_blocks(cfg, block, 2) <= free
  assert model.packed_key_blocks(cfg, 16, 2) < model.packed_key_blocks(cfg, 16)
  for frames in (6, 2 * cfg.history_capacity + 5):
    br = [(int(t), tp.nav_prompt(ins[:5 + int(t) % 7]), actions.answer_ids(tok, actions.action_from_index(int(t) % 10)))
          for t in np.linspace(0, frames - 1, 7).astype(int)]
    meta = sequence.stack([sequence.pack_trajectory(tp, br)])
    mask = np.asarray(sequence.attention_mask(meta, meta, cfg.history_capacity))
    for block in (16, 32, 64, 128):
      assert _needed_key_blocks(mask, block) <= model.packed_key_blocks(cfg, block, frames), (frames, block)
  # the same count as block_mask's own check
  kb = model.packed_key_blocks(cfg, 16, frames)
  assert bool(layers.block_mask(jnp.asarray(mask), 16, kb).ok)
  assert not bool(layers.block_mask(jnp.asarray(mask), 16, _needed_key_blocks(mask, 16) - 1).ok)


def test_packed_forward_blocked_equals_dense():
  """The training forward is the same with either switch (gradients: the attention-level
  test above); the tiny config's key-block budget holds this packed batch (no fallback)."""
  cfg, params = helpers.tiny()
  f = 10
  tp, br, meta, hist, cur = helpers.tiny_packed_episode(cfg, params, f)
  mask = sequence.attention_mask(meta, meta, cfg.history_capacity)
  cfg = dataclasses.replace(cfg, packed_attention='blocked')
  block, kb = model.packed_attention_plan(cfg, mask.shape[-1], f)
  assert block == cfg.packed_block == 32 and kb == model.packed_key_blocks(cfg, block, f)
  assert kb < mask.shape[-1] // block                        # long enough for blocks to be skipped
  assert bool(layers.block_mask(mask, block, kb).ok)
  short = sequence.stack([sequence.pack_trajectory(tp, br[:1])])   # one branch: K covers it all
  assert model.packed_attention_plan(cfg, short.ids.shape[-1], 1) is None
  got = {}
  for impl in ('dense', 'blocked'):
    icfg = dataclasses.replace(cfg, packed_attention=impl)
    fwd = lambda h, c: model.forward_sequence(params, icfg, meta, h, c)[0]
    got[impl] = jax.jit(fwd)(hist, cur)
    # wired: the blocked forward holds the lax.cond of blocked-or-dense, one per LLM layer
    assert str(jax.make_jaxpr(fwd)(hist, cur)).count(' cond[') == (cfg.llm.depth if impl == 'blocked' else 0)
  # a sequence that K blocks cover whole stays dense: the blocks would skip nothing
  h1, c1 = hist[:, :1], cur[:, :1]
  assert ' cond[' not in str(jax.make_jaxpr(lambda h, c: model.forward_sequence(params, cfg, short, h, c)[0])(h1, c1))
  real = np.asarray(meta.kind) != sequence.PAD
  np.testing.assert_allclose(np.asarray(got['blocked'])[real], np.asarray(got['dense'])[real], atol=2e-5)
