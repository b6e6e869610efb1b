"""NaVid: encode_frame (each frame through the ViT once) + the LLM over an assembled sequence.

Axis legend: B batch, F frames, P patches, Dv vision width, D LLM width, L instruction
tokens, T sequence tokens, V vocab, Nh / Nc tokens per history / current frame.

Parameters: {'vision', 'qformer', 'context', 'projector', 'llm'} ('qformer' and
'context' only with cfg.use_context_token; 'prev_action' {'embedding' [5, D]} only with
cfg.prev_action, whose row 1 + p is added to every token of a frame that primitive p led
to, row 0 at an episode's first frame). Per frame:
  patches X = ViT(frame)                                        [P, Dv]  (un-normed)
  context token = P_Q(mean_m softmax(Q K(X)^T) X), Q = QFormer(ln(X), instruction)  [1, D]
  history tokens = [ctx] + proj(GridPool_hg(X)) [+ <IMG_SEP>]   [Nh, D]
  current tokens = [ctx] + proj(GridPool_cg(X))                 [Nc, D]
(LLaMA-VID/NaVid pool the un-normed features and feed ln_vision(X) to the Q-Former.)
"""
from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from navid_jax import flash_sparse, layers, llm, pooling, qformer, sequence, vision
from navid_jax.config import SPECIAL_TOKENS, NaVidConfig
from navid_jax.layers import GeluMLP

Params = dict[str, Any]


def _projector(cfg: NaVidConfig, dtype=jnp.float32) -> GeluMLP:
  """mlp2x_gelu: Linear(Dv, D) -> GELU -> Linear(D, D)."""
  return GeluMLP(hidden=cfg.llm.width, out=cfg.llm.width, dtype=dtype)


@functools.partial(jax.jit, static_argnums=1)
def init_params(key: jax.Array, cfg: NaVidConfig) -> Params:
  """Random fp32 parameters of the whole model (jitted: one compile, which the persistent
  cache keeps, instead of a couple of hundred eager initialiser ops)."""
  kv, kq, kc, kp, kl = jax.random.split(key, 5)
  dv = cfg.vision.width
  params = {
      'vision': vision.init_vision(kv, cfg.vision),
      'projector': _projector(cfg).init(kp, jnp.zeros((1, dv)))['params'],
      'llm': llm.init_params(cfg.llm, kl),
  }
  if cfg.use_context_token:
    params['qformer'] = qformer.init_qformer(kq, cfg.qformer, dv)
    params['context'] = qformer.init_context_token(kc, cfg.qformer.width, dv, cfg.llm.width)
  if cfg.prev_action:
    params['prev_action'] = {'embedding': 0.02 * jax.random.normal(jax.random.fold_in(kp, 1),
                                                                   (PREV_ROWS, cfg.llm.width))}
  if cfg.frame_aux_weight > 0:
    fan_in = cfg.llm.width * (cfg.current_grid ** 2 if cfg.frame_aux_pool == 'flat' else 1)
    params['frame_head'] = {'kernel': jax.random.normal(jax.random.fold_in(kp, 2), (fan_in, FRAME_KINDS))
                                      / jnp.sqrt(fan_in), 'bias': jnp.zeros((FRAME_KINDS,))}
  return params


PREV_ROWS = 5  # none (an episode's first frame), then primitives 0..3 (stop, forward, left, right)
FRAME_KINDS = 4  # the frame head's classes: action kinds stop, forward, left, right (actions.STOP..RIGHT)


def prev_primitives(prims_BF: Any) -> np.ndarray:
  """Primitives executed per step [B,F] (step k: from frame k to frame k + 1) -> the
  primitive that led to each frame [B,F], -1 at frame 0 (`encode_frames`' prev)."""
  p = np.asarray(prims_BF, np.int32)
  return np.concatenate([np.full(p.shape[:-1] + (1,), -1, np.int32), p[..., :-1]], axis=-1)


