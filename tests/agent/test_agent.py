"""The incremental agent equals a from-scratch forward over sequence.py's sequences."""
import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navid_jax import agent as agent_lib
from navid_jax import actions, model, sequence

_spec = importlib.util.spec_from_file_location('helpers', pathlib.Path(__file__).parents[1] / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)

F = 10  # frames per test episode; capacity 4 makes the ring wrap twice
L = 400  # padded length of from-scratch sequences: one compile for all


_jit_forward = jax.jit(model.forward_sequence, static_argnums=(1,))


def _forward(params, cfg, m, hist, cur):
  return _jit_forward(params, cfg, jax.tree_util.tree_map(jnp.asarray, sequence.stack([m])), hist, cur)


@pytest.fixture(scope='module')
def setup():
  tok = helpers.tokenizer()
  cfg, params = helpers.tiny(history_capacity=4)
  ag = agent_lib.Agent(cfg, tok, agent_lib.AgentConfig(max_steps=60))
  instr = [tok.encode_instruction(t, cfg.max_instruction_len) for t in helpers.TEXTS[:3]]
  frames = jax.random.randint(jax.random.key(1), (3, F, 32, 32, 3), 0, 256).astype(jnp.uint8)
  # Forced actions keep episodes alive and mix queue lengths (1..3 primitives).
  forced = np.array([[1 + (t + b) % 9 for b in range(3)] for t in range(F)], np.int32)
  return tok, cfg, params, ag, instr, frames, forced


def _run(ag, params, instr, frames, forced, rows):
  st = ag.reset(params, [instr[b] for b in rows])
  infos, prims = [], []
  for t in range(F):
    st, prim, info = ag.act(params, st, frames[rows, t], jax.random.key(t), jnp.asarray(forced[t, rows]))
    infos.append(jax.device_get(info))
    prims.append(np.asarray(prim))
  return st, infos, np.stack(prims, 1)


@pytest.fixture(scope='module')
def batched(setup):
  tok, cfg, params, ag, instr, frames, forced = setup
  return _run(ag, params, instr, frames, forced, [0, 1, 2])


def test_agent_logits_equal_from_scratch_forward(setup, batched):
  tok, cfg, params, ag, instr, frames, forced = setup
  _, infos, _ = batched
  ids, msk = helpers.instruction_arrays(cfg, instr)
  hist, cur = helpers.encode_episode(params, cfg, frames, jnp.asarray(ids), jnp.asarray(msk))
  checked = 0
  for t in range(F):
    for b in range(3):
      if not infos[t].queried[b]:
        continue
      m = sequence.build_step(ag.tp, t, ag.tp.nav_prompt(instr[b]), length=L)
      lg, _ = _forward(params, cfg, m, hist[b:b + 1], cur[b:b + 1])
      ref = np.asarray(lg[0, int((m.kind != sequence.PAD).sum()) - 1])
      np.testing.assert_allclose(infos[t].logits[b], ref, atol=2e-5 * max(1.0, np.abs(ref).max()))
      checked += 1
  assert checked >= 8 and any(infos[t].queried.any() for t in range(ag.C + 1, F))  # after the wrap


