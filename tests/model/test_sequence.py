"""Packed trajectories == one-step sequences: loss, logits, and gradient isolation."""
import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navid_jax import actions, llm, model, sequence

_spec = importlib.util.spec_from_file_location('helpers', pathlib.Path(__file__).parents[1] / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)

F, LEN = 8, 960
BRANCH_T = (0, 3, 7)
ACTS = (1, 9, 0)


@pytest.fixture(scope='module')
def setup():
  tok = helpers.tokenizer()
  cfg, params = helpers.tiny(history_capacity=3)
  tp = sequence.Template.build(tok, cfg)
  instr = tok.encode_instruction(helpers.TEXTS[0], cfg.max_instruction_len)
  prompt = tp.nav_prompt(instr)
  answers = [actions.answer_ids(tok, actions.action_from_index(a, cfg.actions), cfg.actions) for a in ACTS]
  branches = list(zip(BRANCH_T, [prompt] * len(BRANCH_T), answers))
  frames = jax.random.randint(jax.random.key(3), (1, F, 32, 32, 3), 0, 256).astype(jnp.uint8)
  ids, msk = helpers.instruction_arrays(cfg, [instr])
  return tok, cfg, params, tp, branches, frames, jnp.asarray(ids), jnp.asarray(msk)


def _batch(meta, frames, ids, msk):
  return model.Batch(jax.tree_util.tree_map(jnp.asarray, sequence.stack([meta])), frames, ids, msk)


_loss = jax.jit(model.loss_fn, static_argnums=(1,))
_fwd = jax.jit(model.forward_sequence, static_argnums=(1,))


def test_layout_positions_and_static_shape(setup):
  tok, cfg, params, tp, branches, frames, ids, msk = setup
  m = sequence.pack_trajectory(tp, branches, LEN)
  assert m.ids.shape == (LEN,)
  assert sequence.packed_length(tp, [(t, len(p), len(a)) for t, p, a in branches]) == int((m.kind != 0).sum())
  for q, t in enumerate(BRANCH_T):
    pos = m.pos[(m.kind == sequence.BRANCH) & (m.branch == q)]
    assert pos[0] == tp.hist_pos(t) and (np.diff(pos) == 1).all()  # continues after frame t-1
  hist = m.kind == sequence.HIST
  assert sorted(set(m.frame[hist])) == list(range(max(BRANCH_T)))  # each history frame once
  np.testing.assert_allclose(m.loss_w.sum(), len(BRANCH_T), rtol=1e-6)
  with pytest.raises(ValueError, match='does not fit'):
    sequence.pack_trajectory(tp, branches, 50)
  with pytest.raises(ValueError, match='at least one branch'):
    sequence.pack_trajectory(tp, [], LEN)


def test_packed_loss_equals_mean_of_step_losses(setup):
  tok, cfg, params, tp, branches, frames, ids, msk = setup
  packed, _ = _loss(params, cfg, _batch(sequence.pack_trajectory(tp, branches, LEN), frames, ids, msk))
  steps = [float(_loss(params, cfg, _batch(sequence.build_step(tp, t, p, a, LEN), frames, ids, msk))[0])
           for t, p, a in branches]
  np.testing.assert_allclose(float(packed), np.mean(steps), rtol=1e-5)


def test_branch_logits_equal_step_logits(setup):
  tok, cfg, params, tp, branches, frames, ids, msk = setup
  hist, cur = helpers.encode_episode(params, cfg, frames, ids, msk)
  pm = sequence.pack_trajectory(tp, branches, LEN)
  lg_p, _ = _fwd(params, cfg, jax.tree_util.tree_map(jnp.asarray, sequence.stack([pm])), hist, cur)
  for q, (t, p, a) in enumerate(branches):
    sm = sequence.build_step(tp, t, p, a, LEN)
    lg_s, _ = _fwd(params, cfg, jax.tree_util.tree_map(jnp.asarray, sequence.stack([sm])), hist, cur)
    sel_p = np.nonzero((pm.kind == sequence.BRANCH) & (pm.branch == q))[0]
    sel_s = np.nonzero(sm.kind == sequence.BRANCH)[0]
    np.testing.assert_allclose(np.asarray(lg_p[0, sel_p]), np.asarray(lg_s[0, sel_s]), atol=2e-5)


