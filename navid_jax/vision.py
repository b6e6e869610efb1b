"""EVA-CLIP-style ViT patch encoder (BLIP-2's vision tower, EVA ViT-g/14).

Axis legend: B batch, Y/X patch-grid rows/cols, I/J pixel row/col inside a patch,
C colour channels (3), T tokens (class token + patches), P patches (grid^2),
N heads, H head dim, D width, F mlp hidden, L layers (stacked parameters).

Matches transformers' `InstructBlipVisionModel` (and LAVIS `eva_vit.VisionTransformer`):
conv patch embedding (here an einsum over patches), a class token, absolute position
embeddings, `depth` pre-norm blocks (fused qkv with q and v bias, no k bias; exact-erf
GELU MLP), then `post_layernorm` (BLIP-2's `ln_vision`). The blocks are one `nn.scan`
over stacked parameters, so the 39-block tower compiles as one block.

Parameter tree (fp32; names mirror HF where sensible):
  embeddings/{class_embedding [D], position_embedding [T,D],
              patch_embedding [I,J,C,D], patch_bias [D]}       (stem 'patch')
  embeddings/{class_embedding, position_embedding,
              stem_{k}/{kernel [3,3,Cin,Ck], bias [Ck]}, stem_out/{kernel [Cn,D], bias [D]}}
                                                                (stem 'conv', k < log2 patch)
  layers/{layer_norm1, layer_norm2}/{weight, bias} [L,D]
  layers/self_attn/{qkv [L,D,3,N,H], q_bias [L,N,H], v_bias [L,N,H],
                    proj_kernel [L,N,H,D], proj_bias [L,D]}
  layers/mlp/{fc1/{kernel [L,D,F], bias [L,F]}, fc2/{kernel [L,F,D], bias [L,D]}}
  post_layernorm/{weight, bias} [D]

A k bias, which the HF layout stores inside `qkv.bias`, is dropped on import: it adds
q.b_k to every logit of a query row, and softmax is invariant to that.
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from navid_jax.config import VisionConfig
from navid_jax.layers import GeluMLP, LayerNorm, attention, attention_impl

Dtype = Any
Params = dict[str, Any]

# OpenAI CLIP normalisation, used by EVA-CLIP / BLIP-2 / LLaMA-VID / NaVid image processors.
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
_IMAGE_DTYPES = ('uint8', 'float32', 'bfloat16', 'float16')


class _Attention(nn.Module):
  """Fused-qkv self-attention over all tokens (no mask: every image token sees every other).
  `kv_len` (static): only the first kv_len tokens are keys (the rest are padding rows)."""
  cfg: VisionConfig
  dtype: Dtype
  kv_len: int | None = None

  @nn.compact
  def __call__(self, x_BTD):
    d, n = self.cfg.width, self.cfg.heads
    h = d // n
    init = nn.initializers.normal(0.02)
    qkv = self.param('qkv', init, (d, 3, n, h), jnp.float32)
    q_bias = self.param('q_bias', nn.initializers.zeros, (n, h), jnp.float32)
    v_bias = self.param('v_bias', nn.initializers.zeros, (n, h), jnp.float32)
    proj_kernel = self.param('proj_kernel', init, (n, h, d), jnp.float32)
    proj_bias = self.param('proj_bias', nn.initializers.zeros, (d,), jnp.float32)
    dt = self.dtype
    q_BTNH, k_BTNH, v_BTNH = jnp.einsum('BTD,DCNH->CBTNH', x_BTD.astype(dt), qkv.astype(dt))
    q_BTNH = q_BTNH + q_bias.astype(dt)
    v_BTNH = v_BTNH + v_bias.astype(dt)
    kv_len_B = None if self.kv_len is None else jnp.full((x_BTD.shape[0],), self.kv_len, jnp.int32)
    o_BTNH = attention(q_BTNH, k_BTNH, v_BTNH, None, h ** -0.5, kv_len_B=kv_len_B)
    return jnp.einsum('BTNH,NHD->BTD', o_BTNH, proj_kernel.astype(dt)) + proj_bias.astype(dt)


class _Block(nn.Module):
  """Pre-norm block: x + attn(ln1(x)); x + mlp(ln2(x)). Signature fits `nn.scan`."""
  cfg: VisionConfig
  dtype: Dtype
  kv_len: int | None = None

  @nn.compact
  def __call__(self, x_BTD, _=None):
    cfg = self.cfg
    y = LayerNorm(cfg.norm_eps, self.dtype, name='layer_norm1')(x_BTD)
    x_BTD = x_BTD + _Attention(cfg, self.dtype, self.kv_len, name='self_attn')(y)
    y = LayerNorm(cfg.norm_eps, self.dtype, name='layer_norm2')(x_BTD)
    x_BTD = x_BTD + GeluMLP(cfg.mlp_dim, dtype=self.dtype, name='mlp')(y)
    return x_BTD, None


class _Embeddings(nn.Module):
  cfg: VisionConfig
  dtype: Dtype

  @nn.compact
  def __call__(self, pixels_BHWC):
    cfg = self.cfg
    p, g, d = cfg.patch_size, cfg.grid, cfg.width
    init = nn.initializers.normal(0.02)
    cls_D = self.param('class_embedding', init, (d,), jnp.float32)
    pos_TD = self.param('position_embedding', init, (cfg.num_patches + 1, d), jnp.float32)
    b = pixels_BHWC.shape[0]
    if cfg.stem == 'conv':
      x = pixels_BHWC.astype(self.dtype)
      for k, ch in enumerate(cfg.stem_channels):  # each halves H and W: S -> S / patch = grid
        x = nn.gelu(nn.Conv(ch, (3, 3), strides=(2, 2), padding='SAME', dtype=self.dtype,
                            param_dtype=jnp.float32, name=f'stem_{k}')(x), approximate=False)
      x_BPD = nn.Dense(d, dtype=self.dtype, param_dtype=jnp.float32, name='stem_out')(x.reshape(b, g * g, -1))
    else:
      kernel_IJCD = self.param('patch_embedding', init, (p, p, 3, d), jnp.float32)
      bias_D = self.param('patch_bias', nn.initializers.zeros, (d,), jnp.float32)
      x_BYIXJC = pixels_BHWC.reshape(b, g, p, g, p, 3).astype(self.dtype)
      x_BYXD = jnp.einsum('BYIXJC,IJCD->BYXD', x_BYIXJC, kernel_IJCD.astype(self.dtype))
      x_BPD = x_BYXD.reshape(b, g * g, d) + bias_D.astype(self.dtype)
    cls_B1D = jnp.broadcast_to(cls_D.astype(self.dtype), (b, 1, d))
    return jnp.concatenate([cls_B1D, x_BPD], axis=1) + pos_TD.astype(self.dtype)


class VisionTransformer(nn.Module):
  """pixels [B,H,W,3] (already normalised) -> tokens [B,1+P,D] (class token first).

  Runs `cfg.depth` blocks; `final_norm` applies `post_layernorm` (ln_vision) at the end.
  Where attention runs on cuDNN and 1+P is odd (ViT-g/14 at 224 px: 257), the tokens are
  padded by one row once, before the blocks, and every block's attention is told that only
  the first 1+P are keys (cuDNN's key sequence length): each block then calls cuDNN on even
  lengths as they are, where `layers.attention` would pad q, k and v, build a mask and
  slice the output in every block. The pad row never reaches a real row (it is no key;
  norms and MLPs are per token) and is sliced off after the blocks.
  """
  cfg: VisionConfig
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, pixels_BHWC, final_norm: bool = True):
    cfg = self.cfg
    x_BTD = _Embeddings(cfg, self.dtype, name='embeddings')(pixels_BHWC)
    t = x_BTD.shape[1]
    pad = pad_tokens_once(cfg, self.dtype)
    if pad:
      x_BTD = jnp.pad(x_BTD, ((0, 0), (0, 1), (0, 0)))
    blocks = nn.scan(_Block, variable_axes={'params': 0}, split_rngs={'params': True},
                     length=cfg.depth, unroll=min(cfg.scan_unroll, cfg.depth))
    x_BTD, _ = blocks(cfg, self.dtype, t if pad else None, name='layers')(x_BTD)
    if pad:
      x_BTD = x_BTD[:, :t]
    ln = LayerNorm(cfg.norm_eps, self.dtype, name='post_layernorm')
    y_BTD = ln(x_BTD)  # always called so that init creates its parameters
    return y_BTD if final_norm else x_BTD


def pad_tokens_once(cfg: VisionConfig, dtype: Dtype) -> bool:
  """Whether the tower pads its 1+P tokens to an even count once (see VisionTransformer):
  where 1+P is odd and this dtype's attention would run on cuDNN (read at trace time)."""
  t = cfg.num_patches + 1
  probe = jax.ShapeDtypeStruct((1, t, cfg.heads, cfg.width // cfg.heads), jnp.dtype(dtype))
  return t % 2 == 1 and attention_impl(probe, probe, probe) == 'cudnn'


def normalize_images(images_BHW3: jax.Array) -> jax.Array:
  """Raw images, uint8 in [0,255] or float in [0,1] -> CLIP-normalised fp32 pixels."""
  x = jnp.asarray(images_BHW3)
  x = x.astype(jnp.float32) / 255.0 if x.dtype == jnp.uint8 else x.astype(jnp.float32)
  mean = jnp.asarray(CLIP_MEAN, jnp.float32)
  std = jnp.asarray(CLIP_STD, jnp.float32)
  return (x - mean) / std


def check_images(images_BHW3: Any, cfg: VisionConfig) -> None:
  """Raise ValueError naming the bad shape/dtype unless images are [B,S,S,3] of a known dtype."""
  shape = tuple(np.shape(images_BHW3))
  s = cfg.image_size
  if len(shape) != 4 or shape[1:] != (s, s, 3):
    raise ValueError(f'images must have shape [B, {s}, {s}, 3] (B, H, W, RGB), got {shape}')
  dt = jnp.dtype(images_BHW3.dtype if hasattr(images_BHW3, 'dtype') else np.asarray(images_BHW3).dtype).name
  if dt not in _IMAGE_DTYPES:
    raise ValueError(f'images must be uint8 in [0,255] or float in [0,1] '
                     f'(one of {_IMAGE_DTYPES}), got dtype {dt}')


def init_vision(key: jax.Array, cfg: VisionConfig) -> Params:
  """Random fp32 parameters of the vision tower (the tree documented at the top)."""
  pixels = jnp.zeros((1, cfg.image_size, cfg.image_size, 3), jnp.float32)
  return VisionTransformer(cfg).init(key, pixels)['params']


def tokens(params: Params, cfg: VisionConfig, pixels_BHW3: jax.Array, dtype: Dtype = jnp.float32,
           final_norm: bool = True) -> jax.Array:
  """Already-normalised pixels [B,S,S,3] -> all tokens [B,1+P,D] (class token first)."""
  return VisionTransformer(cfg, jnp.dtype(dtype)).apply({'params': params}, pixels_BHW3, final_norm)


def encode(params: Params, cfg: VisionConfig, images_BHW3: jax.Array, dtype: Dtype = jnp.float32,
           *, final_norm: bool = True, normalize: bool = True) -> jax.Array:
  """Raw frames -> patch features [B,P,D] in `dtype`, P = grid^2 in row-major order.

  images: uint8 [B,S,S,3] in [0,255] or float [B,S,S,3] in [0,1]; with `normalize`
  (default) both are CLIP-normalised here; `normalize=False` takes pixels that already are.
  Features are those after the `cfg.depth` blocks (NaVid: 39, i.e. EVA ViT-g without its
  40th block) and, with `final_norm` (default), after `post_layernorm` (BLIP-2's
  ln_vision); the class token is dropped. Note LLaMA-VID/NaVid pool the un-normed
  features and apply ln_vision only on the Q-Former's input: `final_norm=False` and
  `post_layernorm(params, cfg, x)` give that split.
  """
  check_images(images_BHW3, cfg)
  pixels = normalize_images(images_BHW3) if normalize else jnp.asarray(images_BHW3, jnp.float32)
  return tokens(params, cfg, pixels, dtype, final_norm)[:, 1:]


def post_layernorm(params: Params, cfg: VisionConfig, x_BND: jax.Array,
                   dtype: Dtype = jnp.float32) -> jax.Array:
  """Apply the tower's final norm (ln_vision) to features computed with `final_norm=False`."""
  return LayerNorm(cfg.norm_eps, jnp.dtype(dtype)).apply({'params': params['post_layernorm']}, x_BND)
