"""BLEU-4 (`navid_jax.bleu`) against hand-computed values and NLTK's documented ones
(nltk itself is not a dependency; where it is installed, against it too)."""
import math

import pytest

from navid_jax import bleu

# NLTK's corpus_bleu / sentence_bleu docstring example (case-sensitive tokens).
HYP1 = ('It is a guide to action which ensures that the military always obeys the commands of the party').split()
REF1 = [s.split() for s in (
    'It is a guide to action that ensures that the military will forever heed Party commands',
    'It is the guiding principle which guarantees the military forces always being under the command of the Party',
    'It is the practical guide for the army always to heed the directions of the party')]
HYP2 = 'he read the book because he was interested in world history'.split()
REF2 = ['he was interested in world history because he read the book'.split()]


def test_hand_computed():
  # p1 = 5/6 (the second 'the' is clipped), p2 = 3/5, p3 = 2/4, p4 = 1/3; c = r = 6, BP = 1.
  hyp, ref = 'the cat sat on the mat'.split(), 'the cat sat on a mat'.split()
  st = bleu.corpus_stats([[ref]], [hyp])
  assert st == dict(match=[5, 3, 2, 1], total=[6, 5, 4, 3], hyp_len=6, ref_len=6)
  assert bleu.sentence_bleu([ref], hyp) == pytest.approx((5 / 6 * 3 / 5 * 2 / 4 * 1 / 3) ** 0.25, rel=1e-12)
  # Brevity penalty: c = 4 < r = 6 -> exp(1 - 6/4); every n-gram of the hypothesis matches.
  short = 'the cat sat on'.split()
  assert bleu.sentence_bleu([ref], short) == pytest.approx(math.exp(1 - 6 / 4), rel=1e-12)
  # Longer than the reference: no penalty; the closest reference length is the effective one.
  assert bleu.corpus_stats([[ref, ref + ['x'] * 10]], [ref + ['a']])['ref_len'] == 6
  assert bleu.corpus_stats([['a b'.split(), 'a b c d'.split()]], ['a b c'.split()])['ref_len'] == 2  # tie: shorter
  # An order with no match gives 0 (no smoothing); corpus level sums before the ratio.
  assert bleu.sentence_bleu([ref], 'mat on sat cat'.split()) == 0.0
  pair = bleu.corpus_stats([[ref], [ref]], [hyp, short])
  assert pair['match'] == [9, 6, 4, 2] and pair['total'] == [10, 8, 6, 4] and pair['hyp_len'] == 10


def test_nltk_documented_values():
  assert bleu.corpus_bleu([REF1, REF2], [HYP1, HYP2]) == pytest.approx(0.5920778868801042, rel=1e-12)
  assert bleu.sentence_bleu(REF1, HYP1) == pytest.approx(0.5045666840058485, rel=1e-12)
  nltk = pytest.importorskip('nltk.translate.bleu_score')
  assert bleu.corpus_bleu([REF1, REF2], [HYP1, HYP2]) == pytest.approx(nltk.corpus_bleu([REF1, REF2], [HYP1, HYP2]))


def test_tokenize_and_errors():
  assert bleu.tokenize("Turn LEFT, then stop. Don't") == ['turn', 'left', ',', 'then', 'stop', '.', "don't"]
  assert bleu.corpus_bleu([[['a']]], [[]]) == 0.0
  with pytest.raises(ValueError, match='one reference list per hypothesis'):
    bleu.corpus_bleu([[['a']]], [['a'], ['b']])
  with pytest.raises(ValueError, match='segment 0'):
    bleu.corpus_bleu([['a b']], [['a']])   # references given as strings, not token lists
