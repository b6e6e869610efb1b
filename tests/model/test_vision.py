"""ViT: parity with transformers' InstructBlipVisionModel, normalisation, jit, errors, full-size count."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from transformers import InstructBlipVisionConfig, InstructBlipVisionModel

from navid_jax import vision, weights
from navid_jax.config import PRESETS, VisionConfig

CFG = VisionConfig(image_size=32, patch_size=8, width=48, depth=3, heads=4, mlp_dim=96)


def hf_vision(cfg: VisionConfig, seed: int = 0) -> InstructBlipVisionModel:
  """A tiny random HF tower; every tensor (biases, norms, k bias too) drawn at random."""
  torch.manual_seed(seed)
  hf_cfg = InstructBlipVisionConfig(
      hidden_size=cfg.width, intermediate_size=cfg.mlp_dim, num_hidden_layers=cfg.depth,
      num_attention_heads=cfg.heads, image_size=cfg.image_size, patch_size=cfg.patch_size,
      layer_norm_eps=cfg.norm_eps, qkv_bias=True, attn_implementation='eager')
  model = InstructBlipVisionModel(hf_cfg).eval()
  with torch.no_grad():
    for name, p in model.named_parameters():
      if name.endswith('norm1.weight') or name.endswith('norm2.weight') or 'post_layernorm.weight' in name:
        p.copy_(1.0 + 0.1 * torch.randn_like(p))
      else:
        p.copy_(0.2 * torch.randn_like(p))
  return model


def numpy_normalise(img_u8):
  mean = np.array([0.48145466, 0.4578275, 0.40821073], np.float32)
  std = np.array([0.26862954, 0.26130258, 0.27577711], np.float32)
  return (img_u8.astype(np.float32) / 255.0 - mean) / std


@pytest.fixture(autouse=True)
def _full_fp32_matmuls():
  """The fp32 parity tests compare with torch at 1e-4: on a GPU, whose default fp32 matmul is
  TF32, three of them failed (an H200, 2026-12-24). Full precision here; bf16 is unaffected."""
  with jax.default_matmul_precision('highest'):
    yield


@pytest.fixture(scope='module')
def ref():
  model = hf_vision(CFG)
  rng = np.random.default_rng(0)
  img = rng.integers(0, 256, (2, CFG.image_size, CFG.image_size, 3), dtype=np.uint8)
  pix = numpy_normalise(img)
  with torch.no_grad():
    out = model(pixel_values=torch.from_numpy(pix.transpose(0, 3, 1, 2)))
  sd = {f'vision_model.{k}': v for k, v in model.state_dict().items()}
  return img, out.last_hidden_state.numpy(), sd


def test_parity_with_transformers(ref):
  img, want_BTD, sd = ref
  params = weights.params_from_hf_vision(sd, CFG)
  got = np.asarray(vision.encode(params, CFG, img))  # uint8 in: normalised inside
  assert got.shape == (2, CFG.num_patches, CFG.width)
  err = np.abs(got - want_BTD[:, 1:]).max() / np.abs(want_BTD).max()
  assert err < 1e-4, err
  # float [0,1] input normalises the same; tokens() keeps the class token
  got_f = np.asarray(vision.encode(params, CFG, img.astype(np.float32) / 255.0))
  np.testing.assert_allclose(got_f, got, atol=1e-5)
  all_tok = np.asarray(vision.tokens(params, CFG, jnp.asarray(numpy_normalise(img))))
  assert np.abs(all_tok - want_BTD).max() / np.abs(want_BTD).max() < 1e-4


def test_final_norm_split(ref):
  img, _, sd = ref
  params = weights.params_from_hf_vision(sd, CFG)
  raw = vision.encode(params, CFG, img, final_norm=False)
  np.testing.assert_allclose(np.asarray(vision.post_layernorm(params, CFG, raw)),
                             np.asarray(vision.encode(params, CFG, img)), atol=1e-5)


def test_depth_runs_first_blocks(ref):
  """cfg.depth = blocks run: importing 2 of 3 blocks equals HF's hidden state after block 2 + norm."""
  img, _, sd = ref
  cfg2 = VisionConfig(image_size=32, patch_size=8, width=48, depth=2, heads=4, mlp_dim=96)
  params = weights.params_from_hf_vision(sd, cfg2)
  model = hf_vision(CFG)
  with torch.no_grad():
    hs = model(pixel_values=torch.from_numpy(numpy_normalise(img).transpose(0, 3, 1, 2)),
               output_hidden_states=True).hidden_states
    want = model.post_layernorm(hs[2]).numpy()
  got = np.asarray(vision.encode(params, cfg2, img))
  assert np.abs(got - want[:, 1:]).max() / np.abs(want).max() < 1e-4


