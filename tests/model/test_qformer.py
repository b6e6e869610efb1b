"""Q-Former parity with transformers' InstructBlipQFormerModel; context token (eq. 2) vs numpy."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from transformers import InstructBlipQFormerConfig, InstructBlipQFormerModel

from navid_jax import qformer as Q
from navid_jax import weights
from navid_jax.config import PRESETS, QFormerConfig

CFG = QFormerConfig(width=32, depth=4, heads=4, mlp_dim=64, num_queries=6, cross_every=2,
                    vocab_size=100, max_text_len=24)
DV, P, L, B = 40, 16, 9, 2


def hf_qformer(cfg: QFormerConfig, dv: int, seed: int = 0):
  torch.manual_seed(seed)
  hf_cfg = InstructBlipQFormerConfig(
      vocab_size=cfg.vocab_size, hidden_size=cfg.width, num_hidden_layers=cfg.depth,
      num_attention_heads=cfg.heads, intermediate_size=cfg.mlp_dim,
      max_position_embeddings=cfg.max_text_len, layer_norm_eps=cfg.norm_eps,
      cross_attention_frequency=cfg.cross_every, encoder_hidden_size=dv,
      attn_implementation='eager')
  model = InstructBlipQFormerModel(hf_cfg).eval()
  with torch.no_grad():
    for name, p in model.named_parameters():
      if 'LayerNorm.weight' in name or 'layernorm.weight' in name:
        p.copy_(1.0 + 0.1 * torch.randn_like(p))
      else:
        p.copy_(0.2 * torch.randn_like(p))
  query_tokens = 0.5 * torch.randn(1, cfg.num_queries, cfg.width)
  return model, query_tokens


@pytest.fixture(scope='module')
def ref():
  model, qt = hf_qformer(CFG, DV)
  rng = np.random.default_rng(0)
  patches = rng.normal(size=(B, P, DV)).astype(np.float32)
  ids = rng.integers(0, CFG.vocab_size, (B, L)).astype(np.int32)
  mask = np.ones((B, L), np.int32)
  mask[1, 5:] = 0  # second instruction is padded
  full_mask = np.concatenate([np.ones((B, CFG.num_queries), np.int32), mask], axis=1)
  with torch.no_grad():
    out = model(input_ids=torch.from_numpy(ids).long(), attention_mask=torch.from_numpy(full_mask),
                query_embeds=qt.expand(B, -1, -1), encoder_hidden_states=torch.from_numpy(patches))
  want = out.last_hidden_state[:, :CFG.num_queries].numpy()
  sd = {f'qformer.{k}': v for k, v in model.state_dict().items()}
  sd['query_tokens'] = qt
  return sd, patches, ids, mask, want


def test_parity_with_transformers(ref):
  sd, patches, ids, mask, want = ref
  params = weights.params_from_hf_qformer(sd, CFG)
  got = np.asarray(Q.qformer(params, CFG, patches, ids, mask))
  assert got.shape == (B, CFG.num_queries, CFG.width)
  err = np.abs(got - want).max() / np.abs(want).max()
  assert err < 1e-4, err


def test_padding_is_ignored(ref):
  """Changing the ids under the mask leaves the queries unchanged; changing a real id does not."""
  sd, patches, ids, mask, _ = ref
  params = weights.params_from_hf_qformer(sd, CFG)
  base = np.asarray(Q.qformer(params, CFG, patches, ids, mask))
  ids2 = ids.copy()
  ids2[1, 5:] = (ids2[1, 5:] + 7) % CFG.vocab_size
  np.testing.assert_allclose(np.asarray(Q.qformer(params, CFG, patches, ids2, mask)), base, atol=1e-5)
  ids2[1, 0] = (ids2[1, 0] + 7) % CFG.vocab_size
  assert np.abs(np.asarray(Q.qformer(params, CFG, patches, ids2, mask))[1] - base[1]).max() > 1e-3


def test_jit_matches_eager(ref):
  sd, patches, ids, mask, _ = ref
  params = weights.params_from_hf_qformer(sd, CFG)
  eager = Q.qformer(params, CFG, patches, ids, mask)
  jitted = jax.jit(lambda p, x, i, m: Q.qformer(p, CFG, x, i, m))(params, patches, ids, mask)
  np.testing.assert_allclose(np.asarray(jitted), np.asarray(eager), atol=1e-5)


def numpy_context_token(p, q_BMC, x_BPE):
  """Paper eq. 2, LLaMA-VID form, in float64 numpy."""
  lin = lambda x, w: x @ np.asarray(w['kernel'], np.float64) + np.asarray(w['bias'], np.float64)
  q = lin(q_BMC.astype(np.float64), p['query_proj'])
  k = lin(x_BPE.astype(np.float64), p['key_proj'])
  logits = np.einsum('bme,bpe->bmp', q, k) / np.sqrt(x_BPE.shape[-1])
  a = np.exp(logits - logits.max(-1, keepdims=True))
  a /= a.sum(-1, keepdims=True)
  ctx = (a @ x_BPE.astype(np.float64)).mean(axis=1)
  return lin(ctx, p['val_proj'])


def test_context_token_matches_numpy():
  rng = np.random.default_rng(1)
  q = rng.normal(size=(B, CFG.num_queries, CFG.width)).astype(np.float32)
  x = rng.normal(size=(B, P, DV)).astype(np.float32)
  params = Q.init_context_token(jax.random.key(3), CFG.width, DV, 56)
  params = jax.tree.map(lambda a: a * 5.0, params)  # sharper softmax than the 0.02 init
  got = np.asarray(Q.context_token(params, q, x, 56))
  assert got.shape == (B, 56)
  want = numpy_context_token(params, q, x)
  assert np.abs(got - want).max() / np.abs(want).max() < 1e-5
  jitted = jax.jit(lambda p, a, b: Q.context_token(p, a, b, 56))(params, q, x)
  np.testing.assert_allclose(np.asarray(jitted), got, atol=1e-5)


def test_bad_inputs_raise(ref):
  sd, patches, ids, mask, _ = ref
  params = weights.params_from_hf_qformer(sd, CFG)
  with pytest.raises(ValueError, match=r'patches width 41 .* width 40'):
    Q.qformer(params, CFG, np.zeros((B, P, 41), np.float32), ids, mask)
  with pytest.raises(ValueError, match=r'B=2 .* \(3, 9\)'):
    Q.qformer(params, CFG, patches, np.zeros((3, L), np.int32), np.ones((3, L)))
  with pytest.raises(ValueError, match=r'text_mask shape \(2, 8\) .* \(2, 9\)'):
    Q.qformer(params, CFG, patches, ids, mask[:, :8])
  with pytest.raises(ValueError, match=r'length 30 exceeds max_text_len 24'):
    Q.qformer(params, CFG, patches, np.zeros((B, 30), np.int32), np.ones((B, 30)))
  with pytest.raises(ValueError, match=r'\[0, 100\).*max 100'):
    Q.qformer(params, CFG, patches, np.full((B, L), 100, np.int32), mask)
  cp = Q.init_context_token(jax.random.key(0), CFG.width, DV, 56)
  with pytest.raises(ValueError, match=r'llm_width 64 .* 56'):
    Q.context_token(cp, np.zeros((B, 6, CFG.width)), np.zeros((B, P, DV)), 64)


def test_navid_7b_qformer_param_count():
  """Our BERT-base Q-Former vs InstructBLIP's, built on torch's meta device (no memory)."""
  cfg = PRESETS['navid_7b'].qformer
  dv = PRESETS['navid_7b'].vision.width
  shapes = jax.eval_shape(lambda k: Q.init_qformer(k, cfg, dv), jax.random.key(0))
  ours = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes))
  with torch.device('meta'):
    ref_model = InstructBlipQFormerModel(InstructBlipQFormerConfig(encoder_hidden_size=dv))
  want = sum(p.numel() for p in ref_model.parameters()) + cfg.num_queries * cfg.width
  assert abs(ours - want) / want < 0.01, (ours, want)
  assert ours == want
  sds = jax.ShapeDtypeStruct
  out = jax.eval_shape(lambda p, x, i, m: Q.qformer(p, cfg, x, i, m, jnp.bfloat16), shapes,
                       sds((2, 256, dv), jnp.bfloat16), sds((2, 40), jnp.int32), sds((2, 40), jnp.bool_))
  assert out.shape == (2, 32, 768) and out.dtype == jnp.bfloat16