def abstract_params(cfg: NaVidConfig) -> Params:
  """ShapeDtypeStructs of the parameters, without allocating them."""
  return jax.eval_shape(lambda k: init_params(k, cfg), jax.random.key(0))


def num_params(tree: Any) -> int:
  return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))


def check_instruction(cfg: NaVidConfig, ids_BL: Any, mask_BL: Any) -> None:
  shp = np.shape(ids_BL)
  if len(shp) != 2 or shp[1] != cfg.max_instruction_len:
    raise ValueError(f'instruction ids must be [B, {cfg.max_instruction_len}] (max_instruction_len), '
                     f'got shape {shp}')
  if np.shape(mask_BL) != shp:
    raise ValueError(f'instruction mask must match ids shape {shp}, got {np.shape(mask_BL)}')


def encode_frames(params: Params, cfg: NaVidConfig, frames_BHW3: jax.Array, instr_ids_BL: jax.Array,
                  instr_mask_BL: jax.Array, prev_B: jax.Array | None = None, with_grid: bool = False):
  """Frames uint8 [B,H,W,3] (one per row, with that row's instruction) ->
  (history tokens [B,Nh,D], current tokens [B,Nc,D]) in the compute dtype; with `with_grid`
  also the current frame's grid tokens as the projector gives them [B,Ng,D] (no
  instruction-queried token, no previous-primitive embedding: the frame head's input).
  prev_B i32[B]: the primitive executed just before each frame (-1: none, an episode's
  first frame); needed with cfg.prev_action, ignored without."""
  if cfg.prev_action and prev_B is None:
    raise ValueError('model.prev_action=True: encode_frames needs prev (the primitive executed '
                     'before each frame, -1 at an episode start)')
  dt = cfg.compute_dtype
  x_BPE = vision.encode(params['vision'], cfg.vision, frames_BHW3, dt, final_norm=False)
  b, d = x_BPE.shape[0], cfg.llm.width
  grid = cfg.vision.grid
  proj = _projector(cfg, dt)
  hist = proj.apply({'params': params['projector']}, pooling.grid_pool(x_BPE, grid, cfg.history_grid))
  cur = proj.apply({'params': params['projector']}, pooling.grid_pool(x_BPE, grid, cfg.current_grid))
  grid_BGD = cur
  if cfg.use_context_token:
    check_instruction(cfg, instr_ids_BL, instr_mask_BL)
    xn = vision.post_layernorm(params['vision'], cfg.vision, x_BPE, dt)
    q_BMC = qformer.qformer(params['qformer'], cfg.qformer, xn, instr_ids_BL, instr_mask_BL, dt)
    ctx_BD = qformer.context_token(params['context'], q_BMC, x_BPE, d, dt)[:, None]
    hist = jnp.concatenate([ctx_BD, hist], axis=1)
    cur = jnp.concatenate([ctx_BD, cur], axis=1)
  if cfg.prev_action:
    row = jnp.clip(jnp.asarray(prev_B, jnp.int32) + 1, 0, PREV_ROWS - 1)
    add_B1D = params['prev_action']['embedding'][row][:, None].astype(dt)
    hist, cur = hist + add_B1D, cur + add_B1D
  if cfg.use_image_sep:
    sep = SPECIAL_TOKENS.index('<IMG_SEP>')
    sep_BD = llm.embed(params['llm'], jnp.full((b, 1), sep, jnp.int32), dt)
    hist = jnp.concatenate([hist, sep_BD], axis=1)
  if with_grid:
    return hist.astype(dt), cur.astype(dt), grid_BGD.astype(dt)
  return hist.astype(dt), cur.astype(dt)


