"""Import of real checkpoints into our parameter trees.

Formats: HF LLaMA/Vicuna (safetensors, HF key layout), the EVA ViT-g and Q-Former of an
HF InstructBLIP/BLIP-2 checkpoint (transformers' key layout), and LAVIS's `eva_vit_g.pth`
key layout (as a dict of numpy arrays; reading the .pth itself needs torch, which we do
not import at run time: convert it once with `torch.load` outside, or pass a dict).

Every tensor is shape-checked; a mismatch names the key, the expected and the found shape.
Torch-style linear weights [out, in] are transposed to Flax kernels [in, out].
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

Params = dict[str, Any]


class WeightError(ValueError):
  pass


def to_numpy(x: Any) -> np.ndarray:
  """numpy view of an array-like (numpy, jax, or a torch tensor via .numpy())."""
  if hasattr(x, 'detach'):  # torch tensor, only in tests
    x = x.detach().float().cpu().numpy()
  return np.asarray(x, dtype=np.float32)


def take(sd: Mapping[str, Any], key: str, shape: tuple[int, ...], transpose: bool = False) -> np.ndarray:
  """sd[key] as fp32 numpy, transposed if asked, checked against `shape` (after transpose)."""
  if key not in sd:
    near = [k for k in sd if k.split('.')[-1] == key.split('.')[-1]][:5]
    raise WeightError(f'missing key {key!r} in checkpoint (expected shape {shape}); similar keys: {near}')
  a = to_numpy(sd[key])
  if transpose:
    a = a.T
  if tuple(a.shape) != tuple(shape):
    raise WeightError(f'key {key!r}: expected shape {tuple(shape)}, found {tuple(a.shape)}'
                      f'{" (after transpose)" if transpose else ""}')
  return a


def check_tree(ours: Params, template: Params, where: str = '') -> None:
  """Raise WeightError unless `ours` has exactly the paths and shapes of `template`."""
  if isinstance(template, Mapping):
    if not isinstance(ours, Mapping):
      raise WeightError(f'{where or "<root>"}: expected a dict of parameters, found {type(ours).__name__}')
    missing, extra = set(template) - set(ours), set(ours) - set(template)
    if missing or extra:
      raise WeightError(f'{where or "<root>"}: missing {sorted(missing)}, unexpected {sorted(extra)}')
    for k in template:
      check_tree(ours[k], template[k], f'{where}/{k}')
  else:
    if tuple(np.shape(ours)) != tuple(np.shape(template)):
      raise WeightError(f'{where}: expected shape {tuple(np.shape(template))}, found {tuple(np.shape(ours))}')


def read_safetensors(paths: str | list[str]) -> dict[str, np.ndarray]:
  """Merge one or more .safetensors files into a dict of numpy arrays (no torch)."""
  from safetensors.numpy import load_file
  out: dict[str, np.ndarray] = {}
  for p in [paths] if isinstance(paths, str) else paths:
    out.update(load_file(p))
  return out


# ---- LLaMA / Vicuna (HF layout) -------------------------------------------------------
# (section owned by the llm author: params_from_hf_llama, load_hf_llama)
# HF's q/k weights are already in rotate-half layout (its conversion script permutes
# Meta's interleaved RoPE once), so with rotate-half RoPE they import without permutation.

_ST_DTYPES = {'F64': 'float64', 'F32': 'float32', 'F16': 'float16', 'BF16': 'bfloat16',
              'I64': 'int64', 'I32': 'int32', 'I16': 'int16', 'I8': 'int8', 'U8': 'uint8',
              'BOOL': 'bool'}


def read_safetensors_mmap(path: str) -> dict[str, np.ndarray]:
  """Memory-mapped numpy views of a .safetensors file; unlike safetensors.numpy this reads
  bf16 (via ml_dtypes) and copies nothing until a tensor is used."""
  import json
  import struct

  import ml_dtypes  # ships with jax
  with open(path, 'rb') as f:
    (n,) = struct.unpack('<Q', f.read(8))
    header = json.loads(f.read(n))
  header.pop('__metadata__', None)
  if not header:
    return {}
  buf = np.memmap(path, dtype=np.uint8, mode='r', offset=8 + n)
  out = {}
  for key, info in header.items():
    if info['dtype'] not in _ST_DTYPES:
      raise WeightError(f'{path}: tensor {key!r} has dtype {info["dtype"]}; '
                        f'expected one of {sorted(_ST_DTYPES)}')
    name = _ST_DTYPES[info['dtype']]
    dt = np.dtype(ml_dtypes.bfloat16) if name == 'bfloat16' else np.dtype(name)
    b, e = info['data_offsets']
    out[key] = buf[b:e].view(dt).reshape(info['shape'])
  return out


def _hf_files(path: str) -> list[str]:
  """A .safetensors file, a sharded index .json, or a directory holding either."""
  import json
  import os
  if os.path.isdir(path):
    for name in ('model.safetensors.index.json', 'model.safetensors'):
      if os.path.exists(os.path.join(path, name)):
        return _hf_files(os.path.join(path, name))
    raise WeightError(f'{path}: no model.safetensors or model.safetensors.index.json in directory')
  if path.endswith('.json'):
    with open(path) as f:
      shards = sorted(set(json.load(f)['weight_map'].values()))
    return [os.path.join(os.path.dirname(path), s) for s in shards]
  if path.endswith('.safetensors'):
    return [path]
  raise WeightError(f'{path}: expected a .safetensors file, an index .json or a directory')


def _vocab_rows(sd: Mapping[str, Any], key: str, v: int, d: int, extend: bool,
                transpose: bool = False) -> np.ndarray:
  """[v, d] table (after transpose); with `extend`, a checkpoint with fewer rows gets the
  missing (special-token) rows set to the mean of its rows, as LLaVA-style code does."""
  if key in sd and extend:
    found = to_numpy(sd[key])
    found = found.T if transpose else found
    if found.ndim == 2 and found.shape[1] == d and found.shape[0] < v:
      mean = found.mean(axis=0, keepdims=True)
      return np.concatenate([found, np.repeat(mean, v - found.shape[0], axis=0)], axis=0)
  return take(sd, key, (v, d), transpose)


def params_from_hf_llama(sd: Mapping[str, Any], cfg: Any, extend_vocab: bool = False) -> Params:
  """HF LlamaForCausalLM state dict (numpy, torch or memory-mapped arrays) -> `llm` params.

  Keys model.embed_tokens.weight [V,D], model.layers.{i}.{self_attn.{q,k,v,o}_proj,
  mlp.{gate,up,down}_proj,input_layernorm,post_attention_layernorm}.weight, model.norm.weight,
  lm_head.weight [V,D] (ignored when cfg.tie_embeddings). `extend_vocab`: allow a checkpoint
  with fewer vocab rows than cfg.vocab_size (e.g. Vicuna's 32000 + our special tokens).
  """
  import jax

  from navid_jax import llm
  layer_ids = {int(k.split('.')[2]) for k in sd if k.startswith('model.layers.')}
  if layer_ids != set(range(cfg.depth)):
    raise WeightError(f'checkpoint has {len(layer_ids)} layers (ids {sorted(layer_ids)[:3]}..'
                      f'{sorted(layer_ids)[-3:]}), expected cfg.depth={cfg.depth}')
  d, f, h = cfg.width, cfg.mlp_dim, cfg.head_dim
  qd, kd = cfg.heads * h, cfg.kv_heads * h
  lin = lambda key, i, o: {'kernel': take(sd, key, (i, o), transpose=True)}  # [out,in] -> [in,out]
  vec = lambda key: {'weight': take(sd, key, (d,))}
  p: Params = {'embed_tokens': {'embedding': _vocab_rows(sd, 'model.embed_tokens.weight',
                                                         cfg.vocab_size, d, extend_vocab)}}
  for i in range(cfg.depth):
    pre = f'model.layers.{i}.'
    p[f'layers_{i}'] = {
        'input_layernorm': vec(pre + 'input_layernorm.weight'),
        'self_attn': {'q_proj': lin(pre + 'self_attn.q_proj.weight', d, qd),
                      'k_proj': lin(pre + 'self_attn.k_proj.weight', d, kd),
                      'v_proj': lin(pre + 'self_attn.v_proj.weight', d, kd),
                      'o_proj': lin(pre + 'self_attn.o_proj.weight', qd, d)},
        'post_attention_layernorm': vec(pre + 'post_attention_layernorm.weight'),
        'mlp': {'gate_proj': lin(pre + 'mlp.gate_proj.weight', d, f),
                'up_proj': lin(pre + 'mlp.up_proj.weight', d, f),
                'down_proj': lin(pre + 'mlp.down_proj.weight', f, d)},
    }
  p['norm'] = vec('model.norm.weight')
  if not cfg.tie_embeddings:
    head_VD = _vocab_rows(sd, 'lm_head.weight', cfg.vocab_size, d, extend_vocab)
    p['lm_head'] = {'kernel': np.ascontiguousarray(head_VD.T)}
  check_tree(p, jax.eval_shape(lambda k: llm.init_params(cfg, k), jax.random.key(0)))
  return p


def load_hf_llama(path: str, cfg: Any, extend_vocab: bool = False) -> Params:
  """Read HF LLaMA safetensors (one file, a sharded index .json, or a directory; fp32, fp16
  or bf16; no torch) into `llm` params (fp32 numpy)."""
  sd: dict[str, np.ndarray] = {}
  for f in _hf_files(path):
    sd.update(read_safetensors_mmap(f))
  return params_from_hf_llama(sd, cfg, extend_vocab)


# ---- EVA ViT-g: HF InstructBLIP/BLIP-2 vision tower, and LAVIS eva_vit_g.pth ------------
# (section owned by the vision author: params_from_hf_vision, params_from_lavis_eva)
# Both layouts map onto the tree documented in navid_jax/vision.py; blocks are stacked on
# a leading axis and only the first cfg.depth are taken (eva_vit_g.pth has 40, NaVid runs 39).

_HF_VIT = dict(cls='embeddings.class_embedding', pos='embeddings.position_embedding',
               patch='embeddings.patch_embedding', block='encoder.layers.{i}.',
               ln1='layer_norm1', ln2='layer_norm2', qkv='self_attn.qkv', q_bias='self_attn.q_bias',
               v_bias='self_attn.v_bias', proj='self_attn.projection', fc1='mlp.fc1', fc2='mlp.fc2')
_LAVIS_VIT = dict(cls='cls_token', pos='pos_embed', patch='patch_embed.proj', block='blocks.{i}.',
                  ln1='norm1', ln2='norm2', qkv='attn.qkv', q_bias='attn.q_bias',
                  v_bias='attn.v_bias', proj='attn.proj', fc1='mlp.fc1', fc2='mlp.fc2')


def _prefixed(sd: Mapping[str, Any], marker: str, prefixes: tuple[str, ...]) -> str:
  """The first prefix p with p + marker in sd (else WeightError naming what was tried)."""
  for p in prefixes:
    if p + marker in sd:
      return p
  raise WeightError(f'no key {marker!r} under any prefix {list(prefixes)}; '
                    f'first keys found: {list(sd)[:5]}')


def _norm(sd, key: str, d: int) -> dict[str, np.ndarray]:
  return {'weight': take(sd, f'{key}.weight', (d,)), 'bias': take(sd, f'{key}.bias', (d,))}


def _linear(sd, key: str, din: int, dout: int) -> dict[str, np.ndarray]:
  return {'kernel': take(sd, f'{key}.weight', (din, dout), transpose=True),
          'bias': take(sd, f'{key}.bias', (dout,))}


def _vit_params(sd: Mapping[str, Any], cfg: Any, names: dict[str, str], pre: str,
                final: dict[str, np.ndarray]) -> Params:
  if cfg.stem != 'patch':
    raise WeightError(f"EVA ViT weights have a patch-embedding stem: set vision.stem='patch' "
                      f"(got {cfg.stem!r})")
  d, f, n, p = cfg.width, cfg.mlp_dim, cfg.heads, cfg.patch_size
  h, t = d // n, cfg.num_patches + 1
  layers = []
  for i in range(cfg.depth):
    b = pre + names['block'].format(i=i)
    if f'{b}gamma_1' in sd:
      raise WeightError(f'{b}gamma_1: layer-scale blocks are not supported (EVA ViT-g has none)')
    qkv = take(sd, f'{b}{names["qkv"]}.weight', (3 * d, d))
    if f'{b}{names["qkv"]}.bias' in sd:  # transformers >= 4.4x keeps q|k|v bias in qkv.bias
      qkv_b = take(sd, f'{b}{names["qkv"]}.bias', (3 * d,))
      q_b, v_b = qkv_b[:d], qkv_b[2 * d:]  # k bias dropped: softmax-invariant (see vision.py)
    else:
      q_b = take(sd, f'{b}{names["q_bias"]}', (d,))
      v_b = take(sd, f'{b}{names["v_bias"]}', (d,))
    proj = _linear(sd, f'{b}{names["proj"]}', d, d)
    layers.append({
        'layer_norm1': _norm(sd, f'{b}{names["ln1"]}', d),
        'layer_norm2': _norm(sd, f'{b}{names["ln2"]}', d),
        'self_attn': {'qkv': qkv.T.reshape(d, 3, n, h), 'q_bias': q_b.reshape(n, h),
                      'v_bias': v_b.reshape(n, h), 'proj_kernel': proj['kernel'].reshape(n, h, d),
                      'proj_bias': proj['bias']},
        'mlp': {'fc1': _linear(sd, f'{b}{names["fc1"]}', d, f),
                'fc2': _linear(sd, f'{b}{names["fc2"]}', f, d)},
    })
  import jax  # local: weights.py's top stays free of model imports
  stacked = jax.tree.map(lambda *xs: np.stack(xs), *layers)
  patch_w = take(sd, f'{pre}{names["patch"]}.weight', (d, 3, p, p))  # torch conv [D,C,I,J]
  params = {
      'embeddings': {
          'class_embedding': take(sd, f'{pre}{names["cls"]}', (1, 1, d)).reshape(d),
          'position_embedding': take(sd, f'{pre}{names["pos"]}', (1, t, d)).reshape(t, d),
          'patch_embedding': patch_w.transpose(2, 3, 1, 0),  # -> [I,J,C,D]
          'patch_bias': take(sd, f'{pre}{names["patch"]}.bias', (d,)),
      },
      'layers': stacked,
      'post_layernorm': final,
  }
  from navid_jax import vision
  check_tree(params, jax.eval_shape(lambda k: vision.init_vision(k, cfg), jax.random.key(0)))
  return params


def params_from_hf_vision(sd: Mapping[str, Any], cfg: Any) -> Params:
  """transformers InstructBLIP/BLIP-2 vision keys (`vision_model.` prefix optional) -> vision params.

  Reads embeddings.{class_embedding, patch_embedding, position_embedding},
  encoder.layers.{i}.{layer_norm1, self_attn.qkv(.weight, .bias | q_bias, v_bias),
  self_attn.projection, layer_norm2, mlp.fc1, mlp.fc2} for i < cfg.depth, and post_layernorm.
  """
  pre = _prefixed(sd, _HF_VIT['cls'], ('', 'vision_model.'))
  return _vit_params(sd, cfg, _HF_VIT, pre, _norm(sd, f'{pre}post_layernorm', cfg.width))


def params_from_lavis_eva(sd: Mapping[str, Any], cfg: Any,
                          ln_vision: Mapping[str, Any] | None = None) -> Params:
  """LAVIS `eva_vit_g.pth` layout (`visual_encoder.` prefix optional) -> vision params.

  LAVIS's EVA ViT has no final norm; BLIP-2's `ln_vision` sits outside it. It is taken from
  `ln_vision` ({'weight','bias'}), or from sd's `ln_vision.weight/bias` (a whole BLIP-2 /
  LLaMA-VID state dict); when neither is there, post_layernorm is left as identity-scaled
  LayerNorm (weight 1, bias 0), which still normalises: use `encode(..., final_norm=False)`
  for LAVIS's raw block output.
  """
  pre = _prefixed(sd, _LAVIS_VIT['cls'], ('', 'visual_encoder.'))
  d = cfg.width
  if ln_vision is not None:  # {'weight', 'bias'} or {'ln_vision.weight', 'ln_vision.bias'}
    final = _norm({f'ln_vision.{k.removeprefix("ln_vision.")}': v for k, v in ln_vision.items()},
                  'ln_vision', d)
  elif 'ln_vision.weight' in sd:
    final = _norm(sd, 'ln_vision', d)
  else:
    final = {'weight': np.ones((d,), np.float32), 'bias': np.zeros((d,), np.float32)}
  return _vit_params(sd, cfg, _LAVIS_VIT, pre, final)


# ---- Q-Former (HF InstructBLIP layout) --------------------------------------------------
# (section owned by the vision author: params_from_hf_qformer)
# Maps onto the tree documented in navid_jax/qformer.py. Real InstructBLIP checkpoints have
# a 30523-row word embedding (BERT's + [DEC]): set QFormerConfig.vocab_size to match.


def _qf_attention(sd, b: str, c: int, e: int, n: int) -> Params:
  h = c // n
  out: Params = {}
  for name, din in (('query', c), ('key', e), ('value', e)):
    lin = _linear(sd, f'{b}attention.{name}', din, c)
    out[f'{name}_kernel'] = lin['kernel'].reshape(din, n, h)
    out[f'{name}_bias'] = lin['bias'].reshape(n, h)
  o = _linear(sd, f'{b}output.dense', c, c)
  out['out_kernel'] = o['kernel'].reshape(n, h, c)
  out['out_bias'] = o['bias']
  out['LayerNorm'] = _norm(sd, f'{b}output.LayerNorm', c)
  return out


def _qf_ffn(sd, b: str, suffix: str, c: int, f: int) -> Params:
  return {'intermediate': _linear(sd, f'{b}intermediate{suffix}.dense', c, f),
          'output': _linear(sd, f'{b}output{suffix}.dense', f, c),
          'LayerNorm': _norm(sd, f'{b}output{suffix}.LayerNorm', c)}


def params_from_hf_qformer(sd: Mapping[str, Any], cfg: Any, vision_width: int | None = None,
                           query_tokens: Any = None) -> Params:
  """transformers InstructBlipQFormerModel keys (`qformer.` prefix optional) + `query_tokens`.

  query_tokens [1,M,C] comes from the argument, else from sd['query_tokens'] (top level of
  an InstructBLIP checkpoint). `vision_width` (cross-attention key/value input width) is
  read from layer 0's crossattention.attention.key.weight when not given.
  """
  pre = _prefixed(sd, 'embeddings.layernorm.weight', ('', 'qformer.'))
  c, f, n, m = cfg.width, cfg.mlp_dim, cfg.heads, cfg.num_queries
  if vision_width is None:
    k0 = f'{pre}encoder.layer.0.crossattention.attention.key.weight'
    if k0 not in sd:
      raise WeightError(f'missing key {k0!r}: cannot infer the vision width; pass vision_width')
    vision_width = int(np.shape(sd[k0])[1])
  qt_sd = {'query_tokens': query_tokens} if query_tokens is not None else sd
  params: Params = {
      'query_tokens': take(qt_sd, 'query_tokens', (1, m, c)).reshape(m, c),
      'embeddings': {
          'word_embeddings': take(sd, f'{pre}embeddings.word_embeddings.weight', (cfg.vocab_size, c)),
          'position_embeddings': take(sd, f'{pre}embeddings.position_embeddings.weight',
                                      (cfg.max_text_len, c)),
          'layernorm': _norm(sd, f'{pre}embeddings.layernorm', c),
      },
  }
  for i in range(cfg.depth):
    b = f'{pre}encoder.layer.{i}.'
    layer = {'attention': _qf_attention(sd, f'{b}attention.', c, c, n),
             'ffn': _qf_ffn(sd, b, '', c, f), 'ffn_query': _qf_ffn(sd, b, '_query', c, f)}
    if i % cfg.cross_every == 0:
      layer['crossattention'] = _qf_attention(sd, f'{b}crossattention.', c, vision_width, n)
    elif f'{b}crossattention.attention.key.weight' in sd:
      raise WeightError(f'{b}crossattention present but cross_every={cfg.cross_every} '
                        f'puts no cross-attention in layer {i}')
    params[f'layer_{i}'] = layer
  import jax
  from navid_jax import qformer
  check_tree(params, jax.eval_shape(lambda k: qformer.init_qformer(k, cfg, vision_width),
                                    jax.random.key(0)))
  return params