def test_branch_gradients_are_isolated(setup):
  """Logits of branch q depend on the prefix and its window of history frames, never on
  another branch or a history frame at/after its current frame."""
  tok, cfg, params, tp, branches, frames, ids, msk = setup
  hist, cur = helpers.encode_episode(params, cfg, frames, ids, msk)
  pm = sequence.pack_trajectory(tp, branches, LEN)
  meta = jax.tree_util.tree_map(jnp.asarray, sequence.stack([pm]))
  emb = model.sequence_embeds(params, cfg, meta, hist, cur)
  mask = sequence.attention_mask(meta, meta, cfg.history_capacity)
  for q in (1, 2):  # t = 3 (later frames exist), t = 7 (frames before the window exist)
    t = BRANCH_T[q]
    sel = jnp.asarray((pm.kind == sequence.BRANCH) & (pm.branch == q))

    def f(e):
      lg, _, _ = llm.forward(params['llm'], cfg.llm, e, meta.pos, mask)
      return jnp.sum(jnp.where(sel[None, :, None], lg, 0.0) ** 2)

    g = np.abs(np.asarray(jax.grad(f)(emb))[0]).sum(-1)
    other = (pm.kind == sequence.BRANCH) & (pm.branch != q)
    later = (pm.kind == sequence.HIST) & (pm.frame >= t)
    assert g[other].max() == 0.0
    assert (q == 2) or (later.any() and g[later].max() == 0.0)
    window = (pm.kind == sequence.HIST) & (pm.frame < t) & (pm.frame >= t - cfg.history_capacity)
    assert (g[window] > 0).all() and (g[pm.kind == sequence.PREFIX] > 0).all()
    if q == 2:  # frames before the window reach it only through the window frames' attention
      before = (pm.kind == sequence.HIST) & (pm.frame < t - cfg.history_capacity)
      assert before.any() and (g[before] > 0).any()


def test_mask_rules(setup):
  tok, cfg, params, tp, branches, frames, ids, msk = setup
  pm = sequence.pack_trajectory(tp, branches, LEN)
  m = np.asarray(sequence.attention_mask(pm, pm, cfg.history_capacity))
  real = pm.kind != sequence.PAD
  assert not m[~real].any() and not m[:, ~real].any()
  assert m[np.ix_(real, pm.kind == sequence.PREFIX)][np.ix_(pm.pos[real] >= tp.P, np.ones(tp.P, bool))].all()
  h = np.nonzero(pm.kind == sequence.HIST)[0]
  for i in h:
    for j in h:
      want = (pm.frame[j] <= pm.frame[i] and pm.frame[j] > pm.frame[i] - cfg.history_capacity
              and pm.pos[j] <= pm.pos[i])
      assert m[i, j] == want


def test_instruction_reasoning_and_qa_use_the_same_form(setup):
  tok, cfg, params, tp, branches, frames, ids, msk = setup
  reason = tp.text_prompt(tok, sequence.REASON_PROMPT)
  target = tok.encode(helpers.TEXTS[0], add_eos=True)
  m = sequence.pack_trajectory(tp, [(F - 1, reason, target)], LEN)
  assert list(m.target[m.target >= 0]) == target  # the instruction is the answer
  loss, _ = _loss(params, cfg, _batch(m, frames, ids, msk))
  assert np.isfinite(float(loss))


def test_ablation_switches_change_the_template(setup):
  tok = setup[0]
  from navid_jax.config import get_config
  base = sequence.Template.build(tok, get_config('tiny'))
  no_nav = sequence.Template.build(tok, get_config('tiny', use_nav_token=False))
  no_his = sequence.Template.build(tok, get_config('tiny', use_his_obs_tokens=False))
  assert tok.special_id('<NAV>') in base.branch_mid and tok.special_id('<NAV>') not in no_nav.branch_mid
  assert tok.special_id('<HIS>') not in no_his.prefix and not no_his.branch_open
  one = sequence.Template.build(tok, get_config('tiny', history_grid=1))
  four = sequence.Template.build(tok, get_config('tiny', history_grid=4))
  assert (one.nh, base.nh, four.nh) == (2, 5, 17)  # + the context token


def test_a_branch_over_the_pack_length_names_run_pack_len(setup):
  from experiments import pipeline
  tp, branches = setup[3], setup[4]
  packs = pipeline.make_packs(branches, tp, LEN, 2, 16)
  assert len(packs) == 2   # 3 branches, at most 2 a pack
  need = sequence.packed_length(tp, [(7, len(branches[2][1]), len(branches[2][2]))])
  with pytest.raises(ValueError, match=rf'frame 7 needs {need} tokens, over the pack length {need - 1} \(run.pack_len\)'):
    pipeline.make_packs(branches[2:], tp, need - 1, 2, 16)


