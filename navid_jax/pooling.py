"""Grid pooling of a frame's patch map into instruction-agnostic tokens (NaVid's GridPool).

Axis legend: B batch, P patches (grid^2, row-major), Y/X output-grid rows/cols,
I/J patch row/col inside one pooling cell (k = grid / out_grid), D width.

NaVid: the 16x16 patch map of EVA ViT-g becomes 8x8 = 64 tokens for the current frame
and 2x2 = 4 tokens for each history frame (1x1 and 4x4 are the paper's ablations).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def grid_pool(patches_BPD: jax.Array, grid: int, out_grid: int) -> jax.Array:
  """Average-pool a grid x grid patch map to out_grid x out_grid: [B,P,D] -> [B,out_grid^2,D].

  Patches and output tokens are both in row-major order (token y*out_grid + x covers
  patch rows y*k..y*k+k-1 and columns x*k..x*k+k-1, k = grid // out_grid). Sums run in
  fp32; the result has the input's dtype. `out_grid` must divide `grid`; leading batch
  axes beyond one are allowed ([..., P, D]).
  """
  shape = np.shape(patches_BPD)
  if len(shape) < 2 or shape[-2] != grid * grid:
    raise ValueError(f'patches must be [..., grid^2={grid * grid}, D] for grid={grid}, got shape {shape}')
  if out_grid < 1 or grid % out_grid:
    raise ValueError(f'out_grid={out_grid} must be a positive divisor of grid={grid}')
  k = grid // out_grid
  lead, d = shape[:-2], shape[-1]
  x = patches_BPD.reshape(lead + (out_grid, k, out_grid, k, d)).astype(jnp.float32)
  pooled = jnp.mean(x, axis=(-4, -2))  # [..., Y, X, D]: mean over I and J
  return pooled.reshape(lead + (out_grid * out_grid, d)).astype(patches_BPD.dtype)


def pooled_tokens(patches_BPD: jax.Array, grid: int, out_grids: tuple[int, ...]) -> tuple[jax.Array, ...]:
  """Several poolings of one patch map at once (e.g. (2, 8): history and current tokens)."""
  return tuple(grid_pool(patches_BPD, grid, g) for g in out_grids)
