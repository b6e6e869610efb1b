"""Whole-model properties: navid_7b size by eval_shape, frame encoding shapes and switches."""
import dataclasses
import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navid_jax import actions, model, sequence
from navid_jax.config import get_config

_spec = importlib.util.spec_from_file_location('helpers', pathlib.Path(__file__).parents[1] / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)


def _eva_vit_g(depth=39, d=1408, mlp=6144, patch=14, grid=16):
  block = d * 3 * d + 2 * d + d * d + d + 4 * d + d * mlp + mlp + mlp * d + d
  return depth * block + patch * patch * 3 * d + d + d + (grid * grid + 1) * d + 2 * d


def _instructblip_qformer():
  torch = pytest.importorskip('torch')
  transformers = pytest.importorskip('transformers')
  qcfg = transformers.InstructBlipQFormerConfig(vocab_size=30522, hidden_size=768, num_hidden_layers=12,
                                                num_attention_heads=12, intermediate_size=3072,
                                                cross_attention_frequency=2, encoder_hidden_size=1408)
  with torch.device('meta'):
    m = transformers.InstructBlipQFormerModel(qcfg)
  return sum(p.numel() for p in m.parameters()) + 32 * 768  # + query tokens


def test_navid_7b_parameter_count_without_allocating():
  cfg = get_config('navid_7b')
  n = model.num_params(model.abstract_params(cfg))
  vicuna = 6_738_415_616 + 2 * (cfg.llm.vocab_size - 32000) * 4096
  projector = 1408 * 4096 + 4096 + 4096 * 4096 + 4096
  context = 768 * 1408 + 1408 + 1408 * 1408 + 1408 + 1408 * 4096 + 4096
  want = _eva_vit_g() + _instructblip_qformer() + projector + vicuna + context
  assert abs(n - want) / want < 0.01, (n, want)


def test_encode_frames_shapes_and_switches():
  tok = helpers.tokenizer()
  for over, nh, nc in [({}, 5, 17), ({'use_context_token': False}, 4, 16),
                       ({'use_context_token': False, 'use_image_sep': True}, 5, 16),
                       ({'history_grid': 1}, 2, 17)]:
    cfg, params = helpers.tiny(**over)
    assert (cfg.tokens_per_history_frame, cfg.tokens_per_current_frame) == (nh, nc)
    assert ('qformer' in params) == cfg.use_context_token
    ids, msk = helpers.instruction_arrays(cfg, [tok.encode_instruction(helpers.TEXTS[0], cfg.max_instruction_len)] * 2)
    frames = jnp.zeros((2, 32, 32, 3), jnp.uint8)
    h, c = jax.jit(model.encode_frames, static_argnums=1)(params, cfg, frames, jnp.asarray(ids), jnp.asarray(msk))
    assert h.shape == (2, nh, cfg.llm.width) and c.shape == (2, nc, cfg.llm.width)


def test_context_token_depends_on_instruction():
  tok = helpers.tokenizer()
  cfg, params = helpers.tiny()
  frames = jax.random.randint(jax.random.key(0), (2, 32, 32, 3), 0, 256).astype(jnp.uint8)
  ins = [tok.encode_instruction(t, cfg.max_instruction_len) for t in helpers.TEXTS[:2]]
  ids, msk = helpers.instruction_arrays(cfg, ins)
  h, _ = model.encode_frames(params, cfg, jnp.stack([frames[0]] * 2), jnp.asarray(ids), jnp.asarray(msk))
  assert not np.allclose(h[0, 0], h[1, 0])      # context token: instruction-queried
  np.testing.assert_allclose(h[0, 1:], h[1, 1:], atol=1e-6)  # pooled tokens: instruction-agnostic


def test_bad_instruction_shape_raises():
  cfg, params = helpers.tiny()
  with pytest.raises(ValueError, match='max_instruction_len'):
    model.encode_frames(params, cfg, jnp.zeros((1, 32, 32, 3), jnp.uint8), jnp.zeros((1, 5), jnp.int32),
                        jnp.ones((1, 5), bool))


