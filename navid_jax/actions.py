"""Language actions: the action set, its canonical sentences, a total parser, primitive
queues, the expert-sequence merge, and batched scoring of every valid answer.

Axis legend: A actions (valid ones, `num_actions(cfg)`), L answer tokens, V vocab,
T primitive steps, M = cfg.max_primitives.

An action is `Action(kind, count)`: `kind` is a primitive id shared with the simulator
(STOP=0, FORWARD=1, LEFT=2, RIGHT=3) and `count` the number of primitives it runs
(1..M; stop is one STOP primitive). JAX code carries actions as int32 indices into the
fixed enumeration of `all_actions(cfg)`:

    0            stop
    1 .. M       move forward 1..M primitives   (25/50/75 cm by default)
    M+1 .. 2M    turn left 1..M primitives      (15/30/45 degrees by default)
    2M+1 .. 3M   turn right 1..M primitives
    INVALID_INDEX = -1 for `INVALID` (an unparseable answer; never in the enumeration)

`primitives_table(cfg)[i]` is the primitive queue of action i, padded with -1, and
`counts_table(cfg)[i]` its length, so the agent turns an action id into primitives on
device with a gather.
"""
from __future__ import annotations

import math
import re
from typing import TYPE_CHECKING, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from navid_jax.config import ActionConfig

if TYPE_CHECKING:
  from navid_jax.tokenizer import Tokenizer

# Primitive ids, fixed by value and shared with the simulator.
STOP, FORWARD, LEFT, RIGHT = 0, 1, 2, 3
KIND_NAMES = {STOP: 'stop', FORWARD: 'forward', LEFT: 'left', RIGHT: 'right'}
INVALID_KIND = -1
INVALID_INDEX = -1
PAD_PRIMITIVE = -1
ANSWER_PREFIX = 'The next action is '
# parse() reads at most this many leading characters; an answer is a dozen tokens.
MAX_PARSE_CHARS = 4096


class Action(NamedTuple):
  """`kind`: STOP/FORWARD/LEFT/RIGHT (or INVALID_KIND); `count`: primitives it runs."""
  kind: int
  count: int


INVALID = Action(INVALID_KIND, 0)
STOP_ACTION = Action(STOP, 1)
STOP_INDEX = 0   # STOP_ACTION's index in all_actions(cfg), for every cfg: the label of a stop


def num_actions(cfg: ActionConfig = ActionConfig()) -> int:
  """Number of valid actions A = 1 + 3 * max_primitives (10 by default)."""
  return 1 + 3 * cfg.max_primitives


def all_actions(cfg: ActionConfig = ActionConfig()) -> tuple[Action, ...]:
  """The fixed enumeration: stop, forward 1..M, left 1..M, right 1..M (INVALID excluded)."""
  m = cfg.max_primitives
  return (STOP_ACTION,) + tuple(Action(k, c) for k in (FORWARD, LEFT, RIGHT)
                                for c in range(1, m + 1))


def is_valid(a: Action, cfg: ActionConfig = ActionConfig()) -> bool:
  """True for a member of `all_actions(cfg)`."""
  if a.kind == STOP:
    return a.count == 1
  return a.kind in (FORWARD, LEFT, RIGHT) and 1 <= a.count <= cfg.max_primitives


def action_index(a: Action, cfg: ActionConfig = ActionConfig()) -> int:
  """Index of `a` in `all_actions(cfg)`; INVALID -> INVALID_INDEX. Other non-members raise."""
  if a == INVALID:
    return INVALID_INDEX
  if not is_valid(a, cfg):
    raise ValueError(f'{a} is not an action of {cfg}; expected stop count 1 or '
                     f'forward/left/right count in 1..{cfg.max_primitives}')
  if a.kind == STOP:
    return 0
  return 1 + (a.kind - FORWARD) * cfg.max_primitives + (a.count - 1)


def action_from_index(i: int, cfg: ActionConfig = ActionConfig()) -> Action:
  """Inverse of `action_index`: 0..A-1 -> action, INVALID_INDEX -> INVALID; else raises."""
  i = int(i)
  if i == INVALID_INDEX:
    return INVALID
  acts = all_actions(cfg)
  if not 0 <= i < len(acts):
    raise ValueError(f'action index {i} out of range; expected -1 or 0..{len(acts) - 1}')
  return acts[i]