def test_jit_matches_eager(ref):
  img, _, sd = ref
  params = weights.params_from_hf_vision(sd, CFG)
  eager = vision.encode(params, CFG, img)
  jitted = jax.jit(lambda p, x: vision.encode(p, CFG, x))(params, img)
  np.testing.assert_allclose(np.asarray(jitted), np.asarray(eager), atol=1e-5)


def test_bf16_close(ref):
  img, _, sd = ref
  params = weights.params_from_hf_vision(sd, CFG)
  f32 = np.asarray(vision.encode(params, CFG, img))
  bf = vision.encode(params, CFG, img, jnp.bfloat16)
  assert bf.dtype == jnp.bfloat16
  assert np.abs(np.asarray(bf, np.float32) - f32).max() / np.abs(f32).max() < 0.1


@pytest.mark.parametrize('shape,dtype,match', [
    ((2, 31, 32, 3), np.uint8, r'\[B, 32, 32, 3\].*\(2, 31, 32, 3\)'),
    ((32, 32, 3), np.uint8, r'\(32, 32, 3\)'),
    ((2, 32, 32, 4), np.uint8, r'\(2, 32, 32, 4\)'),
    ((2, 32, 32, 3), np.int32, r'int32'),
    ((2, 32, 32, 3), np.float64, r'float64'),
])
def test_bad_images_raise(shape, dtype, match):
  params = jax.eval_shape(lambda k: vision.init_vision(k, CFG), jax.random.key(0))  # checked before use
  with pytest.raises(ValueError, match=match):
    vision.encode(params, CFG, np.zeros(shape, dtype))


def eva_vit_g_count(depth: int) -> int:
  """EVA ViT-g/14 at 224 px (LAVIS create_eva_vit_g) + BLIP-2 ln_vision, by formula."""
  d, f, p, t = 1408, int(1408 * 4.3637), 14, (224 // 14) ** 2 + 1
  embed = d * 3 * p * p + d + d + t * d            # patch conv + bias, cls, pos
  block = 2 * d + 3 * d * d + 2 * d + d * d + d + 2 * d + d * f + f + f * d + d
  return embed + depth * block + 2 * d            # + ln_vision


def test_navid_7b_vision_param_count():
  cfg = PRESETS['navid_7b'].vision
  assert cfg.depth == 39
  shapes = jax.eval_shape(lambda k: vision.init_vision(k, cfg), jax.random.key(0))
  ours = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes))
  want = eva_vit_g_count(39)
  assert abs(ours - want) / want < 0.01, (ours, want)
  assert ours == want  # in fact exact
  out = jax.eval_shape(lambda p, x: vision.encode(p, cfg, x, jnp.bfloat16), shapes,
                       jax.ShapeDtypeStruct((2, 224, 224, 3), jnp.uint8))
  assert out.shape == (2, 256, 1408) and out.dtype == jnp.bfloat16


def test_scan_unroll_same_params_and_features(ref):
  """vision.scan_unroll changes only how the block loop compiles: the same parameter tree
  and the same features (the HF reference's) whether 1, 2 or all blocks per iteration."""
  img, _, sd = ref
  params = weights.params_from_hf_vision(sd, CFG)
  want = np.asarray(vision.encode(params, CFG, img))
  for u in (2, 3, 8):
    cfg = dataclasses.replace(CFG, scan_unroll=u)
    assert jax.tree_util.tree_structure(vision.init_vision(jax.random.key(0), cfg)) == \
        jax.tree_util.tree_structure(params)
    got = np.asarray(jax.jit(lambda p, x: vision.encode(p, cfg, x))(params, img))
    np.testing.assert_allclose(got, want, atol=1e-5)
  with pytest.raises(ValueError, match='scan_unroll'):
    VisionConfig(scan_unroll=0)