def test_answer_weights_reweight_token_losses(setup):
  tok, cfg, params, tp, branches, frames, ids, msk = setup
  t, p, a = branches[1]
  rel = [1.0] * len(a)
  rel[4] = rel[5] = 5.0
  m = sequence.pack_trajectory(tp, [(t, p, a, rel)], LEN)
  w = m.loss_w[m.target >= 0]
  np.testing.assert_allclose(w.sum(), 1.0, rtol=1e-6)        # a branch still sums to 1
  np.testing.assert_allclose(w, np.asarray(rel) / sum(rel), rtol=1e-6)
  assert list(m.target[m.target >= 0]) == list(a)             # same targets, same order
  plain = sequence.pack_trajectory(tp, [(t, p, a)], LEN)
  np.testing.assert_allclose(sequence.pack_trajectory(tp, [(t, p, a, [2.0] * len(a))], LEN).loss_w, plain.loss_w)
  # the loss is the weighted token cross-entropy
  b = _batch(m, frames, ids, msk)
  logits, _ = _fwd(params, cfg, b.meta, *helpers.encode_episode(params, cfg, frames, ids, msk))
  logp = jax.nn.log_softmax(logits[0], -1)
  sel = np.nonzero(m.target >= 0)[0]
  want = -np.sum(w * np.asarray(logp)[sel, m.target[sel]])
  np.testing.assert_allclose(float(_loss(params, cfg, b)[0]), want, rtol=1e-5)
  with pytest.raises(ValueError, match='answer_w'):
    sequence.pack_trajectory(tp, [(t, p, a, rel[:-1])], LEN)


def _reference_pack(tp, branches, length):
  """The layout rules of `sequence.pack_trajectory` written one token at a time (the
  module doc's spec), to check the block builder against."""
  rows = [(t, sequence.SRC_TEXT, 0, 0, sequence.PREFIX, 0, -1, -1, i, -1, 0.0) for i, t in enumerate(tp.prefix)]
  for k in range(max(br[0] for br in branches)):
    rows += [(tp.frame_id, sequence.SRC_HIST, k, j, sequence.HIST, k, -1, -1, tp.hist_pos(k) + j, -1, 0.0)
             for j in range(tp.nh)]
  for q, (t, prompt, answer, *extra) in enumerate(branches):
    rel = extra[0] if extra and extra[0] is not None else [1.0] * len(answer)
    scale = extra[1] if len(extra) > 1 else 1.0
    ws = [r / sum(rel) * scale for r in rel]
    toks = ([(i, sequence.SRC_TEXT, 0, 0) for i in tp.branch_open] +
            [(tp.frame_id, sequence.SRC_CUR, t, j) for j in range(tp.nc)] +
            [(i, sequence.SRC_TEXT, 0, 0) for i in list(tp.branch_mid) + list(prompt) + list(answer)])
    a0 = len(toks) - len(answer)
    for n, (i, src, f, j) in enumerate(toks):
      tgt, w = (answer[n - a0 + 1], ws[n - a0 + 1]) if a0 - 1 <= n < len(toks) - 1 else (-1, 0.0)
      rows.append((i, src, f, j, sequence.BRANCH, t, q, -1, tp.hist_pos(t) + n, tgt, w))
  rows += [(tp.pad_id, sequence.SRC_TEXT, 0, 0, sequence.PAD, 0, -1, -1, 0, -1, 0.0)] * (length - len(rows))
  cols = list(zip(*rows))
  return sequence.TokenMeta(*[np.asarray(c, np.int32) for c in cols[:10]], np.asarray(cols[10], np.float32))


@pytest.mark.parametrize('overrides', [{}, dict(use_nav_token=False), dict(use_his_obs_tokens=False),
                                       dict(history_grid=1, use_context_token=False)])
def test_block_builder_matches_the_token_by_token_layout(setup, overrides):
  tok = setup[0]
  from navid_jax.config import get_config
  tp = sequence.Template.build(tok, get_config('tiny', **overrides))
  rng = np.random.default_rng(0)
  for _ in range(12):
    branches = []
    for _ in range(int(rng.integers(1, 5))):
      t, p = int(rng.integers(0, 20)), [int(x) for x in rng.integers(5, 400, rng.integers(0, 30))]
      a = [int(x) for x in rng.integers(5, 400, rng.integers(1, 7))]
      extra = [(), ([float(x) for x in rng.uniform(0.1, 3, len(a))],), (None, float(rng.uniform(0.2, 4)))][rng.integers(3)]
      branches.append((t, p, a, *extra))
    n = sequence.packed_length(tp, [(b[0], len(b[1]), len(b[2])) for b in branches])
    got, want = sequence.pack_trajectory(tp, branches, n + 7), _reference_pack(tp, branches, n + 7)
    for field, g, w in zip(sequence.TokenMeta._fields, got, want):
      assert g.dtype == w.dtype, field
      np.testing.assert_array_equal(g, w, err_msg=field)