def amount(a: Action, cfg: ActionConfig = ActionConfig()) -> int:
  """Distance in cm (forward) or angle in degrees (turns); 0 for stop."""
  if not is_valid(a, cfg):
    raise ValueError(f'{a} has no amount: not a valid action of {cfg}')
  if a.kind == STOP:
    return 0
  return a.count * (cfg.forward_cm if a.kind == FORWARD else cfg.turn_deg)


def format_action(a: Action, cfg: ActionConfig = ActionConfig()) -> str:
  """The one canonical answer sentence of a valid action, e.g.
  'The next action is move forward 75 cm.', 'The next action is turn left 30 degrees.',
  'The next action is stop.'. INVALID and non-members raise ValueError."""
  if not is_valid(a, cfg):
    raise ValueError(f'cannot format {a}: not a valid action of {cfg}')
  if a.kind == STOP:
    body = 'stop'
  elif a.kind == FORWARD:
    body = f'move forward {amount(a, cfg)} cm'
  else:
    body = f'turn {KIND_NAMES[a.kind]} {amount(a, cfg)} degrees'
  return f'{ANSWER_PREFIX}{body}.'


# ----------------------------------------------------------------------------- parsing

_NUM = r'[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:e[-+]?[0-9]+)?'
_LEN_UNIT = r'centimet(?:er|re)s?|cm|millimet(?:er|re)s?|mm|met(?:er|re)s?|m'
_DEG_UNIT = r'degrees?|deg|°'
_ACTION_RE = re.compile(
    r'\b(?:(?P<stop>stop)\b'
    rf'|forward\s*(?:by\s+)?(?P<dist>{_NUM})\s*(?:(?P<unit>{_LEN_UNIT})\b)?'
    rf'|(?P<turn>left|right)\s*(?:by\s+)?(?P<angle>{_NUM})\s*(?:(?:{_DEG_UNIT})\b)?)',
    re.IGNORECASE | re.ASCII)


def _unit_scale(unit: str | None) -> float:
  if unit is None:
    return 1.0
  u = unit.lower()
  if u.startswith('c'):
    return 1.0
  if u == 'mm' or u.startswith('milli'):
    return 0.1
  return 100.0


def _quantise(value: float, step: int, max_primitives: int) -> int | None:
  """Round-half-up of value/step, clamped to 1..max_primitives; None for value <= 0."""
  if not value > 0:            # zero, negative and NaN
    return None
  ratio = min(value / step, max_primitives + 1.0)  # inf/huge capped before rounding
  return int(min(max(math.floor(ratio + 0.5), 1), max_primitives))


def parse(text: str, cfg: ActionConfig = ActionConfig()) -> Action:
  """Parse a model answer into a valid action or INVALID. Total: never raises.

  Rules, in order:
  * Bounded work: only the first MAX_PARSE_CHARS (4096) characters are read; a non-str
    input is INVALID (bytes are decoded as UTF-8 with replacement first). An action
    beyond the first 4096 characters is not seen.
  * Matching is case-insensitive with ASCII digits and word boundaries. An action phrase
    is one of: the word `stop`; `forward [by] NUMBER [UNIT]`; `left|right [by] NUMBER
    [degrees|degree|deg|°]`. The leading 'The next action is', 'move' and 'turn' are
    optional. A keyword without a number ('move forward.') is not a phrase and is skipped.
  * Several phrases: the first (leftmost) one wins, whatever follows, even if it is
    INVALID by the rules below. No negation handling: "don't stop" is stop.
  * No phrase at all (empty, whitespace, noise, other languages): INVALID.
  * Amounts are quantised to primitives: n = round-half-up(amount / step), at least 1,
    at most max_primitives (step = forward_cm or turn_deg). So with turn_deg=15,
    13 degrees -> 1, 22.5 -> 2, 100 -> 3; huge numbers (incl. ones that overflow a
    float) -> max_primitives.
  * NUMBER: ASCII decimal with optional sign, fraction and exponent ('25', '0.5',
    '1e3'); '25,000' reads as 25.
  * Forward units: cm (default, also no unit), mm, m/meter(s)/metre(s). 'move forward
    1 m' = 100 cm -> capped at 3 primitives; '0.5 m' -> 2.
  * A zero or negative amount is INVALID (zero is a no-op, not a stop, and a sign is
    not part of the language: 'turn left -30' is not read as right).
  """
  try:
    return _parse(text, cfg)
  except Exception:  # pylint: disable=broad-except
    # A safety net only: tests fuzz `_parse` directly and require it never to raise.
    return INVALID


