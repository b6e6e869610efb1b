"""Import of the vision tower (HF and LAVIS layouts) and the Q-Former: same params, clear errors."""
import jax
import numpy as np
import pytest

from navid_jax import weights
from navid_jax.config import QFormerConfig, VisionConfig

CFG = VisionConfig(image_size=32, patch_size=8, width=48, depth=3, heads=4, mlp_dim=96)
QCFG = QFormerConfig(width=32, depth=4, heads=4, mlp_dim=64, num_queries=6, cross_every=2,
                     vocab_size=100, max_text_len=24)


def random_hf_vision_sd(cfg: VisionConfig, depth: int, seed: int = 0, fused_bias: bool = True):
  """HF InstructBLIP vision keys with random values (numpy; no torch needed)."""
  rng = np.random.default_rng(seed)
  r = lambda *s: rng.normal(size=s).astype(np.float32)
  d, f, p, t = cfg.width, cfg.mlp_dim, cfg.patch_size, cfg.num_patches + 1
  sd = {'embeddings.class_embedding': r(1, 1, d), 'embeddings.position_embedding': r(1, t, d),
        'embeddings.patch_embedding.weight': r(d, 3, p, p), 'embeddings.patch_embedding.bias': r(d),
        'post_layernorm.weight': r(d), 'post_layernorm.bias': r(d)}
  for i in range(depth):
    b = f'encoder.layers.{i}.'
    sd.update({b + 'layer_norm1.weight': r(d), b + 'layer_norm1.bias': r(d),
               b + 'layer_norm2.weight': r(d), b + 'layer_norm2.bias': r(d),
               b + 'self_attn.qkv.weight': r(3 * d, d),
               b + 'self_attn.projection.weight': r(d, d), b + 'self_attn.projection.bias': r(d),
               b + 'mlp.fc1.weight': r(f, d), b + 'mlp.fc1.bias': r(f),
               b + 'mlp.fc2.weight': r(d, f), b + 'mlp.fc2.bias': r(d)})
    if fused_bias:
      sd[b + 'self_attn.qkv.bias'] = r(3 * d)
    else:
      sd[b + 'self_attn.q_bias'], sd[b + 'self_attn.v_bias'] = r(d), r(d)
  return sd


HF_TO_LAVIS = [('embeddings.class_embedding', 'cls_token'), ('embeddings.position_embedding', 'pos_embed'),
               ('embeddings.patch_embedding.', 'patch_embed.proj.'), ('encoder.layers.', 'blocks.'),
               ('layer_norm1', 'norm1'), ('layer_norm2', 'norm2'), ('self_attn.projection', 'attn.proj'),
               ('self_attn.q_bias', 'attn.q_bias'), ('self_attn.v_bias', 'attn.v_bias'),
               ('self_attn.qkv', 'attn.qkv')]


def to_lavis(sd_hf):
  """Rename HF vision keys to LAVIS eva_vit.py's; post_layernorm becomes BLIP-2's ln_vision."""
  out = {}
  for k, v in sd_hf.items():
    if k.startswith('post_layernorm'):
      out[k.replace('post_layernorm', 'ln_vision')] = v
      continue
    for a, b in HF_TO_LAVIS:
      k = k.replace(a, b)
    out[k] = v
  return out


def assert_trees_equal(a, b):
  ka = jax.tree_util.tree_flatten_with_path(a)[0]
  kb = jax.tree_util.tree_flatten_with_path(b)[0]
  assert [p for p, _ in ka] == [p for p, _ in kb]
  for (path, x), (_, y) in zip(ka, kb):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=str(path))


def test_lavis_layout_imports_identically():
  sd_hf = random_hf_vision_sd(CFG, CFG.depth, fused_bias=False)
  ours_hf = weights.params_from_hf_vision({f'vision_model.{k}': v for k, v in sd_hf.items()}, CFG)
  sd_lavis = to_lavis(sd_hf)
  assert 'blocks.0.attn.q_bias' in sd_lavis and 'patch_embed.proj.weight' in sd_lavis
  ln = {'weight': sd_lavis.pop('ln_vision.weight'), 'bias': sd_lavis.pop('ln_vision.bias')}
  assert_trees_equal(weights.params_from_lavis_eva(sd_lavis, CFG, ln_vision=ln), ours_hf)
  # a whole BLIP-2 state dict: visual_encoder.* plus a top-level ln_vision
  whole = {f'visual_encoder.{k}': v for k, v in sd_lavis.items()}
  whole.update({'ln_vision.weight': ln['weight'], 'ln_vision.bias': ln['bias']})
  assert_trees_equal(weights.params_from_lavis_eva(whole, CFG), ours_hf)
  # the bare eva_vit_g.pth has no final norm: identity-scaled LayerNorm
  bare = weights.params_from_lavis_eva(sd_lavis, CFG)
  np.testing.assert_array_equal(bare['post_layernorm']['weight'], np.ones(CFG.width))
  np.testing.assert_array_equal(bare['post_layernorm']['bias'], np.zeros(CFG.width))


