"""Candidate scoring modes (`actions.score_candidates`): sum, mean (length-normalised) and
trie (decoding constrained to the candidates), and the agent's `AgentConfig.score`."""
import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navid_jax import actions as A
from navid_jax import agent as agent_lib

_spec = importlib.util.spec_from_file_location('helpers', pathlib.Path(__file__).parents[1] / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)


@pytest.fixture(scope='module')
def cands():
  tok = helpers.tokenizer()
  ids, mask, acts = A.candidate_batch(tok, length=12)
  return tok, ids, mask, A.candidate_siblings(ids, mask)


def _prefix_logits(ids, mask, vocab, seed=0):
  """Aligned logits [A, L, V] that depend only on each candidate's prefix (as a causal model's
  do: candidates sharing tokens 0..l-1 get the same distribution for token l)."""
  rng = np.random.default_rng(seed)
  table, out = {}, np.zeros(ids.shape + (vocab,), np.float32)
  for a in range(ids.shape[0]):
    for l in range(ids.shape[1]):
      key = tuple(ids[a, :l])
      if key not in table:
        table[key] = rng.normal(0, 2, vocab).astype(np.float32)
      out[a, l] = table[key]
  return out


def test_siblings_are_the_trie_choices(cands):
  tok, ids, mask, sib = cands
  n_sib = (sib >= 0).sum(-1)
  stop, fwd1, left1 = 0, 1, 4
  words = lambda a: [tok.decode([int(i)]).strip() for i in ids[a][mask[a]]]
  # 'The next action is' is shared by all: no choice; then stop / move / turn.
  k = words(stop).index('stop')
  assert (n_sib[stop, :k] == 1).all() and n_sib[stop, k] == 3
  # After 'turn': left / right, then 15 / 30 / 45; 'degrees', '.', </s> are fixed.
  j = words(left1).index('left')
  assert n_sib[left1, j] == 2 and n_sib[left1, j + 1] == 3 and (n_sib[left1, j + 2:][mask[left1, j + 2:]] == 1).all()
  # 'forward' after 'move' is fixed.
  assert n_sib[fwd1, words(fwd1).index('forward')] == 1
  assert (sib[..., 0][mask] == ids[mask]).all()          # own token first
  assert (n_sib[~mask] == 0).all()


def test_trie_scores_are_the_constrained_distribution(cands):
  tok, ids, mask, sib = cands
  lg = _prefix_logits(ids, mask, tok.vocab_size)
  trie = np.asarray(A.score_candidates(jnp.asarray(lg), ids, mask, 'trie', sib))
  np.testing.assert_allclose(np.exp(trie).sum(), 1.0, rtol=1e-5)
  # By hand for 'stop': softmax over {stop, move, turn} at the divergence point only.
  k = [tok.decode([int(i)]).strip() for i in ids[0][mask[0]]].index('stop')
  choice = [int(ids[0, k]), int(ids[1, k]), int(ids[4, k])]
  want = lg[0, k, choice[0]] - np.log(np.exp(lg[0, k, choice]).sum())
  np.testing.assert_allclose(trie[0], want, rtol=1e-5)
  # Making a fixed token unlikely (the 'forward' after 'move', one sibling: the under-trained
  # model's case) lowers 'sum' for the three forward answers and leaves 'trie' unchanged.
  lg2 = lg.copy()
  f = [tok.decode([int(i)]).strip() for i in ids[1][mask[1]]].index('forward')
  lg2[1:4, f, ids[1, f]] = -50.0
  np.testing.assert_allclose(np.asarray(A.score_candidates(jnp.asarray(lg2), ids, mask, 'trie', sib)), trie,
                             rtol=1e-5, atol=1e-5)
  s0 = np.asarray(A.score_candidates(jnp.asarray(lg), ids, mask, 'sum'))
  s2 = np.asarray(A.score_candidates(jnp.asarray(lg2), ids, mask, 'sum'))
  assert (s2[1:4] < s0[1:4] - 20).all() and np.allclose(s2[[0] + list(range(4, 10))], s0[[0] + list(range(4, 10))])


def test_sum_and_mean(cands):
  tok, ids, mask, sib = cands
  lg = _prefix_logits(ids, mask, tok.vocab_size, seed=1)
  logp = jax.nn.log_softmax(jnp.asarray(lg), -1)
  per = np.take_along_axis(np.asarray(logp), ids[..., None], -1)[..., 0] * mask
  s = np.asarray(A.score_candidates(jnp.asarray(lg), ids, mask, 'sum'))
  m = np.asarray(A.score_candidates(jnp.asarray(lg), ids, mask, 'mean'))
  np.testing.assert_allclose(s, per.sum(-1), rtol=1e-5)
  np.testing.assert_allclose(m, per.sum(-1) / mask.sum(-1), rtol=1e-5)
  # jit and a leading batch axis
  bat = jnp.stack([jnp.asarray(lg)] * 2)
  out = jax.jit(lambda x: A.score_candidates(x, ids, mask, 'trie', sib))(bat)
  assert out.shape == (2, ids.shape[0])