def test_prev_action_input_equals_from_scratch_forward(setup):
  """model.prev_action: the agent adds the embedding of the primitive it executed before
  each frame; its logits equal the from-scratch forward whose frames get
  `prev_primitives` of the executed primitives (what training's batches carry), and
  differ from those without it."""
  tok, _, _, _, instr, frames, forced = setup
  cfg, params = helpers.tiny(history_capacity=4, prev_action=True)
  assert params['prev_action']['embedding'].shape == (model.PREV_ROWS, cfg.llm.width)
  ag = agent_lib.Agent(cfg, tok, agent_lib.AgentConfig(max_steps=60))
  st, infos, prims = _run(ag, params, instr, frames, forced, [0, 1])
  assert np.asarray(st.prev).tolist() == prims[:, -1].tolist()
  ids, msk = helpers.instruction_arrays(cfg, instr[:2])
  prev = model.prev_primitives(prims)
  assert (prev[:, 0] == -1).all() and (prev[:, 1:] == prims[:, :-1]).all()
  enc = lambda p: helpers.encode_episode(params, cfg, frames[:2], jnp.asarray(ids), jnp.asarray(msk), p)
  hist, cur = enc(jnp.asarray(prev))
  hist0, cur0 = enc(jnp.full_like(jnp.asarray(prev), -1))
  checked = moved = 0
  for t in range(F):
    for b in range(2):
      if not infos[t].queried[b]:
        continue
      m = sequence.build_step(ag.tp, t, ag.tp.nav_prompt(instr[b]), length=L)
      i = int((m.kind != sequence.PAD).sum()) - 1
      ref = np.asarray(_forward(params, cfg, m, hist[b:b + 1], cur[b:b + 1])[0][0, i])
      np.testing.assert_allclose(infos[t].logits[b], ref, atol=2e-5 * max(1.0, np.abs(ref).max()))
      if t > 0:
        off = np.asarray(_forward(params, cfg, m, hist0[b:b + 1], cur0[b:b + 1])[0][0, i])
        moved += int(np.abs(off - ref).max() > 1e-3)
      checked += 1
  assert checked >= 5 and moved == checked - 2  # every query after frame 0 reads its prev
  with pytest.raises(ValueError, match='prev_action=True.*needs prev'):
    model.encode_frames(params, cfg, frames[:1, 0], jnp.asarray(ids[:1]), jnp.asarray(msk[:1]))


def test_candidate_scores_equal_from_scratch(setup):
  """The agent's candidate scores (Info.scores, its default 'trie' score; the shared answer
  prefix "The next action is" computed once for all candidates) equal those of per-candidate
  logits computed without cache, one full sequence per candidate; the choice is their argmax,
  and also the argmax of the from-scratch log-likelihoods ('sum'). The default pruned layout
  (only the tokens a choice of the answer trie is predicted from) gives the scores of the
  layout that feeds every candidate token, and an agent scoring 'sum' those sums."""
  tok, cfg, params, ag, instr, frames, forced = setup
  assert ag.prune and ag.Ln < ag.Lf and ag.ring0 == ag.ans0 + max(ag.Lf, ag.La)
  assert 0 <= ag.S - (ag.ring0 + ag.R * ag.nh) < 8 and ag.S % 8 == 0
  st = ag.reset(params, instr[:1])
  st, _, info = ag.act(params, st, frames[:1, 0], jax.random.key(0))
  ids, msk = helpers.instruction_arrays(cfg, instr[:1])
  hist, cur = helpers.encode_episode(params, cfg, frames[:1, :1], jnp.asarray(ids), jnp.asarray(msk))
  sums, aligned = [], []
  for a in actions.all_actions(cfg.actions):
    ans = actions.answer_ids(tok, a, cfg.actions)
    m = sequence.build_step(ag.tp, 0, ag.tp.nav_prompt(instr[0]), ans, length=L)
    lg, _ = _forward(params, cfg, m, hist, cur)
    logp = jax.nn.log_softmax(lg[0], -1)
    sel = np.nonzero(m.target >= 0)[0]
    sums.append(float(jnp.sum(logp[sel, m.target[sel]])))
    aligned.append(np.pad(np.asarray(lg[0, sel]), ((0, ag.Lc - len(sel)), (0, 0))))
  ref = actions.score_candidates(jnp.asarray(np.stack(aligned)), ag.cand_ids, ag.cand_mask, 'trie', ag.cand_sib)
  np.testing.assert_allclose(info.scores[0], ref, atol=1e-4)
  assert int(info.action[0]) == int(np.argmax(ref)) == int(np.argmax(sums))
  lens = np.asarray(ag.cand_mask).sum(1)
  for kw in (dict(prune_candidates=False), dict(prune_candidates=False, share_answer_prefix=False),
             dict(share_answer_prefix=False)):
    other = agent_lib.Agent(cfg, tok, agent_lib.AgentConfig(max_steps=60, **kw))
    assert other.S == ag.S if kw.get('share_answer_prefix', True) else other.S > ag.S
    _, _, got = other.act(params, other.reset(params, instr[:1]), frames[:1, 0], jax.random.key(0))
    np.testing.assert_allclose(got.scores, info.scores, atol=1e-4)
    if not kw.get('share_answer_prefix', True) and not other.prune:
      assert other.Ln == other.Lf == int((lens - 1).sum())  # every token but each answer's last
  sums_agent = agent_lib.Agent(cfg, tok, agent_lib.AgentConfig(max_steps=60, score='sum'))
  assert not sums_agent.prune and sums_agent.Ln == ag.Lf
  _, _, got = sums_agent.act(params, sums_agent.reset(params, instr[:1]), frames[:1, 0], jax.random.key(0))
  np.testing.assert_allclose(got.scores[0], sums, atol=1e-3)