def test_fused_qkv_bias_keeps_q_and_v():
  sd = random_hf_vision_sd(CFG, CFG.depth, fused_bias=True)
  p = weights.params_from_hf_vision(sd, CFG)
  d, n = CFG.width, CFG.heads
  qkv_b = sd['encoder.layers.1.self_attn.qkv.bias']
  np.testing.assert_array_equal(p['layers']['self_attn']['q_bias'][1].reshape(d), qkv_b[:d])
  np.testing.assert_array_equal(p['layers']['self_attn']['v_bias'][1].reshape(d), qkv_b[2 * d:])
  assert p['layers']['self_attn']['qkv'].shape == (CFG.depth, d, 3, n, d // n)


def test_checkpoint_with_more_blocks_takes_first_depth():
  """eva_vit_g.pth has 40 blocks; NaVid runs 39: extra blocks are ignored, in order."""
  sd = random_hf_vision_sd(CFG, CFG.depth + 1)
  p = weights.params_from_hf_vision(sd, CFG)
  assert p['layers']['mlp']['fc1']['kernel'].shape[0] == CFG.depth
  np.testing.assert_array_equal(p['layers']['mlp']['fc1']['kernel'][2],
                                sd['encoder.layers.2.mlp.fc1.weight'].T)


def test_vision_shape_mismatch_names_key_and_shapes():
  sd = random_hf_vision_sd(CFG, CFG.depth)
  sd['encoder.layers.1.mlp.fc1.weight'] = np.zeros((95, CFG.width), np.float32)
  with pytest.raises(weights.WeightError,
                     match=r"encoder\.layers\.1\.mlp\.fc1\.weight.*expected shape \(48, 96\), found \(48, 95\)"):
    weights.params_from_hf_vision(sd, CFG)
  sd = random_hf_vision_sd(CFG, CFG.depth)
  sd['embeddings.position_embedding'] = np.zeros((1, 10, CFG.width), np.float32)
  with pytest.raises(weights.WeightError, match=r"position_embedding.*\(1, 17, 48\).*\(1, 10, 48\)"):
    weights.params_from_hf_vision(sd, CFG)
  sd = random_hf_vision_sd(CFG, CFG.depth - 1)
  with pytest.raises(weights.WeightError, match=r"missing key 'encoder\.layers\.2\."):
    weights.params_from_hf_vision(sd, CFG)
  with pytest.raises(weights.WeightError, match=r"no key 'cls_token'"):
    weights.params_from_lavis_eva(sd, CFG)


def random_hf_qformer_sd(cfg: QFormerConfig, dv: int, seed: int = 0):
  rng = np.random.default_rng(seed)
  r = lambda *s: rng.normal(size=s).astype(np.float32)
  c, f = cfg.width, cfg.mlp_dim
  sd = {'query_tokens': r(1, cfg.num_queries, c),
        'qformer.embeddings.word_embeddings.weight': r(cfg.vocab_size, c),
        'qformer.embeddings.position_embeddings.weight': r(cfg.max_text_len, c),
        'qformer.embeddings.layernorm.weight': r(c), 'qformer.embeddings.layernorm.bias': r(c)}
  lin = lambda k, o, i: sd.update({k + '.weight': r(o, i), k + '.bias': r(o)})
  for i in range(cfg.depth):
    b = f'qformer.encoder.layer.{i}.'
    kinds = ['attention.'] + (['crossattention.'] if i % cfg.cross_every == 0 else [])
    for a in kinds:
      din = dv if a == 'crossattention.' else c
      lin(b + a + 'attention.query', c, c)
      lin(b + a + 'attention.key', c, din)
      lin(b + a + 'attention.value', c, din)
      lin(b + a + 'output.dense', c, c)
      sd[b + a + 'output.LayerNorm.weight'], sd[b + a + 'output.LayerNorm.bias'] = r(c), r(c)
    for s in ('', '_query'):
      lin(b + f'intermediate{s}.dense', f, c)
      lin(b + f'output{s}.dense', c, f)
      sd[b + f'output{s}.LayerNorm.weight'], sd[b + f'output{s}.LayerNorm.bias'] = r(c), r(c)
  return sd


def test_qformer_import_layout_and_errors():
  sd = random_hf_qformer_sd(QCFG, 40)
  p = weights.params_from_hf_qformer(sd, QCFG)
  n, h = QCFG.heads, QCFG.width // QCFG.heads
  np.testing.assert_array_equal(
      p['layer_2']['crossattention']['key_kernel'],
      sd['qformer.encoder.layer.2.crossattention.attention.key.weight'].T.reshape(40, n, h))
  assert 'crossattention' not in p['layer_1']
  # without the prefix, query tokens passed separately
  bare = {k.removeprefix('qformer.'): v for k, v in sd.items() if k != 'query_tokens'}
  assert_trees_equal(weights.params_from_hf_qformer(bare, QCFG, 40, sd['query_tokens']), p)
  bad = dict(sd)
  bad['qformer.encoder.layer.3.output_query.dense.weight'] = np.zeros((QCFG.width, 63), np.float32)
  with pytest.raises(weights.WeightError,
                     match=r"layer\.3\.output_query\.dense\.weight.*expected shape \(64, 32\), found \(63, 32\)"):
    weights.params_from_hf_qformer(bad, QCFG)
  real_vocab = dataclass_replace(QCFG, vocab_size=101)
  with pytest.raises(weights.WeightError, match=r"word_embeddings.*\(101, 32\).*\(100, 32\)"):
    weights.params_from_hf_qformer(sd, real_vocab)
  with pytest.raises(weights.WeightError, match=r"layer\.2\.crossattention present but cross_every=3"):
    weights.params_from_hf_qformer(sd, dataclass_replace(QCFG, cross_every=3))


def dataclass_replace(cfg, **kw):
  import dataclasses
  return dataclasses.replace(cfg, **kw)
