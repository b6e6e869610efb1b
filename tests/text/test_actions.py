"""Tests of navid_jax.actions: enumeration, format/parse, primitives, merge, scoring."""
import random
import time

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

from navid_jax import actions as A
from navid_jax.config import ActionConfig
from navid_jax.tokenizer import train_bpe

CFG15 = ActionConfig()
CFG30 = ActionConfig(turn_deg=30)
CFGS = [CFG15, CFG30, ActionConfig(forward_cm=20, turn_deg=10, max_primitives=5)]


# ------------------------------------------------------------------ enumeration

@pytest.mark.parametrize('cfg', CFGS)
def test_enumeration_and_indices(cfg):
  acts = A.all_actions(cfg)
  m = cfg.max_primitives
  assert len(acts) == A.num_actions(cfg) == 1 + 3 * m
  assert acts[A.STOP_INDEX] == A.STOP_ACTION and A.action_index(A.STOP_ACTION, cfg) == A.STOP_INDEX
  assert A.INVALID not in acts
  assert [a.kind for a in acts[1:]] == [A.FORWARD] * m + [A.LEFT] * m + [A.RIGHT] * m
  for i, a in enumerate(acts):
    assert A.action_index(a, cfg) == i and A.action_from_index(i, cfg) == a
  assert A.action_index(A.INVALID, cfg) == A.INVALID_INDEX
  assert A.action_from_index(A.INVALID_INDEX, cfg) == A.INVALID
  with pytest.raises(ValueError, match=str(len(acts))):
    A.action_from_index(len(acts), cfg)
  with pytest.raises(ValueError, match='count=9'):
    A.action_index(A.Action(A.LEFT, 9), cfg)


def test_primitive_ids_are_fixed():
  assert (A.STOP, A.FORWARD, A.LEFT, A.RIGHT) == (0, 1, 2, 3)


@pytest.mark.parametrize('cfg', CFGS)
def test_tables_match_to_primitives(cfg):
  table, counts = A.primitives_table(cfg), A.counts_table(cfg)
  assert table.shape == (A.num_actions(cfg), cfg.max_primitives) and table.dtype == np.int32
  for i, a in enumerate(A.all_actions(cfg)):
    prims = A.to_primitives(a, cfg)
    assert counts[i] == len(prims)
    assert table[i].tolist() == prims + [A.PAD_PRIMITIVE] * (cfg.max_primitives - len(prims))


# ------------------------------------------------------------- format and parse

def test_canonical_sentences():
  assert A.format_action(A.STOP_ACTION) == 'The next action is stop.'
  assert A.format_action(A.Action(A.FORWARD, 3)) == 'The next action is move forward 75 cm.'
  assert A.format_action(A.Action(A.LEFT, 2)) == 'The next action is turn left 30 degrees.'
  assert A.format_action(A.Action(A.RIGHT, 3), CFG30) == 'The next action is turn right 90 degrees.'
  with pytest.raises(ValueError, match='kind=-1'):
    A.format_action(A.INVALID)


@pytest.mark.parametrize('cfg', CFGS)
def test_format_parse_round_trip(cfg):
  sentences = [A.format_action(a, cfg) for a in A.all_actions(cfg)]
  assert len(set(sentences)) == len(sentences)
  for a, s in zip(A.all_actions(cfg), sentences):
    assert A.parse(s, cfg) == a
    assert A.parse(s.upper(), cfg) == a
    assert A.parse_index(s, cfg) == A.action_index(a, cfg)


@given(st.sampled_from([1, 2, 3, 4, 5, 6, 8, 9, 10, 12, 15, 18, 20, 24, 30, 36, 40, 45, 60, 90]),
       st.integers(1, 100), st.integers(1, 6))
@settings(max_examples=60, deadline=None)
def test_round_trip_any_config(turn_deg, forward_cm, m):
  cfg = ActionConfig(forward_cm=forward_cm, turn_deg=turn_deg, max_primitives=m)
  for a in A.all_actions(cfg):
    assert A.parse(A.format_action(a, cfg), cfg) == a


FWD, LFT, RGT, STP, INV = (lambda n: A.Action(A.FORWARD, n)), (lambda n: A.Action(A.LEFT, n)), \
    (lambda n: A.Action(A.RIGHT, n)), A.STOP_ACTION, A.INVALID