def _parse(text: str, cfg: ActionConfig) -> Action:
  if isinstance(text, (bytes, bytearray)):
    text = bytes(text[:4 * MAX_PARSE_CHARS]).decode('utf-8', 'replace')
  if not isinstance(text, str):
    return INVALID
  m = _ACTION_RE.search(text, 0, MAX_PARSE_CHARS)
  if m is None:
    return INVALID
  if m.group('stop'):
    return STOP_ACTION
  if m.group('turn'):
    kind = LEFT if m.group('turn').lower() == 'left' else RIGHT
    value, step = float(m.group('angle')), cfg.turn_deg
  else:
    kind = FORWARD
    value, step = float(m.group('dist')) * _unit_scale(m.group('unit')), cfg.forward_cm
  n = _quantise(value, step, cfg.max_primitives)
  return INVALID if n is None else Action(kind, n)


def parse_index(text: str, cfg: ActionConfig = ActionConfig()) -> int:
  """`action_index(parse(text, cfg), cfg)`: 0..A-1, or INVALID_INDEX."""
  return action_index(parse(text, cfg), cfg)


# ---------------------------------------------------------------------- primitives

def to_primitives(a: Action, cfg: ActionConfig = ActionConfig()) -> list[int]:
  """Primitive queue of an action: stop -> [STOP], forward 3 -> [1, 1, 1]; INVALID -> []
  (the caller decides what an unparseable answer does). Other non-members raise."""
  if a == INVALID:
    return []
  if not is_valid(a, cfg):
    raise ValueError(f'cannot expand {a}: not a valid action of {cfg}')
  return [a.kind] * a.count


def merge(primitives: Sequence[int], cfg: ActionConfig = ActionConfig()) -> list[Action]:
  """Expert primitives -> language actions, as the public NaVid data was made.

  Runs of one kind are merged greedily into chunks of at most max_primitives (a run of
  7 forwards with M=3 -> forward 3, forward 3, forward 1). STOP becomes the stop action
  and ends the sequence: primitives after it are ignored. Ids outside 0..3 raise.
  `merge(to_primitives(a)) == [a]` for every valid a.
  """
  out: list[Action] = []
  for p in primitives:
    p = int(p)
    if p not in KIND_NAMES:
      raise ValueError(f'primitive id {p} invalid; expected one of {sorted(KIND_NAMES)}')
    if p == STOP:
      out.append(STOP_ACTION)
      break
    if out and out[-1].kind == p and out[-1].count < cfg.max_primitives:
      out[-1] = Action(p, out[-1].count + 1)
    else:
      out.append(Action(p, 1))
  return out


def kinds_of(indices, cfg: ActionConfig = ActionConfig()) -> np.ndarray:
  """The kind (STOP/FORWARD/LEFT/RIGHT) of each action index, INVALID_KIND for
  INVALID_INDEX; same shape as `indices` (host side)."""
  table = np.array([a.kind for a in all_actions(cfg)] + [INVALID_KIND], np.int32)  # [-1]: INVALID_INDEX
  return table[np.asarray(indices, np.int64)]


def mirror_primitives(prims) -> np.ndarray:
  """Primitive ids of the mirrored world: LEFT and RIGHT swapped, the rest (STOP, FORWARD,
  PAD_PRIMITIVE) kept; the dtype kept (host side)."""
  p = np.asarray(prims)
  return np.where(p == LEFT, RIGHT, np.where(p == RIGHT, LEFT, p)).astype(p.dtype)


def mirror_table(cfg: ActionConfig = ActionConfig()) -> np.ndarray:
  """int32 [A]: the index of each action in the mirrored world (left and right swapped, the
  count kept; stop and forward unchanged). An involution."""
  swap = {LEFT: RIGHT, RIGHT: LEFT}
  return np.array([action_index(Action(swap.get(a.kind, a.kind), a.count), cfg) for a in all_actions(cfg)],
                  np.int32)