def encode_episode(params: Params, cfg: NaVidConfig, frames_BFHW3: jax.Array,
                   instr_ids_BL: jax.Array, instr_mask_BL: jax.Array,
                   prev_BF: jax.Array | None = None, with_grid: bool = False):
  """All frames of B episodes -> (hist [B,F,Nh,D], cur [B,F,Nc,D]) (with `with_grid` also
  the grid tokens [B,F,Ng,D], as `encode_frames`); each frame encoded once.
  prev_BF: `prev_primitives` of the episodes' primitives (with cfg.prev_action)."""
  b, f = frames_BFHW3.shape[:2]
  rep = lambda a: jnp.repeat(jnp.asarray(a), f, axis=0)
  prev = None if prev_BF is None else jnp.asarray(prev_BF, jnp.int32).reshape(b * f)
  out = encode_frames(params, cfg, frames_BFHW3.reshape((b * f,) + frames_BFHW3.shape[2:]),
                      rep(instr_ids_BL), rep(instr_mask_BL), prev, with_grid=with_grid)
  return tuple(x.reshape(b, f, *x.shape[1:]) for x in out)


def pool_grid(grid_GD: jax.Array, pool: str) -> jax.Array:
  """Grid tokens [..., Ng, D] -> fp32 [..., Ng*D] side by side ('flat') or their mean [..., D]
  ('mean'): the frame head's input (`NaVidConfig.frame_aux_pool`)."""
  x = jnp.asarray(grid_GD).astype(jnp.float32)
  return x.reshape(x.shape[:-2] + (-1,)) if pool == 'flat' else jnp.mean(x, axis=-2)


def frame_logits(params: Params, cfg: NaVidConfig, grid_BFGD: jax.Array) -> jax.Array:
  """The frame head (cfg.frame_aux_weight > 0): grid tokens [B,F,Ng,D] -> fp32 logits over
  the action kinds [B,F,FRAME_KINDS], from `pool_grid` by cfg.frame_aux_pool."""
  return pool_grid(grid_BFGD, cfg.frame_aux_pool) @ params['frame_head']['kernel'] + params['frame_head']['bias']


def sequence_embeds(params: Params, cfg: NaVidConfig, meta: sequence.TokenMeta, hist_BFND: jax.Array,
                    cur_BFND: jax.Array) -> jax.Array:
  """Assembled input embeddings [B,T,D] for a batch of TokenMeta [B,T]."""
  text = llm.embed(params['llm'], jnp.asarray(meta.ids), cfg.compute_dtype)
  return jax.vmap(sequence.assemble)(meta, text, hist_BFND, cur_BFND)


def packed_key_blocks(cfg: NaVidConfig, block: int, frames: int | None = None) -> int:
  """Key blocks each query block of a packed sequence keeps (`layers.block_mask`'s K): a
  block may straddle two branches, so two history windows (prefix included) and one
  branch (the current frame, the navigation prompt with the longest instruction, the
  longest answer; about 200 tokens of prompt text allowed for), plus partial blocks at each
  edge. With `frames` (the batch's frame count, static) the two windows are capped by the
  whole trunk: the prefix and at most frames - 1 history frames. A batch that needs more
  runs the dense path (exact either way)."""
  nh = cfg.tokens_per_history_frame
  trunk = 2 * math.ceil((8 + (cfg.history_capacity + 1) * nh) / block)
  if frames is not None:
    trunk = min(trunk, math.ceil((8 + frames * nh) / block) + 1)
  branch = cfg.tokens_per_current_frame + 16 + 2 * cfg.max_instruction_len + cfg.max_answer_len + 192
  return trunk + math.ceil(branch / block) + 3


def packed_attention_kind(cfg: NaVidConfig) -> str:
  """What the packed forward's attention is on this backend: 'dense', 'blocked' (the gather)
  or 'pallas' (`flash_sparse`'s kernels). cfg.packed_attention='auto' is 'blocked' on CPU
  (XLA's dense path computes every pair; the kernels only interpret there) and 'pallas' on a
  GPU, where they were 1.5-1.7x faster per packed `small` / `base` step than cuDNN's dense
  kernel (H100 and H200, experiments/BENCHMARKS.md) and the gather 1.21x slower; 'dense'
  where the kernels cannot take packed_block, the head dim or the dtype, off CPU and GPU,
  and where the process sees several GPUs: the Pallas call has no SPMD partitioning rule
  (a sharded step would gather its operands; never run on several GPUs), while cuDNN's
  dense kernel has one."""
  if cfg.packed_attention != 'auto':
    return cfg.packed_attention
  backend = jax.default_backend()
  if backend == 'cpu':
    return 'blocked'
  if backend in ('gpu', 'cuda') and jax.device_count() == 1 and not flash_sparse.gpu_unfit(
      cfg.packed_block, cfg.llm.head_dim, cfg.compute_dtype):
    return 'pallas'
  return 'dense'