def test_frame_head_loss_adds_the_weighted_frame_cross_entropy():
  """model.frame_aux_weight > 0: the loss is the answer loss plus the weight times the frame
  head's mean CE over the labelled frames (a linear head on the current grid tokens, before the
  previous-primitive embedding); the head trains the vision tower; a batch without labels is
  refused; weight 0 has no head and the answer loss alone."""
  from tests.helpers import instruction_arrays, tiny, tiny_packed_episode
  cfg0, p0 = tiny(prev_action=True)
  cfg, p = tiny(prev_action=True, frame_aux_weight=0.5)
  assert 'frame_head' in p and 'frame_head' not in p0
  assert p['frame_head']['kernel'].shape == (cfg.current_grid ** 2 * cfg.llm.width, model.FRAME_KINDS)
  with pytest.raises(ValueError, match='frame_aux_weight=-1'):
    get_config('tiny', frame_aux_weight=-1.0)
  _, _, meta, _, _ = tiny_packed_episode(*tiny())  # the same token layout (neither switch changes it)
  f = 10
  pix = np.random.default_rng(0).integers(0, 256, (1, f, 32, 32, 3)).astype(np.uint8)
  ids, msk = instruction_arrays(cfg, [[5, 6, 7]])
  prev = np.array([[-1, 1, 1, 2, 2, 3, 1, 1, 0, 1]], np.int32)
  kinds = np.full((1, f), -1, np.int32)
  kinds[0, [0, 3, 6, 9]] = [1, 2, 3, 0]
  batch = model.Batch(meta, jnp.asarray(pix), jnp.asarray(ids), jnp.asarray(msk), jnp.asarray(prev), jnp.asarray(kinds))
  # Jitted (one compile each) rather than op by op: eager, this test took 67 s on 2 cores.
  loss_fn = jax.jit(model.loss_fn, static_argnums=1)
  encode = jax.jit(lambda q, pr: model.encode_episode(q, cfg, jnp.asarray(pix), jnp.asarray(ids), jnp.asarray(msk),
                                                      pr, with_grid=True))
  loss, m = loss_fn(p, cfg, batch)
  # by hand: the grid tokens of each frame, the head, the CE at the four labelled frames
  _, _, grid = encode(p, jnp.asarray(prev))
  x = np.asarray(grid, np.float64).reshape(f, -1)
  lg = x @ np.asarray(p['frame_head']['kernel'], np.float64) + np.asarray(p['frame_head']['bias'])
  lp = lg - np.log(np.exp(lg - lg.max(-1, keepdims=True)).sum(-1, keepdims=True)) - lg.max(-1, keepdims=True)
  ce = -np.mean([lp[t, k] for t, k in zip([0, 3, 6, 9], [1, 2, 3, 0])])
  np.testing.assert_allclose(float(m['frame_loss']), ce, rtol=1e-4)
  np.testing.assert_allclose(float(loss), float(m['answer_loss']) + 0.5 * ce, rtol=1e-5)
  assert 0 <= float(m['frame_acc']) <= 1
  # the grid tokens do not see the previous primitive
  _, _, grid2 = encode(p, jnp.zeros_like(jnp.asarray(prev)))
  np.testing.assert_array_equal(np.asarray(grid), np.asarray(grid2))
  # the frame term alone reaches the vision tower
  def frame_term(q):
    return model.frame_logits(q, cfg, encode(q, jnp.asarray(prev))[2])[0, 3, 2]
  g = jax.jit(jax.grad(frame_term))(p)
  assert max(float(jnp.abs(v).max()) for v in jax.tree.leaves(g['vision'])) > 0
  assert float(jnp.abs(g['prev_action']['embedding']).max()) == 0  # the head does not read it
  with pytest.raises(ValueError, match='needs frame_kind'):
    model.loss_fn(p, cfg, batch._replace(frame_kind=None))
  loss0, m0 = loss_fn(p0, cfg0, batch)
  assert 'frame_loss' not in m0 and float(loss0) == float(m0['loss'])


def test_frame_head_on_the_mean_token():
  """model.frame_aux_pool='mean': the head reads the mean of the frame's grid tokens [D]."""
  cfg = get_config('tiny', frame_aux_weight=1.0, frame_aux_pool='mean')
  p = model.init_params(jax.random.key(1), cfg)
  assert p['frame_head']['kernel'].shape == (cfg.llm.width, model.FRAME_KINDS)
  grid = jax.random.normal(jax.random.key(2), (2, 3, cfg.current_grid ** 2, cfg.llm.width))
  want = np.asarray(grid).mean(2) @ np.asarray(p['frame_head']['kernel']) + np.asarray(p['frame_head']['bias'])
  np.testing.assert_allclose(np.asarray(model.frame_logits(p, cfg, grid)), want, rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="frame_aux_pool='max'"):
    get_config('tiny', frame_aux_pool='max')