def test_stop_bias_moves_the_choice_not_the_scores(setup):
  """AgentConfig.stop_bias shifts the stop answer's log-score before the argmax: a large
  one flips the choice to stop (or, where the model chose stop, away from it); the
  reported scores stay the model's."""
  tok, cfg, params, ag, instr, frames, forced = setup
  st = ag.reset(params, instr[:1])
  _, _, info = ag.act(params, st, frames[:1, 0], jax.random.key(0))
  chose_stop = int(info.action[0]) == actions.STOP_INDEX
  bias = -50.0 if chose_stop else 50.0
  biased = agent_lib.Agent(cfg, tok, agent_lib.AgentConfig(max_steps=60, stop_bias=bias))
  _, _, got = biased.act(params, biased.reset(params, instr[:1]), frames[:1, 0], jax.random.key(0))
  assert (int(got.action[0]) == actions.STOP_INDEX) != chose_stop
  np.testing.assert_allclose(got.scores, info.scores, atol=1e-6)


def test_suffix_sized_to_the_instructions_gives_the_same_logits(setup, batched):
  """AgentConfig.suffix_instruction_len shrinks the padded query suffix (and the cache), not
  what the agent computes; an instruction longer than it is refused before anything runs."""
  tok, cfg, params, ag, instr, frames, forced = setup
  _, infos, prims = batched
  n = max(len(i) for i in instr)
  assert n < cfg.max_instruction_len
  short = agent_lib.Agent(cfg, tok, agent_lib.AgentConfig(max_steps=60, suffix_instruction_len=n))
  assert short.Ls < ag.Ls and short.S < ag.S
  _, infos_s, prims_s = _run(short, params, instr, frames, forced, [0, 1, 2])
  np.testing.assert_array_equal(prims_s, prims)
  for t in range(F):
    np.testing.assert_array_equal(infos_s[t].queried, infos[t].queried)
    q = np.asarray(infos[t].queried)
    np.testing.assert_allclose(infos_s[t].logits[q], infos[t].logits[q], atol=1e-4)
  acfg = lambda n: agent_lib.AgentConfig(max_steps=60, suffix_instruction_len=n)
  with pytest.raises(ValueError, match='suffix_instruction_len 3'):
    agent_lib.Agent(cfg, tok, acfg(3)).reset(params, instr)
  with pytest.raises(ValueError, match='exceeds the model'):
    agent_lib.Agent(cfg, tok, acfg(cfg.max_instruction_len + 1))