def test_bad_modes_raise(cands):
  tok, ids, mask, sib = cands
  lg = jnp.zeros(ids.shape + (tok.vocab_size,))
  with pytest.raises(ValueError, match='siblings'):
    A.score_candidates(lg, ids, mask, 'trie')
  with pytest.raises(ValueError, match="'best'"):
    A.score_candidates(lg, ids, mask, 'best')
  with pytest.raises(ValueError, match='score'):
    agent_lib.AgentConfig(score='best')


# ------------------------------------------------------------ candidate layout (the agent's pass)

def test_candidate_layout_hand_made():
  """Three answers '1 2 9', '1 3 4 9', '1 3 5 9': every token but each answer's last, the
  shared '1' once; with choices_only the trie nodes a choice is predicted from ('1' for 2/3,
  '1 3' for 4/5), each once, with the bit set of the answers through it."""
  ids = np.array([[1, 2, 9, 0], [1, 3, 4, 9], [1, 3, 5, 9]], np.int32)
  mask = ids > 0
  full = A.candidate_layout(ids, mask, share_prefix=True)
  assert full.ids.tolist() == [1, 2, 3, 4, 3, 5] and full.depth.tolist() == [1, 2, 2, 3, 2, 3]
  assert full.cand.tolist() == [0b111, 0b001, 0b010, 0b010, 0b100, 0b100]
  assert full.src.tolist() == [[0, 1, 2, 0], [0, 1, 3, 4], [0, 1, 5, 6]]
  flat = A.candidate_layout(ids, mask, share_prefix=False)
  assert len(flat.ids) == int((mask.sum(1) - 1).sum()) == 8
  pruned = A.candidate_layout(ids, mask, choices_only=True)
  assert pruned.ids.tolist() == [1, 3] and pruned.depth.tolist() == [1, 2]
  assert pruned.cand.tolist() == [0b111, 0b110]
  assert pruned.src.tolist() == [[0, 1, 0, 0], [0, 1, 2, 0], [0, 1, 2, 0]]
  with pytest.raises(ValueError, match='33 answer candidates'):
    A.candidate_layout(np.ones((33, 2), np.int32), np.ones((33, 2), bool))


def test_candidate_layout_masks_and_scores(cands):
  """On the real answers: under sequence.attention_mask each layout token sees exactly the
  tokens before it on its own answers' path (its prefix in the trie), and logits gathered
  through `src` from per-prefix logits give the 'trie' scores of the full aligned logits,
  pruned or not (the 'sum' scores too, where every token is fed)."""
  from navid_jax import sequence
  tok, ids, mask, sib = cands
  lens = mask.sum(1)
  lg = _prefix_logits(ids, mask, tok.vocab_size, seed=3)
  ref = {m: np.asarray(A.score_candidates(jnp.asarray(lg), ids, mask, m, sib)) for m in ('trie', 'sum')}
  for share, choices in ((True, False), (False, False), (True, True)):
    lay = A.candidate_layout(ids, mask, share, choices)
    n = len(lay.ids)
    # the prefix (token ids up to and including it) each layout token stands for
    pre = [None] * n
    for a in range(ids.shape[0]):
      for l in range(1, lens[a]):
        if lay.src[a, l]:
          pre[lay.src[a, l] - 1] = tuple(ids[a, :l])
    assert all(p is not None and p[-1] == i and len(p) == d for p, i, d in zip(pre, lay.ids, lay.depth))
    meta = sequence.TokenMeta(None, None, None, None, np.full((n,), sequence.BRANCH), np.zeros(n, np.int32),
                              np.zeros(n, np.int32), lay.cand, lay.depth, None, None)
    got = np.asarray(sequence.attention_mask(meta, meta, 4))
    through = lambda j: {a for a in range(ids.shape[0]) if (int(lay.cand[j]) >> a) & 1}
    for q in range(n):
      for k in range(n):
        want = pre[k] == pre[q][:len(pre[k])] and through(q) <= through(k)
        assert got[q, k] == want, (share, choices, q, k)
    # rows: [the suffix's last token's logits (those of the empty prefix), each layout token's]
    rows = np.stack([lg[0, 0]] + [lg[[a for a in range(ids.shape[0]) if tuple(ids[a, :len(p)]) == p][0], len(p)]
                                  for p in pre])
    aligned = rows[lay.src]
    modes = ('trie',) if choices else ('trie', 'sum')
    for m in modes:
      np.testing.assert_allclose(np.asarray(A.score_candidates(jnp.asarray(aligned), ids, mask, m, sib)), ref[m],
                                 rtol=1e-5, atol=1e-5)