WORKED = [
    ('', CFG15, INV),
    ('   \n\t', CFG15, INV),
    ('I am not sure where to go.', CFG15, INV),
    ('move forward.', CFG15, INV),                                # keyword without amount
    ('前进 25 厘米', CFG15, INV),
    ('The next action is turn left 13 degrees.', CFG15, LFT(1)),  # 0.87 -> 1
    ('turn left 13 degrees', CFG30, LFT(1)),                      # 0.43 -> at least 1
    ('turn right 22.5 degrees', CFG15, RGT(2)),                   # half rounds up
    ('turn right 100 degrees', CFG15, RGT(3)),                    # capped
    ('turn left 90 degrees', CFG30, LFT(3)),
    ('turn left 9999999999999999999999999999 degrees', CFG15, LFT(3)),
    ('turn left ' + '9' * 3000 + ' degrees', CFG15, LFT(3)),      # overflows a float
    ('move forward 1e400 cm', CFG15, FWD(3)),
    ('turn left -30 degrees', CFG15, INV),                        # negative
    ('move forward -25 cm', CFG15, INV),
    ('move forward 0 cm', CFG15, INV),                            # zero is not stop
    ('turn right 0 degrees', CFG15, INV),
    ('move forward 1 m', CFG15, FWD(3)),                          # 100 cm -> capped
    ('move forward 0.5 m', CFG15, FWD(2)),
    ('move forward 0.25 meters', CFG15, FWD(1)),
    ('move forward 5 cm', CFG15, FWD(1)),
    ('move forward 60 cm', CFG15, FWD(2)),                        # 2.4 -> 2
    ('Move Forward 50CM', CFG15, FWD(2)),
    ('forward by 75', CFG15, FWD(3)),                             # no unit: cm
    ('turn left 30°', CFG15, LFT(2)),
    ('move forward 25 cm, then turn left 30 degrees, then stop.', CFG15, FWD(1)),
    ('stop. The next action is move forward 75 cm.', CFG15, STP),  # first wins
    ('turn left -15 degrees and move forward 25 cm', CFG15, INV),  # first decides
    ('move forward and turn right 45 degrees', CFG15, RGT(3)),     # amountless skipped
    ("don't stop", CFG15, STP),
    ('nonstop leftover 30 forwarding 25', CFG15, INV),             # word boundaries
    ('THE NEXT ACTION IS STOP', CFG15, STP),
    ('🤖 turn right 45 degrees 🤖', CFG15, RGT(3)),
]


@pytest.mark.parametrize('text,cfg,expected', WORKED)
def test_worked_cases(text, cfg, expected):
  assert A._parse(text, cfg) == expected   # pylint: disable=protected-access
  assert A.parse(text, cfg) == expected


@pytest.mark.parametrize('value', [None, 25, 3.5, ['stop'], b'turn right 45', bytearray(b'stop')])
def test_non_str_never_raises(value):
  got = A._parse(value, CFG15)   # pylint: disable=protected-access
  assert got == A.INVALID or A.is_valid(got)
  if isinstance(value, (bytes, bytearray)):
    assert got != A.INVALID


def test_ten_megabytes_of_noise_is_bounded():
  rng = np.random.default_rng(0)
  noise = rng.integers(32, 0x3000, size=10 * 2 ** 20).astype('<u4').tobytes().decode('utf-32-le')
  t0 = time.perf_counter()
  assert A.parse(noise) in (A.INVALID,) + A.all_actions()
  assert A.parse('x' * 10 * 2 ** 20) == A.INVALID
  # Only the first MAX_PARSE_CHARS are read: a late action is not seen, an early one is.
  late = 'x ' * (10 * 2 ** 19) + 'turn left 30 degrees'
  assert len(noise) == 10 * 2 ** 20 and len(late) > 10 * 2 ** 20
  assert A.parse(late) == A.INVALID
  assert A.parse('turn left 30 degrees ' + late) == LFT(2)
  assert time.perf_counter() - t0 < 5.0


FRAGMENTS = ['stop', 'STOP', 'forward', 'move forward', 'left', 'turn right', 'right', 'by',
             'cm', 'm', 'meters', 'degrees', '°', '-', '+', '.', 'e', 'e9', '0', '25', '1e400',
             ' ', '\n', 'The next action is ', 'ſtop', '٣', '𝟐𝟓', '\x00', '\u200b']