def test_conv_stem_matches_torch_reference():
  """stem='conv': log2(patch) 3x3 stride-2 convs ('SAME': one pixel of zero padding after,
  none before) with exact GELU, a linear map to width, then class token and positions;
  against torch's conv2d on the same weights; the blocks after it run as for 'patch'."""
  import torch.nn.functional as F
  cfg = dataclasses.replace(CFG, stem='conv')
  assert cfg.stem_channels == (16, 16, 24)  # width 48, patch 8: doubling to width/2, >= 16
  params = vision.init_vision(jax.random.key(3), cfg)
  emb = params['embeddings']
  assert 'patch_embedding' not in emb and sorted(k for k in emb if k.startswith('stem')) == \
      ['stem_0', 'stem_1', 'stem_2', 'stem_out']
  rng = np.random.default_rng(1)
  pix = rng.normal(size=(2, 32, 32, 3)).astype(np.float32)
  got = np.asarray(vision._Embeddings(cfg, jnp.float32).apply({'params': emb}, pix))
  x = torch.from_numpy(pix.transpose(0, 3, 1, 2))
  with torch.no_grad():
    for k in range(3):
      w = torch.from_numpy(np.asarray(emb[f'stem_{k}']['kernel']).transpose(3, 2, 0, 1).copy())
      x = F.gelu(F.conv2d(F.pad(x, (0, 1, 0, 1)), w, torch.from_numpy(np.array(emb[f'stem_{k}']['bias'])),
                          stride=2))
    x = x.permute(0, 2, 3, 1).reshape(2, 16, -1).numpy()
  tok = x @ np.asarray(emb['stem_out']['kernel']) + np.asarray(emb['stem_out']['bias'])
  cls = np.broadcast_to(np.asarray(emb['class_embedding']), (2, 1, 48))
  want = np.concatenate([cls, tok], 1) + np.asarray(emb['position_embedding'])
  np.testing.assert_allclose(got, want, atol=1e-5)
  feats = vision.encode(params, cfg, rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8))
  assert feats.shape == (2, cfg.num_patches, cfg.width) and np.isfinite(np.asarray(feats)).all()


def test_conv_stem_config_and_weights_errors(ref):
  with pytest.raises(ValueError, match="stem='cnn'.*'patch' or 'conv'"):
    VisionConfig(stem='cnn')
  with pytest.raises(ValueError, match='power of two.*patch_size=14'):
    VisionConfig(image_size=224, patch_size=14, stem='conv')
  with pytest.raises(weights.WeightError, match="stem='patch'"):
    weights.params_from_hf_vision(ref[2], dataclasses.replace(CFG, stem='conv'))


def test_pad_once_path_matches_reference(ref, monkeypatch):
  """The cuDNN layout (1+P odd: the tokens padded by one row once, every block's attention
  told that only the first 1+P are keys) gives the reference features. On CPU attention runs
  on XLA, where the key length becomes a mask: the padding, the key length and the slice
  are what this checks; the kernel itself is checked on a GPU below."""
  img, want_BTD, sd = ref
  params = weights.params_from_hf_vision(sd, CFG)
  assert (CFG.num_patches + 1) % 2 == 1 and not vision.pad_tokens_once(CFG, jnp.float32)
  monkeypatch.setattr(vision, 'pad_tokens_once', lambda cfg, dtype: True)
  pix = jnp.asarray(numpy_normalise(img))
  got = np.asarray(jax.jit(lambda p, x: vision.tokens(p, CFG, x))(params, pix))
  assert got.shape == (2, CFG.num_patches + 1, CFG.width)
  np.testing.assert_allclose(got, want_BTD, atol=1e-4 * np.abs(want_BTD).max())


@pytest.mark.gpu
def test_pad_once_on_cudnn_matches_xla_forward_and_grads():
  """On a GPU in bf16 with an odd token count, the tower pads once and runs cuDNN with key
  lengths alone; its features and parameter gradients match the XLA path's."""
  from navid_jax import layers
  cfg = VisionConfig(image_size=32, patch_size=8, width=64, depth=3, heads=4, mlp_dim=128)
  params = vision.init_vision(jax.random.key(0), cfg)
  pix = jax.random.normal(jax.random.key(1), (3, 32, 32, 3), jnp.float32)
  loss = lambda p: jnp.sum(jnp.sin(vision.tokens(p, cfg, pix, jnp.bfloat16).astype(jnp.float32)))
  out = {}
  for impl in ('xla', 'cudnn'):
    with layers.attention_choice(impl):
      assert vision.pad_tokens_once(cfg, jnp.bfloat16) == (impl == 'cudnn')
      feats = jax.jit(lambda p: vision.tokens(p, cfg, pix, jnp.bfloat16))(params)
      out[impl] = feats.astype(jnp.float32), jax.jit(jax.grad(loss))(params)
  (f_x, g_x), (f_c, g_c) = out['xla'], out['cudnn']
  assert f_c.shape == (3, cfg.num_patches + 1, cfg.width)
  assert float(jnp.max(jnp.abs(f_c - f_x))) <= 3e-2 * float(jnp.max(jnp.abs(f_x)))
  for gx, gc in zip(jax.tree_util.tree_leaves(g_x), jax.tree_util.tree_leaves(g_c)):
    assert float(jnp.max(jnp.abs(gc - gx))) <= 5e-2 * float(jnp.max(jnp.abs(gx))) + 1e-6