def primitives_table(cfg: ActionConfig = ActionConfig()) -> np.ndarray:
  """int32[A, M]: row i is the primitive queue of action i, padded with PAD_PRIMITIVE."""
  table = np.full((num_actions(cfg), cfg.max_primitives), PAD_PRIMITIVE, np.int32)
  for i, a in enumerate(all_actions(cfg)):
    table[i, :a.count] = a.kind
  return table


def counts_table(cfg: ActionConfig = ActionConfig()) -> np.ndarray:
  """int32[A]: number of primitives of each action (stop: 1)."""
  return np.array([a.count for a in all_actions(cfg)], np.int32)


def merge_array(prims_T: np.ndarray, valid_T: np.ndarray,
                cfg: ActionConfig = ActionConfig()) -> tuple[np.ndarray, np.ndarray]:
  """Vectorised `merge` for the data pipeline, over the last axis (any leading batch axes).

  prims_T int[..., T] expert primitive per step, valid_T bool[..., T] (False = padding).
  Returns (action_T int32[..., T], query_T bool[..., T]): query_T[t] is True where a
  language action starts at step t (the agent is queried with frame t as the current
  frame) and action_T[t] is that action's index; elsewhere action_T is INVALID_INDEX.
  Steps after the first valid STOP are not used; an invalid step breaks a run. Valid
  steps with ids outside 0..3 raise. Agrees with `merge` on each row's used steps.
  """
  prims = np.asarray(prims_T, np.int64)
  valid = np.broadcast_to(np.asarray(valid_T, bool), prims.shape)
  bad = valid & ((prims < STOP) | (prims > RIGHT))
  if bad.any():
    raise ValueError(f'primitive ids {sorted(set(prims[bad].tolist()))[:8]} invalid; '
                     f'expected 0..3 where valid')
  t = np.arange(prims.shape[-1])
  is_stop = valid & (prims == STOP)
  stops_before = np.cumsum(is_stop, axis=-1) - is_stop       # stops strictly before t
  used = valid & (stops_before == 0)
  prev = np.concatenate([np.full(prims.shape[:-1] + (1,), -2), prims[..., :-1]], axis=-1)
  prev_used = np.concatenate([np.zeros(prims.shape[:-1] + (1,), bool), used[..., :-1]], -1)
  run_start = used & (~prev_used | (prev != prims))   # a used STOP is always last
  start_t = np.maximum.accumulate(np.where(run_start, t, 0), axis=-1)
  query = used & ((t - start_t) % cfg.max_primitives == 0)
  # Chunk length = min(M, steps left in the run): the run's last step is the first
  # run end at or after t (reverse running minimum).
  next_start = np.concatenate([run_start[..., 1:] | ~used[..., 1:],
                               np.ones(prims.shape[:-1] + (1,), bool)], axis=-1)
  run_end = used & next_start
  big = prims.shape[-1]
  end_t = np.flip(np.minimum.accumulate(np.flip(np.where(run_end, t, big), -1), axis=-1), -1)
  count = np.minimum(end_t - t + 1, cfg.max_primitives)
  m = cfg.max_primitives
  index = np.where(prims == STOP, 0, 1 + (prims - FORWARD) * m + (count - 1))
  action = np.where(query, index, INVALID_INDEX).astype(np.int32)
  return action, query


# ----------------------------------------------------------------- candidate scoring

def answer_ids(tokenizer: 'Tokenizer', a: Action,
               cfg: ActionConfig = ActionConfig()) -> list[int]:
  """Token ids of the answer of `a`: format_action(a) then eos (no bos). The one encoding
  of an answer, used for training targets and for candidate scoring alike."""
  return tokenizer.encode(format_action(a, cfg), add_eos=True)