NUMBERS = st.one_of(st.integers(-10 ** 30, 10 ** 30).map(str),
                    st.floats(allow_nan=True, allow_infinity=True).map(repr))
PIECES = st.one_of(st.sampled_from(FRAGMENTS), NUMBERS, st.text(max_size=6))
TEXTS = st.one_of(st.text(), st.lists(PIECES, max_size=30).map(''.join),
                  st.lists(PIECES, max_size=30).map(' '.join))


@given(TEXTS, st.sampled_from(CFGS))
@settings(max_examples=400, deadline=None)
def test_parse_is_total(text, cfg):
  got = A._parse(text, cfg)   # pylint: disable=protected-access  # no safety net
  assert A.parse(text, cfg) == got
  assert got == A.INVALID or A.is_valid(got, cfg)
  assert A.parse_index(text, cfg) in range(-1, A.num_actions(cfg))


@given(st.sampled_from(A.all_actions(CFG15)), st.text(max_size=50))
@settings(max_examples=200, deadline=None)
def test_first_action_wins_whatever_follows(a, tail):
  assert A.parse(A.format_action(a) + tail) == a


# ----------------------------------------------------------- primitives, merge

@pytest.mark.parametrize('cfg', CFGS)
def test_merge_inverts_to_primitives(cfg):
  for a in A.all_actions(cfg):
    assert A.merge(A.to_primitives(a, cfg), cfg) == [a]
  assert A.to_primitives(A.INVALID, cfg) == []


def test_merge_splits_long_runs_and_stop_ends():
  assert A.merge([1] * 7 + [2, 2, 3, 1, 0, 1, 1]) == [FWD(3), FWD(3), FWD(1), LFT(2), RGT(1),
                                                      FWD(1), STP]
  assert A.merge([2] * 4, CFG30) == [LFT(3), LFT(1)]
  assert A.merge([]) == []
  with pytest.raises(ValueError, match='primitive id 7'):
    A.merge([1, 7])


PRIMS = st.lists(st.sampled_from([0, 1, 1, 1, 2, 2, 3, 3]), max_size=40)


@given(PRIMS, st.sampled_from(CFGS))
@settings(max_examples=200, deadline=None)
def test_merge_properties(prims, cfg):
  merged = A.merge(prims, cfg)
  used = prims[:prims.index(0) + 1] if 0 in prims else prims
  assert sum((A.to_primitives(a, cfg) for a in merged), []) == used
  assert all(A.is_valid(a, cfg) for a in merged)
  for x, y in zip(merged, merged[1:]):   # greedy: a run only breaks at a full chunk
    assert x.kind != y.kind or x.count == cfg.max_primitives


def _merge_reference(prims, valid, cfg):
  """merge() on a prefix-valid row, laid out as merge_array's (action_T, query_T)."""
  n = int(np.sum(valid))
  action, query = np.full(len(prims), -1, np.int32), np.zeros(len(prims), bool)
  t = 0
  for a in A.merge(list(prims[:n]), cfg):
    action[t], query[t] = A.action_index(a, cfg), True
    t += a.count
  return action, query


@given(st.lists(st.tuples(PRIMS, st.integers(0, 40)), min_size=1, max_size=4),
       st.sampled_from(CFGS))
@settings(max_examples=150, deadline=None)
def test_merge_array_agrees_with_merge(rows, cfg):
  width = max(len(p) for p, _ in rows) + 1
  prims = np.full((len(rows), width), 9, np.int32)     # 9 = junk under padding
  valid = np.zeros((len(rows), width), bool)
  for r, (p, n) in enumerate(rows):
    prims[r, :len(p)] = p
    valid[r, :min(n, len(p))] = True
  action, query = A.merge_array(prims, valid, cfg)
  assert action.shape == query.shape == prims.shape and action.dtype == np.int32
  for r in range(len(rows)):
    ref_a, ref_q = _merge_reference(prims[r], valid[r], cfg)
    np.testing.assert_array_equal(query[r], ref_q)
    np.testing.assert_array_equal(action[r], ref_a)
    one_a, one_q = A.merge_array(prims[r], valid[r], cfg)     # 1-D input too
    np.testing.assert_array_equal(one_a, ref_a)


