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
# (section owned by the llm author: params_from_hf_llama)


# ---- EVA ViT-g: HF InstructBLIP/BLIP-2 vision tower, and LAVIS eva_vit_g.pth ------------
# (section owned by the vision author: params_from_hf_vision, params_from_lavis_eva)


# ---- Q-Former (HF InstructBLIP layout) --------------------------------------------------
# (section owned by the vision author: params_from_hf_qformer)
