"""BERT-style Q-Former (InstructBLIP layout) and the instruction-queried context token.

Axis legend: B batch, M queries, L text tokens, T = M + L self-attention tokens,
S key tokens, P patches, N heads, H head dim, C Q-Former width, E vision width (Dv),
D LLM width, F mlp hidden, V vocab.

Q-Former (matches transformers' `InstructBlipQFormerModel`): learned query tokens
[M,C] and the instruction's word + absolute position embeddings are concatenated and
layer-normed; each post-LN BERT layer runs self-attention over all T tokens (text
padding masked as keys), then, in layers i with i % cross_every == 0, the M query
positions cross-attend to the patches; queries and text have separate FFNs
(`ffn_query` = HF intermediate_query/output_query, `ffn` = intermediate/output).

Parameter tree (fp32):
  query_tokens [M,C]
  embeddings/{word_embeddings [V,C], position_embeddings [max_text_len,C], layernorm/{weight,bias}}
  layer_{i}/attention/{query_kernel [C,N,H], query_bias [N,H], key_*, value_*,
                       out_kernel [N,H,C], out_bias [C], LayerNorm/{weight,bias}}
  layer_{i}/crossattention/... (same; key/value kernels [E,N,H]) when i % cross_every == 0
  layer_{i}/{ffn, ffn_query}/{intermediate/{kernel [C,F], bias}, output/{kernel [F,C], bias},
                              LayerNorm}

Context token (paper eq. 2, LLaMA-VID's computation): see `context_token`.
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from navid_jax.config import QFormerConfig
from navid_jax.layers import LayerNorm, attention, dense

Dtype = Any
Params = dict[str, Any]


class _BertAttention(nn.Module):
  """Multi-head attention + post-LN residual: LN(x + out(attn(q(x), k(y), v(y))))."""
  cfg: QFormerConfig
  dtype: Dtype

  @nn.compact
  def __call__(self, x_BTC, y_BSE, mask_BTS):
    c, n = self.cfg.width, self.cfg.heads
    h, e, dt = c // n, y_BSE.shape[-1], self.dtype
    init, zeros = nn.initializers.normal(0.02), nn.initializers.zeros

    def proj(name, x, din):
      w = self.param(f'{name}_kernel', init, (din, n, h), jnp.float32)
      b = self.param(f'{name}_bias', zeros, (n, h), jnp.float32)
      return jnp.einsum('BTC,CNH->BTNH', x.astype(dt), w.astype(dt)) + b.astype(dt)

    q_BTNH = proj('query', x_BTC, c)
    k_BSNH = proj('key', y_BSE, e)
    v_BSNH = proj('value', y_BSE, e)
    o_BTNH = attention(q_BTNH, k_BSNH, v_BSNH, mask_BTS, h ** -0.5)
    w_o = self.param('out_kernel', init, (n, h, c), jnp.float32)
    b_o = self.param('out_bias', zeros, (c,), jnp.float32)
    o_BTC = jnp.einsum('BTNH,NHC->BTC', o_BTNH, w_o.astype(dt)) + b_o.astype(dt)
    return LayerNorm(self.cfg.norm_eps, dt, name='LayerNorm')(o_BTC + x_BTC.astype(dt))


class _BertFFN(nn.Module):
  """LN(x + output(gelu(intermediate(x)))), exact-erf GELU as BERT."""
  cfg: QFormerConfig
  dtype: Dtype

  @nn.compact
  def __call__(self, x_BTC):
    cfg = self.cfg
    y_BTF = nn.gelu(dense(cfg.mlp_dim, 'intermediate', True, self.dtype)(x_BTC), approximate=False)
    y_BTC = dense(cfg.width, 'output', True, self.dtype)(y_BTF)
    return LayerNorm(cfg.norm_eps, self.dtype, name='LayerNorm')(y_BTC + x_BTC)


class _Layer(nn.Module):
  cfg: QFormerConfig
  has_cross: bool
  dtype: Dtype

  @nn.compact
  def __call__(self, x_BTC, mask_BTS, patches_BPE):
    m = self.cfg.num_queries
    a_BTC = _BertAttention(self.cfg, self.dtype, name='attention')(x_BTC, x_BTC, mask_BTS)
    q_BMC = a_BTC[:, :m]
    if self.has_cross:  # every patch is valid: no cross-attention mask
      q_BMC = _BertAttention(self.cfg, self.dtype, name='crossattention')(q_BMC, patches_BPE, None)
    q_BMC = _BertFFN(self.cfg, self.dtype, name='ffn_query')(q_BMC)
    if a_BTC.shape[1] == m:
      return q_BMC
    t_BLC = _BertFFN(self.cfg, self.dtype, name='ffn')(a_BTC[:, m:])
    return jnp.concatenate([q_BMC, t_BLC], axis=1)


class QFormer(nn.Module):
  """(patches [B,P,E], text ids [B,L], text mask [B,L]) -> query outputs [B,M,C]."""
  cfg: QFormerConfig
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, patches_BPE, text_ids_BL, text_mask_BL):
    cfg, dt = self.cfg, self.dtype
    b, l = text_ids_BL.shape
    init = nn.initializers.normal(0.02)
    query_MC = self.param('query_tokens', init, (cfg.num_queries, cfg.width), jnp.float32)
    x_BTC = _Embeddings(cfg, dt, name='embeddings')(query_MC, text_ids_BL)
    keys_BT = jnp.concatenate([jnp.ones((b, cfg.num_queries), bool),
                               jnp.asarray(text_mask_BL).astype(bool)], axis=1)
    t = cfg.num_queries + l
    mask_BTS = jnp.broadcast_to(keys_BT[:, None, :], (b, t, t))
    for i in range(cfg.depth):
      x_BTC = _Layer(cfg, i % cfg.cross_every == 0, dt, name=f'layer_{i}')(x_BTC, mask_BTS, patches_BPE)
    return x_BTC[:, :cfg.num_queries]


class _Embeddings(nn.Module):
  cfg: QFormerConfig
  dtype: Dtype

  @nn.compact
  def __call__(self, query_MC, text_ids_BL):
    cfg = self.cfg
    b, l = text_ids_BL.shape
    init = nn.initializers.normal(0.02)
    word_VC = self.param('word_embeddings', init, (cfg.vocab_size, cfg.width), jnp.float32)
    pos_LC = self.param('position_embeddings', init, (cfg.max_text_len, cfg.width), jnp.float32)
    text_BLC = jnp.take(word_VC, text_ids_BL, axis=0) + pos_LC[:l]  # positions 0..L-1, text only
    x_BTC = jnp.concatenate([jnp.broadcast_to(query_MC, (b,) + query_MC.shape), text_BLC], axis=1)
    return LayerNorm(cfg.norm_eps, self.dtype, name='layernorm')(x_BTC)


class ContextToken(nn.Module):
  """Paper eq. 2 in LLaMA-VID's form; see `context_token`."""
  llm_width: int
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, queries_BMC, patches_BPE):
    e, dt = patches_BPE.shape[-1], self.dtype
    patches_BPE = patches_BPE.astype(dt)
    q_BME = dense(e, 'query_proj', True, dt)(queries_BMC)
    k_BPE = dense(e, 'key_proj', True, dt)(patches_BPE)
    logits_BMP = jnp.einsum('BME,BPE->BMP', q_BME, k_BPE,
                            preferred_element_type=jnp.float32) / np.sqrt(e)
    attn_BMP = jax.nn.softmax(logits_BMP, axis=-1)
    ctx_BE = jnp.einsum('BMP,BPE->BE', attn_BMP.astype(dt), patches_BPE) / queries_BMC.shape[1]
    return dense(self.llm_width, 'val_proj', True, dt)(ctx_BE)


