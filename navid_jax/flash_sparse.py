"""Block-sparse flash attention in Pallas: each query block runs over only the key blocks
its `BlockMask` keeps, which the kernels read from a table themselves (no gather of K/V).

Axis legend: B batch, T query tokens, S key tokens, N query heads, K kv heads, G query
heads per kv head (N = K * G), H head dim; nq / nk query / key blocks of L tokens, Kb key
blocks kept per query block (`BlockMask.idx`).

The same function as `layers.attention` with the BlockMask's mask (fp32 logits and softmax,
output in q's dtype, a row with no allowed key returns zeros and passes no gradient), with
a `jax.custom_vjp` of three kernels:
  forward  grid (B, N, nq): online softmax over the query block's kept key blocks, in fp32;
           saves the log-sum-exp of each row;
  dq       grid (B, N, nq): the same lists;
  dk, dv   grid (B, N, nk): the transposed lists (the query blocks that compute each key
           block, built here from the same BlockMask), per query head; the G query heads of
           a kv head are summed after.
A kept block is one of `idx` whose tile of `BlockMask.mask` allows some pair; the others are
skipped. Where `BlockMask.ok` is False (some allowed pair lies off the kept blocks) the result
is attention over the kept blocks only: `layers.attention` runs the dense path then.

Off GPU the kernels run in Pallas' interpret mode (the same kernel code, as XLA ops); on a
GPU they compile through Triton, which wants blocks and head dims it can tile
(`check_gpu_fit`): an unfit shape is refused, naming it, never run another way.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

from navid_jax.layers import BlockMask

NEG = -1e30          # a masked logit (finite: no inf - inf anywhere)
GPU_BLOCKS = (16, 32, 64, 128)
GPU_MAX_HEAD_DIM = 128
GPU_DTYPES = ('float32', 'bfloat16', 'float16')
_NT = (((1,), (1,)), ((), ()))   # a @ b.T
_TN = (((0,), (0,)), ((), ()))   # a.T @ b


def gpu_unfit(block: int, head_dim: int, dtype=jnp.bfloat16) -> str:
  """Why the compiled (Triton) kernels cannot take this block size, head dim and dtype
  ('' if they can). Triton's tiles are powers of two with matmul dims of at least 16; the
  head dim is padded up to one (>= 16) here, so any head dim up to 128 fits."""
  if block not in GPU_BLOCKS:
    return (f'block={block} (head dim {head_dim}): the Triton kernels need a block of '
            f'{", ".join(map(str, GPU_BLOCKS))} tokens (packed_block)')
  if not 1 <= head_dim <= GPU_MAX_HEAD_DIM:
    return (f'head dim {head_dim} (block={block}): the Triton kernels take head dims of 1 to '
            f'{GPU_MAX_HEAD_DIM}')
  if jnp.dtype(dtype).name not in GPU_DTYPES:
    return f'dtype {jnp.dtype(dtype).name}: the Triton kernels take one of {GPU_DTYPES}'
  return ''


def check_gpu_fit(block: int, head_dim: int, dtype=jnp.bfloat16) -> None:
  """ValueError naming the block and head dim where the compiled kernels cannot run."""
  why = gpu_unfit(block, head_dim, dtype)
  if why:
    raise ValueError(f'sparse_flash_attention cannot compile for the GPU: {why}')


def block_tables(bm: BlockMask, nk: int) -> tuple[jax.Array, jax.Array]:
  """The kernels' block lists, int32, from a BlockMask (batch Bm, nq query blocks, Kb kept):
  fwd [Bm,nq,1+2Kb] per query block: [count, key blocks..., their slots in `mask`...], the
  kept ones first; bwd [Bm,nk,1+2nq] per key block: [count, query blocks..., the slot of
  this key block in each one's `mask`...], the query blocks that compute it first."""
  bsz, nq, block, width = bm.mask.shape
  kb = width // block
  i32 = jnp.int32
  kept = bm.mask.reshape(bsz, nq, block, kb, block).any(axis=(2, 4))       # [Bm,nq,Kb]
  slot = jnp.argsort((~kept).astype(jnp.int8), axis=-1, stable=True).astype(i32)
  fwd = jnp.concatenate([kept.sum(-1, dtype=i32)[..., None],
                         jnp.take_along_axis(bm.idx.astype(i32), slot, -1), slot], axis=-1)
  hit = (bm.idx[..., None] == jnp.arange(nk)) & kept[..., None]            # [Bm,nq,Kb,nk]
  slot_of_T = jnp.argmax(hit, axis=2).astype(i32).transpose(0, 2, 1)       # [Bm,nk,nq]
  hit_T = hit.any(2).transpose(0, 2, 1)                                    # [Bm,nk,nq]
  qblk = jnp.argsort((~hit_T).astype(jnp.int8), axis=-1, stable=True).astype(i32)
  bwd = jnp.concatenate([hit_T.sum(-1, dtype=i32)[..., None], qblk,
                         jnp.take_along_axis(slot_of_T, qblk, -1)], axis=-1)
  return fwd, bwd


# ---- kernels (one program: one batch row, one query head, one block) ---------------------

def _fwd_kernel(tab_ref, q_ref, k_ref, v_ref, m_ref, o_ref, lse_ref, *, scale, block, kb):
  q = q_ref[...]                                                  # [L,H]

  def body(r, carry):
    acc, m_i, l_i = carry
    j, slot = tab_ref[1 + r], tab_ref[1 + kb + r]
    k = k_ref[pl.ds(j * block, block), :]
    v = v_ref[pl.ds(j * block, block), :]
    allow = m_ref[:, pl.ds(slot * block, block)] != 0             # bool [L,L]
    s = lax.dot_general(q, k, _NT, preferred_element_type=jnp.float32) * scale
    s = jnp.where(allow, s, NEG)
    m_new = jnp.maximum(m_i, jnp.max(s, axis=1))
    p = jnp.where(allow, jnp.exp(s - m_new[:, None]), 0.0)
    a = jnp.exp(m_i - m_new)
    acc = acc * a[:, None] + jnp.dot(p.astype(v.dtype), v, preferred_element_type=jnp.float32)
    return acc, m_new, l_i * a + jnp.sum(p, axis=1)

  init = (jnp.zeros(q.shape, jnp.float32), jnp.full((block,), NEG, jnp.float32),
          jnp.zeros((block,), jnp.float32))
  acc, m_i, l_i = lax.fori_loop(0, tab_ref[0], body, init)
  live = l_i > 0.0                                                # rows with an allowed key
  l_safe = jnp.where(live, l_i, 1.0)
  o_ref[...] = jnp.where(live[:, None], acc / l_safe[:, None], 0.0).astype(o_ref.dtype)
  lse_ref[...] = jnp.where(live, m_i + jnp.log(l_safe), 0.0)


def _dq_kernel(tab_ref, q_ref, k_ref, v_ref, m_ref, do_ref, lse_ref, dl_ref, dq_ref, *,
               scale, block, kb):
  q, do = q_ref[...], do_ref[...]
  lse, delta = lse_ref[...], dl_ref[...]

  def body(r, dq):
    j, slot = tab_ref[1 + r], tab_ref[1 + kb + r]
    k = k_ref[pl.ds(j * block, block), :]
    v = v_ref[pl.ds(j * block, block), :]
    allow = m_ref[:, pl.ds(slot * block, block)] != 0
    s = lax.dot_general(q, k, _NT, preferred_element_type=jnp.float32) * scale
    p = jnp.where(allow, jnp.exp(s - lse[:, None]), 0.0)
    dp = lax.dot_general(do, v, _NT, preferred_element_type=jnp.float32)
    ds = p * (dp - delta[:, None])
    return dq + jnp.dot(ds.astype(k.dtype), k, preferred_element_type=jnp.float32)

  dq = lax.fori_loop(0, tab_ref[0], body, jnp.zeros(q.shape, jnp.float32))
  dq_ref[...] = (dq * scale).astype(dq_ref.dtype)


def _dkdv_kernel(tab_ref, q_ref, k_ref, v_ref, m_ref, do_ref, lse_ref, dl_ref, dk_ref, dv_ref, *,
                 scale, block, nq):
  k, v = k_ref[...], v_ref[...]                                   # this key block [L,H]

  def body(r, carry):
    dk, dv = carry
    i, slot = tab_ref[1 + r], tab_ref[1 + nq + r]
    rows = pl.ds(i * block, block)
    q, do = q_ref[rows, :], do_ref[rows, :]
    lse, delta = lse_ref[rows], dl_ref[rows]
    allow = m_ref[rows, pl.ds(slot * block, block)] != 0          # [L queries, L keys]
    s = lax.dot_general(q, k, _NT, preferred_element_type=jnp.float32) * scale
    p = jnp.where(allow, jnp.exp(s - lse[:, None]), 0.0)
    dv = dv + lax.dot_general(p.astype(do.dtype), do, _TN, preferred_element_type=jnp.float32)
    dp = lax.dot_general(do, v, _NT, preferred_element_type=jnp.float32)
    ds = p * (dp - delta[:, None])
    dk = dk + lax.dot_general(ds.astype(q.dtype), q, _TN, preferred_element_type=jnp.float32)
    return dk, dv

  zero = jnp.zeros(k.shape, jnp.float32)
  dk, dv = lax.fori_loop(0, tab_ref[0], body, (zero, zero))
  dk_ref[...] = (dk * scale).astype(dk_ref.dtype)
  dv_ref[...] = dv.astype(dv_ref.dtype)


# ---- pallas_calls over padded operands: q [B,Tp,N,Hp], k/v [B,Sp,K,Hp] --------------------

def _compiler_params(block: int, hp: int, interpret: bool):
  if interpret:
    return None
  from jax.experimental.pallas import triton as pltriton
  return pltriton.CompilerParams(num_warps=4 if block * hp <= 64 * 64 else 8, num_stages=2)


def _row(mask):
  """The BlockMask's batch row for a program's batch row (a [1,...] mask serves every row)."""
  return (lambda b: b) if mask.shape[0] > 1 else (lambda b: 0)


def _forward(q, k, v, mask, tab, scale, interpret):
  b, tp, n, hp = q.shape
  sp, g = k.shape[1], n // k.shape[2]
  nq, width = tab.shape[1], tab.shape[2]
  block = tp // nq
  row = _row(mask)
  kern = functools.partial(_fwd_kernel, scale=scale, block=block, kb=(width - 1) // 2)
  return pl.pallas_call(
      kern, grid=(b, n, nq),
      in_specs=[pl.BlockSpec((None, None, width), lambda bi, h, i: (row(bi), i, 0)),
                pl.BlockSpec((None, block, None, hp), lambda bi, h, i: (bi, i, h, 0)),
                pl.BlockSpec((None, sp, None, hp), lambda bi, h, i: (bi, 0, h // g, 0)),
                pl.BlockSpec((None, sp, None, hp), lambda bi, h, i: (bi, 0, h // g, 0)),
                pl.BlockSpec((None, block, mask.shape[2]), lambda bi, h, i: (row(bi), i, 0))],
      out_specs=[pl.BlockSpec((None, block, None, hp), lambda bi, h, i: (bi, i, h, 0)),
                 pl.BlockSpec((None, None, block), lambda bi, h, i: (bi, h, i))],
      out_shape=[jax.ShapeDtypeStruct(q.shape, q.dtype), jax.ShapeDtypeStruct((b, n, tp), jnp.float32)],
      compiler_params=_compiler_params(block, hp, interpret), interpret=interpret,
      name='sparse_flash_fwd')(tab, q, k, v, mask)


def _backward(q, k, v, mask, ftab, btab, o, lse, do, scale, interpret):
  b, tp, n, hp = q.shape
  sp, kh = k.shape[1], k.shape[2]
  g = n // kh
  nq, nk = ftab.shape[1], btab.shape[1]
  block = tp // nq
  row = _row(mask)
  params = _compiler_params(block, hp, interpret)
  delta = jnp.einsum('BTNH,BTNH->BNT', o.astype(jnp.float32), do.astype(jnp.float32))
  qspec = pl.BlockSpec((None, block, None, hp), lambda bi, h, i: (bi, i, h, 0))
  kvspec = pl.BlockSpec((None, sp, None, hp), lambda bi, h, i: (bi, 0, h // g, 0))
  rowspec = pl.BlockSpec((None, None, block), lambda bi, h, i: (bi, h, i))
  dq = pl.pallas_call(
      functools.partial(_dq_kernel, scale=scale, block=block, kb=(ftab.shape[2] - 1) // 2),
      grid=(b, n, nq),
      in_specs=[pl.BlockSpec((None, None, ftab.shape[2]), lambda bi, h, i: (row(bi), i, 0)),
                qspec, kvspec, kvspec,
                pl.BlockSpec((None, block, mask.shape[2]), lambda bi, h, i: (row(bi), i, 0)),
                qspec, rowspec, rowspec],
      out_specs=qspec, out_shape=jax.ShapeDtypeStruct(q.shape, q.dtype),
      compiler_params=params, interpret=interpret, name='sparse_flash_dq',
  )(ftab, q, k, v, mask, do, lse, delta)
  # dk, dv per query head (fp32 where G heads are summed after)
  kdt = jnp.float32 if g > 1 else k.dtype
  qall = pl.BlockSpec((None, tp, None, hp), lambda bi, h, j: (bi, 0, h, 0))
  kblk = pl.BlockSpec((None, block, None, hp), lambda bi, h, j: (bi, j, h // g, 0))
  dblk = pl.BlockSpec((None, block, None, hp), lambda bi, h, j: (bi, j, h, 0))
  rows = pl.BlockSpec((None, None, tp), lambda bi, h, j: (bi, h, 0))
  dk, dv = pl.pallas_call(
      functools.partial(_dkdv_kernel, scale=scale, block=block, nq=nq),
      grid=(b, n, nk),
      in_specs=[pl.BlockSpec((None, None, btab.shape[2]), lambda bi, h, j: (row(bi), j, 0)),
                qall, kblk, kblk,
                pl.BlockSpec((None, tp, mask.shape[2]), lambda bi, h, j: (row(bi), 0, 0)),
                qall, rows, rows],
      out_specs=[dblk, dblk],
      out_shape=[jax.ShapeDtypeStruct((b, sp, n, hp), kdt), jax.ShapeDtypeStruct((b, sp, n, hp), kdt)],
      compiler_params=params, interpret=interpret, name='sparse_flash_dkdv',
  )(btab, q, k, v, mask, do, lse, delta)
  if g > 1:
    dk = dk.reshape(b, sp, kh, g, hp).sum(3).astype(k.dtype)
    dv = dv.reshape(b, sp, kh, g, hp).sum(3).astype(v.dtype)
  return dq, dk, dv


@functools.partial(jax.custom_vjp, nondiff_argnums=(6,))
def _flash(q, k, v, mask, ftab, btab, static):
  return _forward(q, k, v, mask, ftab, *static)[0]


def _flash_fwd(q, k, v, mask, ftab, btab, static):
  o, lse = _forward(q, k, v, mask, ftab, *static)
  return o, (q, k, v, mask, ftab, btab, o, lse)


def _flash_bwd(static, res, do):
  q, k, v, mask, ftab, btab, o, lse = res
  return _backward(q, k, v, mask, ftab, btab, o, lse, do, *static) + (None, None, None)


_flash.defvjp(_flash_fwd, _flash_bwd)


def sparse_flash_attention(q_BTNH: jax.Array, k_BSKH: jax.Array, v_BSKH: jax.Array, bm: BlockMask,
                           scale: float | None = None, interpret: bool | None = None) -> jax.Array:
  """`layers.attention(q, k, v, bm)` by the Pallas kernels: q [B,T,N,H], k/v [B,S,K,H] of one
  dtype, bm a `layers.block_mask` of the [B,T,S] (or [1,T,S]) mask; returns [B,T,N,H] in q's
  dtype. interpret None: interpret mode off GPU, Triton on GPU. T and S are padded to whole
  blocks, H to a power of two (at least 16)."""
  b, t, n, h = q_BTNH.shape
  s, kh = k_BSKH.shape[1], k_BSKH.shape[2]
  if n % kh:
    raise ValueError(f'query heads {n} must be a multiple of kv heads {kh}')
  if not q_BTNH.dtype == k_BSKH.dtype == v_BSKH.dtype:
    raise ValueError(f'q/k/v dtypes {q_BTNH.dtype}/{k_BSKH.dtype}/{v_BSKH.dtype}: expected one dtype')
  if bm.dense.shape[1:] != (t, s):
    raise ValueError(f'BlockMask of a [{bm.dense.shape[1]},{bm.dense.shape[2]}] mask used for '
                     f'T={t} queries and S={s} keys')
  if bm.mask.shape[0] not in (1, b):
    raise ValueError(f'BlockMask batch {bm.mask.shape[0]}: expected 1 or the batch {b}')
  nq, block = bm.mask.shape[1], bm.mask.shape[2]
  nk = math.ceil(s / block)
  interpret = jax.default_backend() != 'gpu' if interpret is None else bool(interpret)
  if not interpret:
    check_gpu_fit(block, h, q_BTNH.dtype)
  hp = max(16, pl.next_power_of_2(h))
  scale = h ** -0.5 if scale is None else float(scale)
  pad = lambda x, m: jnp.pad(x, ((0, 0), (0, m - x.shape[1]), (0, 0), (0, hp - h)))
  ftab, btab = block_tables(bm, nk)
  # int8 in memory (a bool ref is i1, which Triton loads poorly); `allow` is mask != 0
  mask = bm.mask.reshape(bm.mask.shape[0], nq * block, bm.mask.shape[3]).astype(jnp.int8)   # [Bm,Tp,Kb*L]
  out = _flash(pad(q_BTNH, nq * block), pad(k_BSKH, nk * block), pad(v_BSKH, nk * block), mask,
               ftab, btab, (scale, interpret))
  return out[:, :t, :, :h]