def test_cache_fills_from_its_front(setup, batched):
  """The slots in use are a prefix of the cache (what lets attention read only them): after
  frame t the last one is the ring's frame t, until the ring (C+1 frames) is full; no slot
  past it is ever written."""
  tok, cfg, params, ag, instr, frames, forced = setup
  in_use = lambda st: (np.max(np.where(np.asarray(st.slots.kind) != sequence.PAD, np.arange(ag.S), -1), 1) + 1)
  st = ag.reset(params, instr)
  np.testing.assert_array_equal(in_use(st), ag.P)
  for t in range(ag.R + 1):
    st, _, _ = ag.act(params, st, frames[:, t], jax.random.key(t), jnp.asarray(forced[t]))
    np.testing.assert_array_equal(in_use(st), ag.ring0 + min(t + 1, ag.R) * ag.nh)
  final, _, _ = batched
  np.testing.assert_array_equal(in_use(final), ag.ring0 + ag.R * ag.nh)
  assert ag.ring0 + ag.R * ag.nh <= ag.S < ag.ring0 + ag.R * ag.nh + 8


def test_batched_equals_one_by_one(setup, batched):
  tok, cfg, params, ag, instr, frames, forced = setup
  _, infos, prims = batched
  assert all((i.one_pass == i.queried).all() for i in infos)  # candidate scoring: always one pass
  for b in range(3):
    _, infos_b, prims_b = _run(ag, params, instr, frames, forced, [b])
    np.testing.assert_array_equal(prims_b[0], prims[b])
    for t in range(F):
      assert infos_b[t].queried[0] == infos[t].queried[b]
      assert infos_b[t].action[0] == infos[t].action[b]
      if infos[t].queried[b]:
        np.testing.assert_allclose(infos_b[t].logits[0], infos[t].logits[b], atol=1e-4)


def test_forward_primitives_follow_forced_actions(setup, batched):
  tok, cfg, params, ag, instr, frames, forced = setup
  _, infos, prims = batched
  table = actions.primitives_table(cfg.actions)
  for b in range(3):
    queue = []
    for t in range(F):
      if infos[t].queried[b]:
        assert not queue
        queue = [p for p in table[forced[t, b]] if p >= 0]
      assert prims[b, t] == queue.pop(0)


def test_act_inside_scan_and_step_cap(setup):
  tok, cfg, params, ag, instr, frames, forced = setup
  capped = agent_lib.Agent(cfg, tok, agent_lib.AgentConfig(max_steps=4))
  st = capped.reset(params, instr[:2])

  def body(st, xs):
    frame, key = xs
    st, prim, info = capped.act_fn(params, st, frame, key, jnp.full((2,), 1, jnp.int32))
    return st, prim

  keys = jax.random.split(jax.random.key(0), 6)
  st, prims = jax.jit(lambda st: jax.lax.scan(body, st, (jnp.swapaxes(frames[:2, :6], 0, 1), keys)))(st)
  prims = np.asarray(prims).T
  np.testing.assert_array_equal(prims[:, :3], 1)       # forward while under the cap
  np.testing.assert_array_equal(prims[:, 3:], 0)       # forced stop at the cap, then stop
  assert bool(st.done.all()) and (np.asarray(st.steps) == 4).all()


def test_greedy_decoding_matches_argmax_chain(setup):
  tok, cfg, params, ag, instr, frames, forced = setup
  greedy = agent_lib.Agent(cfg, tok, agent_lib.AgentConfig(decode='greedy', max_steps=60))
  st = greedy.reset(params, instr[:1])
  st, prim, info = greedy.act(params, st, frames[:1, 0], jax.random.key(0))
  # Reference: greedy decoding by repeated full forwards.
  ids, msk = helpers.instruction_arrays(cfg, instr[:1])
  hist, cur = helpers.encode_episode(params, cfg, frames[:1, :1], jnp.asarray(ids), jnp.asarray(msk))
  answer = []
  for _ in range(3):
    m = sequence.build_step(greedy.tp, 0, greedy.tp.nav_prompt(instr[0]) + answer, length=L)
    lg, _ = _forward(params, cfg, m, hist, cur)
    answer.append(int(jnp.argmax(lg[0, int((m.kind != sequence.PAD).sum()) - 1, :tok.vocab_size])))
  np.testing.assert_array_equal(np.asarray(info.answer[0, :3]), answer)
  # A random model's free text rarely parses: then it is reported invalid and executes stop.
  if bool(info.invalid[0]):
    assert int(prim[0]) == 0