def _check_inputs(cfg: QFormerConfig, patches_BPE, text_ids_BL, text_mask_BL, vision_width=None):
  ps, ts, ms = np.shape(patches_BPE), np.shape(text_ids_BL), np.shape(text_mask_BL)
  if len(ps) != 3:
    raise ValueError(f'patches must be [B,P,Dv], got shape {ps}')
  if vision_width is not None and ps[-1] != vision_width:
    raise ValueError(f'patches width {ps[-1]} does not match the Q-Former cross-attention '
                     f'input width {vision_width} (patches shape {ps})')
  if len(ts) != 2 or ts[0] != ps[0]:
    raise ValueError(f'text_ids must be [B,L] with B={ps[0]} (patches batch), got shape {ts}')
  if ms != ts:
    raise ValueError(f'text_mask shape {ms} must equal text_ids shape {ts}')
  if ts[1] > cfg.max_text_len:
    raise ValueError(f'instruction length {ts[1]} exceeds max_text_len {cfg.max_text_len}')
  if not isinstance(text_ids_BL, jax.core.Tracer):  # concrete ids: check their range
    ids = np.asarray(text_ids_BL)
    if ids.size and (ids.min() < 0 or ids.max() >= cfg.vocab_size):
      raise ValueError(f'text_ids must lie in [0, {cfg.vocab_size}), got min {ids.min()} max {ids.max()}')