def packed_attention_plan(cfg: NaVidConfig, seq_len: int, frames: int | None) -> tuple[int, int] | None:
  """(block, K) where the packed forward computes its attention block-sparse
  (`packed_attention_kind`, cfg.packed_block), None where it runs dense: switched off, or K
  blocks would cover the whole sequence (nothing to skip)."""
  if packed_attention_kind(cfg) == 'dense':
    return None
  block = cfg.packed_block
  kb = packed_key_blocks(cfg, block, frames)
  return (block, kb) if kb < math.ceil(seq_len / block) else None


def forward_sequence(params: Params, cfg: NaVidConfig, meta: sequence.TokenMeta, hist_BFND: jax.Array,
                     cur_BFND: jax.Array, return_logits: bool = True):
  """Full (no-cache) forward over assembled sequences -> (logits [B,T,V] fp32, hidden [B,T,D])."""
  emb = sequence_embeds(params, cfg, meta, hist_BFND, cur_BFND)
  mask = sequence.attention_mask(meta, meta, cfg.history_capacity)
  plan = packed_attention_plan(cfg, mask.shape[-1], None if hist_BFND is None else hist_BFND.shape[1])
  if plan is not None:
    mask = layers.block_mask(mask, *plan, kernel='pallas' if packed_attention_kind(cfg) == 'pallas' else 'gather')
  logits, hidden, _ = llm.forward(params['llm'], cfg.llm, emb, jnp.asarray(meta.pos), mask,
                                  dtype=cfg.compute_dtype, remat=cfg.remat, return_logits=return_logits)
  return logits, hidden


class Batch(NamedTuple):
  """A training batch of packed sequences: meta [B,T], frames uint8 [B,F,H,W,3],
  instruction ids/mask [B,L] (Q-Former text input), and with cfg.prev_action the
  primitive before each frame i32[B,F] (`prev_primitives`; None without); with
  cfg.frame_aux_weight > 0 the frame head's labels i32[B,F]: the expert's action kind at
  each query frame (`actions.STOP`..`RIGHT`), -1 at every other frame."""
  meta: sequence.TokenMeta
  frames: jax.Array
  instr_ids: jax.Array
  instr_mask: jax.Array
  prev: Any = None
  frame_kind: Any = None


def gather_targets(hidden_BTD: jax.Array, tgt_BT: jax.Array, w_BT: jax.Array, k: int):
  """The first k positions of each row with a target (tgt >= 0), in order: (hidden [B,k,D],
  targets [B,k] (-1 on the padding slots), weights [B,k] (0 there), the most targets any row
  has beyond k (i32, 0 when none was dropped)). A stable sort of the no-target flag puts the
  target positions first; k past the row length takes the whole row."""
  k = min(k, tgt_BT.shape[-1])
  has = tgt_BT >= 0
  idx = jnp.argsort((~has).astype(jnp.int32), axis=-1, stable=True)[:, :k]
  keep = jnp.take_along_axis(has, idx, -1)
  h = jnp.take_along_axis(hidden_BTD, idx[..., None], axis=1)
  t = jnp.where(keep, jnp.take_along_axis(tgt_BT, idx, -1), -1)
  w = jnp.where(keep, jnp.take_along_axis(w_BT, idx, -1), 0.0)
  over = jnp.max(jnp.sum(has, -1)) - k
  return h, t, w, jnp.maximum(over, 0).astype(jnp.int32)