def test_bad_input_raises_clear_errors(setup):
  tok, cfg, params, ag, instr, frames, forced = setup
  st = ag.reset(params, instr[:2])
  with pytest.raises(ValueError, match=r'\[B,H,W,3\]=\[2,32,32,3\]'):
    ag.act(params, st, frames[:1, 0], jax.random.key(0))
  with pytest.raises(ValueError, match='uint8'):
    ag.act(params, st, frames[:2, 0].astype(jnp.float32), jax.random.key(0))
  with pytest.raises(ValueError, match='empty'):
    ag.reset(params, [instr[0], []])
  with pytest.raises(ValueError, match='max_instruction_len'):
    ag.reset(params, [list(range(5, 5 + cfg.max_instruction_len + 1))])
  with pytest.raises(ValueError, match='max_len'):
    agent_lib.Agent(cfg, tok, agent_lib.AgentConfig(max_steps=10_000))
  with pytest.raises(ValueError, match='decode'):
    agent_lib.AgentConfig(decode='beam')
  with pytest.raises(ValueError, match="stop_bias=-1.0 needs decode='candidates'"):
    agent_lib.AgentConfig(decode='greedy', stop_bias=-1.0)
  with pytest.raises(ValueError, match='stop_bias must be finite, got nan'):
    agent_lib.AgentConfig(stop_bias=float('nan'))
  for bad in (-0.5, float('nan'), float('inf')):
    with pytest.raises(ValueError, match=f'temperature must be a finite number >= 0, got {bad}'):
      agent_lib.AgentConfig(temperature=bad)


def test_decode_stops_at_eos_and_skips_the_last_forward():
  """agent.decode: rows that end give pad; the loop stops once all rows ended; the LLM
  (here a toy forward that counts its calls) never runs on the last token picked."""
  eos, pad, v = 1, 0, 8
  # Row 0 emits 5, 6, eos; row 1 emits 4, eos; forward i returns the logits for token i + 1.
  plan = jnp.array([[5, 6, eos, 3, 3], [4, eos, 3, 3, 3]])
  onehot = lambda ids: jax.nn.one_hot(ids, v) * 10.0
  pick = lambda lg, _: jnp.argmax(lg, -1).astype(jnp.int32)

  def forward(i, tok, real, calls):
    return calls + 1, onehot(plan[:, i + 1])

  run = jax.jit(lambda: agent_lib.decode(onehot(plan[:, 0]), forward, jnp.int32(0), 5,
                                         jnp.zeros((2,), bool), eos, pad, pick, jax.random.key(0)))
  toks, calls = run()
  np.testing.assert_array_equal(toks, [[5, 6, eos, pad, pad], [4, eos, pad, pad, pad]])
  assert int(calls) == 2  # forwards on tokens 0 and 1; token 2 (the last eos) is not run
  # A row that is ended from the start gives only padding; no eos: all `length` tokens, length-1 calls.
  same = onehot(jnp.array([3, 3]))
  toks, calls = jax.jit(lambda: agent_lib.decode(same, lambda i, t, r, c: (c + 1, same), jnp.int32(0), 4,
                                                 jnp.array([False, True]), eos, pad, pick,
                                                 jax.random.key(0)))()
  np.testing.assert_array_equal(toks, [[3, 3, 3, 3], [pad] * 4])
  assert int(calls) == 3