def candidate_batch(tokenizer: 'Tokenizer', cfg: ActionConfig = ActionConfig(),
                    length: int | None = None
                    ) -> tuple[np.ndarray, np.ndarray, tuple[Action, ...]]:
  """Every valid answer, tokenized and padded, in `all_actions(cfg)` order.

  Returns (ids int32[A, L], mask bool[A, L], actions): row i is `answer_ids` of
  actions[i] padded with the tokenizer's pad id; mask is True on real tokens (incl. eos).
  L = `length` if given (ValueError if an answer is longer), else the longest answer.
  """
  acts = all_actions(cfg)
  rows = [answer_ids(tokenizer, a, cfg) for a in acts]
  longest = max(len(r) for r in rows)
  if length is None:
    length = longest
  elif longest > length:
    raise ValueError(f'answer length {longest} exceeds length={length}; raise max_answer_len')
  ids = np.full((len(acts), length), tokenizer.pad_id, np.int32)
  mask = np.zeros((len(acts), length), bool)
  for i, r in enumerate(rows):
    ids[i, :len(r)] = r
    mask[i, :len(r)] = True
  return ids, mask, acts


SCORE_MODES = ('sum', 'mean', 'trie')


def candidate_siblings(ids_AL: np.ndarray, mask_AL: np.ndarray) -> np.ndarray:
  """int32[A, L, A]: for token l of candidate a, the distinct token ids that any candidate
  sharing a's first l tokens has at position l (a's own first), padded with -1. These are
  the choices of the candidate trie at that point; a token with no alternative (one
  sibling, e.g. 'forward' after 'move', or 'cm') is fixed by the tokens before it."""
  ids, mask = np.asarray(ids_AL), np.asarray(mask_AL, bool)
  a_n, l_n = ids.shape
  out = np.full((a_n, l_n, a_n), -1, np.int32)
  for a in range(a_n):
    for l in range(l_n):
      if not mask[a, l]:
        continue
      same = [b for b in range(a_n) if mask[b, l] and np.array_equal(ids[b, :l], ids[a, :l])
              and mask[b, :l].all()]
      sib = [int(ids[a, l])] + sorted({int(ids[b, l]) for b in same} - {int(ids[a, l])})
      out[a, l, :len(sib)] = sib
  return out


class CandidateLayout(NamedTuple):
  """The answer candidates' tokens in the agent's LLM pass after the query suffix (host
  arrays; N tokens). ids int32[N]; depth int32[N]: 1 + the token's index in its answers (its
  position is the suffix's last + depth); cand int32[N]: the set of candidates that go
  through the token as a bit set (bit a = candidate a; what `sequence.attention_mask` reads:
  a token sees another of its branch whose set holds its own, and an earlier position);
  src int32[A, L]: for token l of candidate a, the row of [the suffix's last token, tokens
  0..N-1] whose logits predict it (0 where it needs none: masked, or fixed under `choices_only`)."""
  ids: np.ndarray
  depth: np.ndarray
  cand: np.ndarray
  src: np.ndarray


MAX_CANDIDATES = 32  # the bits of CandidateLayout.cand (int32)