def _two_row_batch(cfg):
  """Two packed rows of different lengths (4 and 3 queries), padded to one length."""
  tok = helpers.tokenizer()
  tp = sequence.Template.build(tok, cfg)
  ins = tok.encode_instruction(helpers.TEXTS[1], cfg.max_instruction_len)
  brs = [[(t, tp.nav_prompt(ins[:8]), actions.answer_ids(tok, actions.action_from_index(t % 10))) for t in q]
         for q in ((0, 3, 6, 9), (1, 2, 5))]
  n = max(sequence.pack_trajectory(tp, br).ids.shape[0] for br in brs) + 8
  meta = sequence.stack([sequence.pack_trajectory(tp, br, n) for br in brs])
  pix = np.random.default_rng(0).integers(0, 256, (2, 10, 32, 32, 3)).astype(np.uint8)
  ids, msk = helpers.instruction_arrays(cfg, [ins, ins[:5]])
  return model.Batch(meta, jnp.asarray(pix), jnp.asarray(ids), jnp.asarray(msk))


def test_loss_on_gathered_targets_equals_the_full_head():
  """model.loss_targets=K: the head on the first K target tokens of each row gives the same
  loss, token accuracy and gradients as the head over every token, as long as no row has more
  than K targets; past K the loss is NaN (the loop stops, saving nothing) and a host batch
  is refused by name."""
  cfg0, p = helpers.tiny()
  batch = _two_row_batch(cfg0)
  counts = np.sum(batch.meta.target >= 0, -1)
  assert counts[0] != counts[1] and counts.min() > 0
  f = jax.jit(jax.value_and_grad(model.loss_fn, has_aux=True), static_argnums=1)
  (l0, m0), g0 = f(p, cfg0, batch)
  cfg = dataclasses.replace(cfg0, loss_targets=int(counts.max()))  # exactly enough for the longer row
  model.check_loss_targets(cfg, batch.meta)
  (l, m), g = f(p, cfg, batch)
  np.testing.assert_allclose(float(l), float(l0), rtol=1e-6)
  np.testing.assert_allclose(float(m['branches']), float(m0['branches']), rtol=1e-6)
  assert float(m['token_acc']) == float(m0['token_acc']) and int(m['targets_over']) == 0
  for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g0)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-7)
  # One target more in the longer row (same shapes, so the same compiled step): NaN, by name.
  tgt = np.array(batch.meta.target)
  r = int(np.argmax(counts))
  tgt[r, int(np.nonzero(tgt[r] < 0)[0][0])] = 0
  over = batch._replace(meta=batch.meta._replace(target=tgt))
  (l, m), _ = f(p, cfg, over)
  assert np.isnan(float(l)) and int(m['targets_over']) == 1
  with pytest.raises(ValueError, match=f'loss_targets={int(counts.max())}: a packed row has {int(counts.max()) + 1}'):
    model.check_loss_targets(cfg, over.meta)
  with pytest.raises(ValueError, match='loss_targets=-1'):
    get_config('tiny', loss_targets=-1)


def test_gather_targets_keeps_order_and_pads():
  h = jnp.arange(2 * 6 * 1, dtype=jnp.float32).reshape(2, 6, 1)
  tgt = jnp.array([[-1, 7, -1, 8, 9, -1], [4, -1, -1, -1, -1, -1]])
  w = jnp.where(tgt >= 0, 0.5, 0.0)
  hh, t, ww, over = model.gather_targets(h, tgt, w, 3)
  np.testing.assert_array_equal(np.asarray(t), [[7, 8, 9], [4, -1, -1]])
  np.testing.assert_array_equal(np.asarray(hh)[..., 0], [[1, 3, 4], [6, 7, 8]])
  np.testing.assert_array_equal(np.asarray(ww), [[0.5, 0.5, 0.5], [0.5, 0, 0]])
  assert int(over) == 0 and int(model.gather_targets(h, tgt, w, 2)[3]) == 1
  hh, t, ww, over = model.gather_targets(h, tgt, w, 10)  # a bound past the row: the whole row
  assert hh.shape == (2, 6, 1) and int(over) == 0 and float(jnp.sum(ww)) == 2.0
  np.testing.assert_array_equal(np.asarray(t)[0, :3], [7, 8, 9])