def _bigram_params(params, cfg, chain):
  """Params whose LLM is a bigram model: attention and MLP outputs zeroed, so the hidden
  state at a position is the normed embedding of its token, and the head maps token
  chain[i] to chain[i + 1] (every other token's logits stay near 0)."""
  p = jax.tree_util.tree_map(lambda x: x, params)
  lp = dict(p['llm'])
  for i in range(cfg.llm.depth):
    layer = jax.tree_util.tree_map(lambda x: x, lp[f'layers_{i}'])
    layer['self_attn']['o_proj']['kernel'] = jnp.zeros_like(layer['self_attn']['o_proj']['kernel'])
    layer['mlp']['down_proj']['kernel'] = jnp.zeros_like(layer['mlp']['down_proj']['kernel'])
    lp[f'layers_{i}'] = layer
  emb = np.asarray(lp['embed_tokens']['embedding'])
  head = np.zeros(np.shape(lp['lm_head']['kernel']), np.float32)
  for x, y in zip(chain[:-1], chain[1:]):
    head[:, y] += 20.0 * emb[x] / np.linalg.norm(emb[x])
  lp['lm_head'] = {'kernel': jnp.asarray(head)}
  p['llm'] = lp
  return p


def test_greedy_tree_equals_token_by_token_greedy(setup):
  """AgentConfig.greedy_tree: the answer is exactly the token-by-token greedy answer, both
  where greedy leaves the candidate tree (random weights: the fallback decodes it) and
  where it is a candidate (a bigram model that says one action sentence: no extra pass)."""
  tok, cfg, params, ag, instr, frames, forced = setup
  acfg = lambda tree: agent_lib.AgentConfig(decode='greedy', max_steps=60, greedy_tree=tree)
  tree, plain = agent_lib.Agent(cfg, tok, acfg(True)), agent_lib.Agent(cfg, tok, acfg(False))

  def answers(ag_, p, rows, steps):
    st = ag_.reset(p, [instr[b] for b in rows])
    out = []
    for t in range(steps):
      st, prim, info = ag_.act(p, st, frames[rows, t], jax.random.key(t), jnp.asarray(forced[t, rows]))
      out.append(jax.device_get((info.answer, info.action, info.invalid, prim, info.one_pass, info.queried)))
    return st, out

  def same(x_steps, y_steps):  # answers, actions, invalid flags, primitives
    for x, y in zip(x_steps, y_steps):
      for u, w in zip(x[:4], y[:4]):
        np.testing.assert_array_equal(u, w)

  # Random weights: the greedy answer is free text, not a candidate.
  _, a = answers(tree, params, [0, 1], 3)
  _, b = answers(plain, params, [0, 1], 3)
  same(a, b)
  assert not any(x[4].any() for x in a + b)  # no row answered in one pass
  # A model whose greedy answer is a candidate sentence.
  st = tree.reset(params, [instr[0]])
  last = int(np.asarray(st.sfx.ids)[0, int(st.sfx_last[0])])
  ids, mask = np.asarray(tree.cand_ids), np.asarray(tree.cand_mask)
  pick = next(i for i in range(tree.A) if len(set(ids[i][mask[i]]) | {last}) == mask[i].sum() + 1)
  chain = [last] + [int(x) for x in ids[pick][mask[pick]]]
  bigram = _bigram_params(params, cfg, chain)
  _, a = answers(tree, bigram, [0, 1], 2)
  _, b = answers(plain, bigram, [0, 1], 2)
  same(a, b)
  assert all((x[4] == x[5]).all() for x in a) and a[0][5].all()  # every query in one pass
  assert not any(x[4].any() for x in b)                          # token by token without the tree
  # The in-tree path alone gives it (the token-by-token pass switched off), and on random
  # weights it alone would not (so the fallback is what decoded those).
  class NoFallback(agent_lib.Agent):
    def _tree_fallback(self, miss_B):
      return jnp.zeros((), bool)

  only_tree = NoFallback(cfg, tok, acfg(True))
  _, c = answers(only_tree, bigram, [0, 1], 2)
  same(a, c)
  _, c = answers(only_tree, params, [0, 1], 1)
  assert c[0][2].all()  # random weights: no candidate is the greedy answer
  answer, action, invalid = a[0][:3]
  np.testing.assert_array_equal(answer[:, :mask[pick].sum()], np.broadcast_to(ids[pick][mask[pick]], (2, mask[pick].sum())))
  assert list(action) == [pick, pick] and not invalid.any()