def init_qformer(key: jax.Array, cfg: QFormerConfig, vision_width: int) -> Params:
  """Random fp32 Q-Former parameters (tree at the top); cross-attention takes width `vision_width`."""
  patches = jnp.zeros((1, 1, vision_width), jnp.float32)
  ids = jnp.zeros((1, 1), jnp.int32)
  return QFormer(cfg).init(key, patches, ids, jnp.ones((1, 1), bool))['params']


def qformer(params: Params, cfg: QFormerConfig, patches_BPDv: jax.Array, text_ids_BL: jax.Array,
            text_mask_BL: jax.Array, dtype: Dtype = jnp.float32) -> jax.Array:
  """Instruction-aware queries [B,M,C] in `dtype`.

  patches [B,P,Dv] (every patch valid), text_ids int [B,L] (< cfg.vocab_size, L <=
  cfg.max_text_len), text_mask bool/int [B,L] (1 = real token; padding is masked as keys).
  """
  cross = params.get('layer_0', {}).get('crossattention', {}).get('key_kernel')
  _check_inputs(cfg, patches_BPDv, text_ids_BL, text_mask_BL,
                None if cross is None else np.shape(cross)[0])
  return QFormer(cfg, jnp.dtype(dtype)).apply({'params': params}, patches_BPDv,
                                              jnp.asarray(text_ids_BL), text_mask_BL)


def init_context_token(key: jax.Array, qformer_width: int, vision_width: int, llm_width: int) -> Params:
  """Random fp32 parameters {query_proj: [C,E], key_proj: [E,E], val_proj: [E,D]} (+ biases)."""
  q = jnp.zeros((1, 1, qformer_width), jnp.float32)
  x = jnp.zeros((1, 1, vision_width), jnp.float32)
  return ContextToken(llm_width).init(key, q, x)['params']


def context_token(params: Params, queries_BMC: jax.Array, patches_BPDv: jax.Array,
                  llm_width: int, dtype: Dtype = jnp.float32) -> jax.Array:
  """The instruction-queried token of one frame, [B,D] (D = llm_width), in `dtype`.

  q = query_proj(queries) [B,M,Dv]; k = key_proj(patches) [B,P,Dv];
  ctx = mean_m softmax_p(q k^T / sqrt(Dv)) @ patches  [B,Dv]; return val_proj(ctx) [B,D].
  The softmax runs in fp32. NaVid with `use_context_token=False` never calls this.
  """
  qs, ps = np.shape(queries_BMC), np.shape(patches_BPDv)
  if len(qs) != 3 or len(ps) != 3 or qs[0] != ps[0]:
    raise ValueError(f'queries must be [B,M,C] and patches [B,P,Dv] with equal B, '
                     f'got {qs} and {ps}')
  want = np.shape(params['val_proj']['kernel'])[-1]
  if want != llm_width:
    raise ValueError(f'llm_width {llm_width} does not match val_proj output width {want}')
  return ContextToken(llm_width, jnp.dtype(dtype)).apply({'params': params}, queries_BMC, patches_BPDv)
