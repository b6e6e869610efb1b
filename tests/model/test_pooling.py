"""Grid pooling vs a numpy loop reference; order, dtype, jit, errors."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navid_jax.pooling import grid_pool, pooled_tokens


def numpy_grid_pool(x_BPD, grid, out):
  b, _, d = x_BPD.shape
  k = grid // out
  m = x_BPD.reshape(b, grid, grid, d)
  res = np.zeros((b, out * out, d), np.float64)
  for y in range(out):
    for x in range(out):
      res[:, y * out + x] = m[:, y * k:(y + 1) * k, x * k:(x + 1) * k].mean(axis=(1, 2))
  return res


@pytest.mark.parametrize('grid,out', [(16, 1), (16, 2), (16, 4), (16, 8), (16, 16), (4, 2), (6, 3)])
def test_matches_numpy(grid, out):
  x = np.random.default_rng(grid * 10 + out).normal(size=(3, grid * grid, 5)).astype(np.float32)
  got = np.asarray(grid_pool(jnp.asarray(x), grid, out))
  assert got.shape == (3, out * out, 5)
  np.testing.assert_allclose(got, numpy_grid_pool(x, grid, out), atol=1e-6)


def test_row_major_order():
  """Patch value = its row index: token (y, x) of a 2x2 pooling of 4x4 holds mean row of cell y."""
  rows = np.repeat(np.arange(4.0), 4)[None, :, None]  # [1,16,1], patch p at row p // 4
  got = np.asarray(grid_pool(jnp.asarray(rows, jnp.float32), 4, 2))[0, :, 0]
  np.testing.assert_allclose(got, [0.5, 0.5, 2.5, 2.5])


def test_dtype_jit_and_leading_axes():
  x = jax.random.normal(jax.random.key(0), (2, 3, 64, 8), jnp.bfloat16)
  y = grid_pool(x, 8, 2)
  assert y.shape == (2, 3, 4, 8) and y.dtype == jnp.bfloat16
  yj = jax.jit(lambda a: grid_pool(a, 8, 2))(x)
  np.testing.assert_array_equal(np.asarray(yj, np.float32), np.asarray(y, np.float32))
  h, c = pooled_tokens(x[0], 8, (2, 4))
  assert h.shape == (3, 4, 8) and c.shape == (3, 16, 8)


def test_errors_name_values():
  x = jnp.zeros((1, 256, 4))
  with pytest.raises(ValueError, match=r'out_grid=3 .* grid=16'):
    grid_pool(x, 16, 3)
  with pytest.raises(ValueError, match=r'out_grid=0'):
    grid_pool(x, 16, 0)
  with pytest.raises(ValueError, match=r'grid\^2=64.*got shape \(1, 256, 4\)'):
    grid_pool(x, 8, 2)