def check_loss_targets(cfg: NaVidConfig, meta: sequence.TokenMeta) -> None:
  """With cfg.loss_targets > 0 and a host (numpy) batch: raise if a row has more target
  tokens than that bound (inside a jitted step the loss turns non-finite instead)."""
  if cfg.loss_targets <= 0 or not isinstance(meta.target, np.ndarray):
    return
  n = int(np.max(np.sum(meta.target >= 0, -1), initial=0))
  if n > cfg.loss_targets:
    raise ValueError(f'model.loss_targets={cfg.loss_targets}: a packed row has {n} target tokens; '
                     f'set it to at least {n} (or 0 for the head over every token)')


def loss_fn(params: Params, cfg: NaVidConfig, batch: Batch) -> tuple[jax.Array, dict]:
  """Next-token cross-entropy on answer tokens only: sum_i w_i CE_i / sum_i w_i, where
  w = 1/len(answer) per branch, so the loss is the mean over branches of each branch's
  mean token loss (equal to the mean of the per-sample losses). With cfg.frame_aux_weight > 0
  plus that weight times the frame head's mean cross-entropy over the labelled frames
  (`Batch.frame_kind`; metrics 'frame_loss', 'frame_acc')."""
  aux = cfg.frame_aux_weight > 0
  if aux and batch.frame_kind is None:
    raise ValueError(f'model.frame_aux_weight={cfg.frame_aux_weight}: the batch needs frame_kind '
                     '(the expert action kind per query frame, -1 elsewhere)')
  enc = encode_episode(params, cfg, batch.frames, batch.instr_ids, batch.instr_mask, batch.prev, with_grid=aux)
  hist, cur = enc[:2]
  _, hidden = forward_sequence(params, cfg, batch.meta, hist, cur, return_logits=False)
  tgt = jnp.asarray(batch.meta.target)
  w = jnp.asarray(batch.meta.loss_w) * (tgt >= 0)
  over = None
  if cfg.loss_targets > 0:  # the head on the target tokens only (the same sums)
    hidden, tgt, w, over = gather_targets(hidden, tgt, w, cfg.loss_targets)
  logits = llm.logits_from_hidden(params['llm'], cfg.llm, hidden)
  logp = jax.nn.log_softmax(logits, axis=-1)
  ce = -jnp.take_along_axis(logp, jnp.maximum(tgt, 0)[..., None], axis=-1)[..., 0]
  n_branches = jnp.maximum(jnp.sum(w), 1e-6)
  loss = jnp.sum(w * ce) / n_branches
  correct = (jnp.argmax(logits, -1) == tgt) & (w > 0)
  tok_acc = jnp.sum(correct) / jnp.maximum(jnp.sum(w > 0), 1)
  metrics = {'loss': loss, 'token_acc': tok_acc, 'branches': jnp.sum(w)}
  if over is not None:
    loss = jnp.where(over > 0, jnp.nan, loss)  # targets were dropped: stop the run, save nothing
    metrics.update(loss=loss, targets_over=over)
  if aux:
    lab = jnp.asarray(batch.frame_kind, jnp.int32)
    fl = frame_logits(params, cfg, enc[2])
    fce = -jnp.take_along_axis(jax.nn.log_softmax(fl, -1), jnp.maximum(lab, 0)[..., None], -1)[..., 0]
    n = jnp.maximum(jnp.sum(lab >= 0), 1)
    f_loss = jnp.sum(jnp.where(lab >= 0, fce, 0.0)) / n
    metrics['frame_loss'] = f_loss
    metrics['frame_acc'] = jnp.sum((jnp.argmax(fl, -1) == lab) & (lab >= 0)) / n
    metrics['answer_loss'] = loss
    loss = loss + cfg.frame_aux_weight * f_loss
    metrics['loss'] = loss  # what the optimiser minimises (and the non-finite check reads)
  return loss, metrics
