"""BLEU-4 (Papineni et al., 2002): clipped n-gram precisions, their geometric mean, and the
brevity penalty, at corpus level (sums over all segments before the ratio) as in the
paper and `nltk.translate.bleu_score.corpus_bleu` (no smoothing).

  p_n  = sum_seg sum_ngram min(count_hyp, max_ref count_ref) / sum_seg (#hyp n-grams)
  BP   = 1 if c > r else exp(1 - r / c), c = total hypothesis length, r = sum over segments
         of the reference length closest to the hypothesis length (ties: the shorter)
  BLEU = BP * exp(sum_n w_n log p_n), w_n = 1/4; 0 if any p_n is 0 (or c is 0).

Inputs are token lists; `tokenize` is the word splitter used for instructions
(lower-cased words and single punctuation marks).
"""
from __future__ import annotations

import collections
import math
import re
from typing import Sequence

_WORD = re.compile(r"[a-z0-9]+(?:'[a-z]+)?|[^\sa-z0-9]")


def tokenize(text: str) -> list[str]:
  """'Turn left, then stop.' -> ['turn', 'left', ',', 'then', 'stop', '.']"""
  return _WORD.findall(text.lower())


def ngrams(tokens: Sequence[str], n: int) -> collections.Counter:
  return collections.Counter(tuple(tokens[i:i + n]) for i in range(len(tokens) - n + 1))


def _closest_ref_len(refs: Sequence[Sequence[str]], c: int) -> int:
  return min((abs(len(r) - c), len(r)) for r in refs)[1]


def corpus_stats(references: Sequence[Sequence[Sequence[str]]], hypotheses: Sequence[Sequence[str]],
                 max_n: int = 4) -> dict:
  """Clipped matches and totals per order (lists of max_n ints), hypothesis length c and
  effective reference length r, summed over segments. references[i]: the references of
  hypotheses[i] (at least one)."""
  if len(references) != len(hypotheses):
    raise ValueError(f'need one reference list per hypothesis, got {len(references)} reference lists '
                     f'for {len(hypotheses)} hypotheses')
  if max_n < 1:
    raise ValueError(f'max_n must be >= 1, got {max_n}')
  match, total = [0] * max_n, [0] * max_n
  c = r = 0
  for i, (refs, hyp) in enumerate(zip(references, hypotheses)):
    if isinstance(hyp, str) or not refs or any(isinstance(x, str) for x in refs):
      raise ValueError(f'segment {i}: expected a token list and a non-empty list of reference token '
                       f'lists, got {type(hyp).__name__} and {refs!r:.80}')
    c += len(hyp)
    r += _closest_ref_len(refs, len(hyp))
    for n in range(1, max_n + 1):
      h = ngrams(hyp, n)
      best: collections.Counter = collections.Counter()
      for ref in refs:
        best |= ngrams(ref, n)   # per n-gram: the largest count in any one reference
      match[n - 1] += sum(min(k, best[g]) for g, k in h.items())
      total[n - 1] += max(len(hyp) - n + 1, 0)
  return dict(match=match, total=total, hyp_len=c, ref_len=r)


def bleu_from_stats(stats: dict) -> float:
  """BLEU with uniform weights over the orders in `stats` (see `corpus_stats`)."""
  c, r = stats['hyp_len'], stats['ref_len']
  if c == 0 or any(m == 0 for m in stats['match']):
    return 0.0
  n = len(stats['match'])
  log_p = sum(math.log(m / t) for m, t in zip(stats['match'], stats['total'])) / n
  bp = 1.0 if c > r else math.exp(1.0 - r / c)
  return bp * math.exp(log_p)


def corpus_bleu(references: Sequence[Sequence[Sequence[str]]], hypotheses: Sequence[Sequence[str]],
                max_n: int = 4) -> float:
  """Corpus BLEU-max_n (default BLEU-4) in [0, 1]."""
  return bleu_from_stats(corpus_stats(references, hypotheses, max_n))


def sentence_bleu(references: Sequence[Sequence[str]], hypothesis: Sequence[str], max_n: int = 4) -> float:
  """BLEU of one segment (the corpus formula on a corpus of one; unsmoothed, so 0 whenever
  some order has no match)."""
  return corpus_bleu([references], [hypothesis], max_n)