def test_merge_array_rejects_bad_ids():
  with pytest.raises(ValueError, match=r'\[5\]'):
    A.merge_array(np.array([1, 5]), np.array([True, True]))


# ---------------------------------------------------------- candidate scoring

@pytest.fixture(scope='module')
def tokenizer():
  rng = random.Random(0)
  words = 'walk past the sofa and turn left right at red door stop by bed kitchen'.split()
  texts = [' '.join(rng.choice(words) for _ in range(10)) for _ in range(200)]
  texts += [A.format_action(a, c) for c in CFGS for a in A.all_actions(c)] * 20
  return train_bpe(texts, vocab_size=400)


@pytest.mark.parametrize('cfg', [CFG15, CFG30])
def test_candidate_batch(tokenizer, cfg):
  ids, mask, acts = A.candidate_batch(tokenizer, cfg)
  assert acts == A.all_actions(cfg)
  assert ids.shape == mask.shape and ids.shape[0] == len(acts) and ids.dtype == np.int32
  for i, a in enumerate(acts):
    n = int(mask[i].sum())
    assert mask[i, :n].all() and not mask[i, n:].any()
    assert ids[i, :n].tolist() == A.answer_ids(tokenizer, a, cfg)
    assert ids[i, n - 1] == tokenizer.eos_id and (ids[i, n:] == tokenizer.pad_id).all()
    assert tokenizer.decode(ids[i, :n]) == A.format_action(a, cfg)
    assert A.parse(tokenizer.decode(ids[i]), cfg) == a
  wide, _, _ = A.candidate_batch(tokenizer, cfg, length=ids.shape[1] + 3)
  assert wide.shape[1] == ids.shape[1] + 3
  with pytest.raises(ValueError, match='exceeds length=2'):
    A.candidate_batch(tokenizer, cfg, length=2)


def test_score_candidates_hand_made():
  ids_AL = np.array([[1, 2, 0], [1, 3, 4], [2, 2, 2]], np.int32)
  mask_AL = np.array([[1, 1, 0], [1, 1, 1], [1, 0, 0]], bool)
  rng = np.random.default_rng(0)
  logits_ALV = rng.normal(size=(3, 3, 5)).astype(np.float32)
  logits_ALV[1, np.arange(3), ids_AL[1]] += 6.0      # candidate 1 made likely
  logits_ALV[0, 2, :] = [0, 0, 0, 0, 1e4]            # masked position must not count
  got = np.asarray(A.score_candidates(jnp.asarray(logits_ALV), ids_AL, mask_AL))
  logp = logits_ALV - np.log(np.exp(logits_ALV - logits_ALV.max(-1, keepdims=True)).sum(
      -1, keepdims=True)) - logits_ALV.max(-1, keepdims=True)
  want = [sum(logp[a, l, ids_AL[a, l]] for l in range(3) if mask_AL[a, l]) for a in range(3)]
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  assert int(np.argmax(got)) == 1
  # log-probs in give the same scores; leading batch axes broadcast; jit == no jit.
  np.testing.assert_allclose(A.score_candidates(jax.nn.log_softmax(logits_ALV), ids_AL, mask_AL),
                             got, rtol=1e-5, atol=1e-5)
  batch = np.stack([logits_ALV, logits_ALV[::-1]])
  scored = jax.jit(A.score_candidates)(batch, ids_AL, mask_AL)
  assert scored.shape == (2, 3)
  np.testing.assert_allclose(scored[0], got, rtol=1e-5, atol=1e-5)
  assert scored.dtype == jnp.float32


def test_score_candidates_picks_argmax_answer(tokenizer):
  ids, mask, acts = A.candidate_batch(tokenizer, CFG15)
  target = 5
  logits = np.zeros(ids.shape + (tokenizer.vocab_size,), np.float32)
  # The model "prefers" the target's tokens wherever they appear, position by position.
  logits[np.arange(ids.shape[0])[:, None], np.arange(ids.shape[1])[None], ids[target][None]] = 4.0
  scores = A.score_candidates(logits.astype(jnp.bfloat16), ids, mask)
  assert acts[int(jnp.argmax(scores))] == acts[target] == LFT(2)