def candidate_layout(ids_AL: np.ndarray, mask_AL: np.ndarray, share_prefix: bool = True,
                     choices_only: bool = False) -> CandidateLayout:
  """Which candidate tokens go through the LLM to score all A answers in one pass.

  A token is fed only where some answer's next token is predicted from it (an answer's last
  token, its eos, never is). `share_prefix`: the leading tokens all answers share ("The next
  action is") once, not once per answer, leaving each at least one token of its own.
  `choices_only` (exact for score mode 'trie' alone, where a token with no sibling counts 0):
  only the tokens from which a choice of the trie is predicted, and the tokens before them,
  each trie node once ('move forward' once for the three forward answers); at `navid_7b`
  with the bench tokenizer 9 tokens for the 10 answers, against 51 for every token."""
  ids, mask = np.asarray(ids_AL), np.asarray(mask_AL, bool)
  a_n, l_n = ids.shape
  if a_n > MAX_CANDIDATES:
    raise ValueError(f'{a_n} answer candidates; the candidate layout holds at most {MAX_CANDIDATES} '
                     f'(actions.max_primitives <= 10)')
  lens = mask.sum(axis=1)
  if (lens < 1).any() or not all(mask[a, :lens[a]].all() for a in range(a_n)):
    raise ValueError('every candidate needs >= 1 token, its real tokens first (mask a prefix)')
  lp = 0
  if share_prefix:
    while lp + 1 < lens.min() and (ids[:, lp] == ids[0, lp]).all():
      lp += 1
  if choices_only:
    sib = candidate_siblings(ids, mask)
    choice = (sib[:, :, 1] >= 0) & mask                          # token l of a has an alternative
    fed = [int(np.nonzero(choice[a])[0].max()) if choice[a].any() else 0 for a in range(a_n)]
  else:
    fed = [int(n) - 1 for n in lens]                               # tokens 0..fed-1 predict the rest
  key = lambda a, l: tuple(ids[a, :l + 1].tolist()) if (choices_only or l < lp) else (a, l)
  index: dict = {}
  rows: list = []                                                  # [id, depth, bits]
  for a in range(a_n):
    for l in range(fed[a]):
      k = key(a, l)
      if k not in index:
        index[k] = len(rows)
        rows.append([int(ids[a, l]), l + 1, 0])
      rows[index[k]][2] |= 1 << a
  src = np.zeros((a_n, l_n), np.int32)
  for a in range(a_n):
    for l in range(1, fed[a] + 1):
      src[a, l] = 1 + index[key(a, l - 1)]
  arr = np.asarray(rows, np.int64).reshape(-1, 3)
  return CandidateLayout(arr[:, 0].astype(np.int32), arr[:, 1].astype(np.int32),
                         arr[:, 2].astype(np.uint32).view(np.int32), src)


def score_candidates(logits_ALV: jax.Array, ids_AL: jax.Array, mask_AL: jax.Array,
                     mode: str = 'sum', siblings_ALK: jax.Array | None = None) -> jax.Array:
  """Log-score of each candidate answer. Pure jnp; jit- and vmap-safe.

  mode 'sum': the sum of its token log-likelihoods (the answer's log-probability);
  'mean': that sum over the answer's length (length-normalised);
  'trie': the log-probability of the choice under decoding constrained to the candidates:
  at each token, log softmax over only the sibling tokens of the candidate trie
  (`candidate_siblings`, needed then), so tokens fixed by the earlier ones count 0 and the
  A scores are a distribution (logsumexp = 0) whatever the answers' lengths.

  logits_ALV [..., A, L, V]: logits (or log-probs: log_softmax is idempotent) already
  aligned with the targets, i.e. logits_ALV[a, l] is the distribution the model gives
  for token ids_AL[a, l] (from the position before it). Leading batch axes broadcast
  against ids_AL/mask_AL [A, L]. Returns float32 [..., A]; masked tokens contribute 0.
  Pick with `jnp.argmax(scores, -1)`, an index into `all_actions`.
  """
  if mode not in SCORE_MODES:
    raise ValueError(f'score mode {mode!r} unknown; expected one of {SCORE_MODES}')
  logits_ALV = logits_ALV.astype(jnp.float32)
  if mode == 'trie':
    if siblings_ALK is None:
      raise ValueError("score mode 'trie' needs siblings_ALK (actions.candidate_siblings)")
    sib = jnp.asarray(siblings_ALK, jnp.int32)
    sib = jnp.broadcast_to(sib, logits_ALV.shape[:-1] + sib.shape[-1:])
    lg_ALK = jnp.take_along_axis(logits_ALV, jnp.maximum(sib, 0), axis=-1)
    lg_ALK = jnp.where(sib >= 0, lg_ALK, -jnp.inf)
    tok_AL = lg_ALK[..., 0] - jax.nn.logsumexp(lg_ALK, axis=-1)   # own token is sibling 0
    return jnp.sum(jnp.where(mask_AL, tok_AL, 0.0), axis=-1)
  logp_ALV = jax.nn.log_softmax(logits_ALV, axis=-1)
  ids = jnp.broadcast_to(ids_AL, logp_ALV.shape[:-1]).astype(jnp.int32)
  tok_AL = jnp.take_along_axis(logp_ALV, ids[..., None], axis=-1)[..., 0]
  total = jnp.sum(jnp.where(mask_AL, tok_AL, 0.0), axis=-1)
  if mode == 'mean':
    total = total / jnp.maximum(jnp.sum(mask_AL, axis=-1), 1)
  return total
