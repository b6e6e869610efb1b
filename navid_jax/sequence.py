"""The one place where NaVid token sequences are built: one step, and packed trajectories.

Axis legend: T tokens of a sequence, S key tokens (sequence or cache slots), F frames,
Nh tokens per history frame, Nc tokens per current frame, D LLM width.

A sequence is a `TokenMeta` of per-token int arrays [T]. Every token says where its
embedding comes from (`src`: text id, history-frame token, current-frame token) and what
it may attend to (`kind`, `frame`, `branch`, `cand`, `pos`). The attention mask is a pure
function of the metadata of the query and key tokens (`attention_mask`), so the packed
training forward, the one-step sequence and the incremental agent's KV cache (whose slots
carry the same metadata) all see identical tokens, positions and masks.

Layout of step t of an episode (frames 0..t; the history window holds C frames):

  [<s> USER: <HIS>]  h_{t-C} ... h_{t-1}  [</HIS> <OBS> c_t </OBS> <NAV> prompt(instr) ASSISTANT:] answer
   prefix (pos 0..P-1)  history frames      branch (positions continue after frame t-1)

History frame k occupies positions P + k*Nh .. P + (k+1)*Nh - 1 (absolute in the episode,
so cached keys never move); the branch of the query at frame t starts at P + t*Nh.
Mask rules (always also pos_k <= pos_q and both tokens real):
  - every token sees the prefix;
  - a history token of frame k sees history frames j with k - C < j <= k;
  - a branch token at frame t sees history frames j with t - C <= j < t, and the tokens of
    its own branch whose `cand` holds its own: `cand` is a bit set of answer candidates
    (-1, every bit, for all tokens but the agent's candidate tokens), so the branch's
    shared tokens are seen by every candidate token and a candidate token (the set of the
    candidates that go through it, `actions.candidate_layout`) sees only the candidate
    tokens before it on its own answers' path.
A packed trajectory is prefix + every history frame once + one branch per query step.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from navid_jax.config import NaVidConfig

# kind
PAD, PREFIX, HIST, BRANCH = 0, 1, 2, 3
# src
SRC_TEXT, SRC_HIST, SRC_CUR = 0, 1, 2

NAV_PROMPT = ("Imagine you are a robot programmed for navigation tasks. You have been given a video "
              "of historical observations and an image of the current observation. Your assigned "
              "task is: '{instruction}'. Analyze this series of images to decide your next move, "
              "which could involve turning left or right by a specific degree or moving forward a "
              "certain distance.")
REASON_PROMPT = ("You have been given a video of a robot's navigation. Describe the route it "
                 "followed as a navigation instruction.")
QA_PROMPT = "You have been given a video of a robot's navigation. Answer the question: {instruction}"
PROGRESS_PROMPT = ("You have been given a video of a robot's navigation so far and an image of the "
                   "current observation. Its task is: '{instruction}'. Which part of the task is it "
                   "carrying out now?")


class TokenMeta(NamedTuple):
  """Per-token metadata, each int32 [..., T]."""
  ids: np.ndarray        # text token id (pad id / <FRAME> placeholder for frame tokens)
  src: np.ndarray        # SRC_TEXT / SRC_HIST / SRC_CUR
  src_frame: np.ndarray  # frame index into the frame-token arrays (0 for text)
  src_tok: np.ndarray    # token index within that frame's tokens
  kind: np.ndarray       # PAD / PREFIX / HIST / BRANCH
  frame: np.ndarray      # HIST: its frame; BRANCH: the branch's current frame; else 0
  branch: np.ndarray     # branch id within the sequence (BRANCH only), else -1
  cand: np.ndarray       # bit set of answer candidates; -1 (all) but on the agent's candidate tokens
  pos: np.ndarray        # RoPE position
  target: np.ndarray     # next-token target id for the loss, -1 where no loss
  loss_w: np.ndarray     # float32 weight: 1 / (answer length) on answer-predicting tokens


@dataclasses.dataclass(frozen=True)
class Template:
  """Token ids of the fixed text pieces, for one config and tokenizer."""
  prefix: tuple[int, ...]        # <s> USER: [<HIS>]
  branch_open: tuple[int, ...]   # [</HIS> <OBS>]
  branch_mid: tuple[int, ...]    # [</OBS>] [<NAV>]
  assistant: tuple[int, ...]     # ' ASSISTANT:'
  prompt_head: tuple[int, ...]   # NAV_PROMPT before the instruction
  prompt_tail: tuple[int, ...]   # NAV_PROMPT after the instruction
  frame_id: int
  pad_id: int
  eos_id: int
  nh: int                        # tokens per history frame
  nc: int                        # tokens per current frame
  capacity: int                  # history window, frames

  @classmethod
  def build(cls, tok, cfg: NaVidConfig) -> 'Template':
    his = cfg.use_his_obs_tokens
    sp = tok.special_id
    head, tail = NAV_PROMPT.split('{instruction}')
    return cls(
        prefix=tuple([tok.bos_id] + tok.encode('USER:') + ([sp('<HIS>')] if his else [])),
        branch_open=tuple([sp('</HIS>'), sp('<OBS>')] if his else []),
        branch_mid=tuple(([sp('</OBS>')] if his else []) + ([sp('<NAV>')] if cfg.use_nav_token else [])),
        assistant=tuple(tok.encode(' ASSISTANT:')),
        prompt_head=tuple(tok.encode(' ' + head)), prompt_tail=tuple(tok.encode(tail)),
        frame_id=sp('<FRAME>'), pad_id=tok.pad_id, eos_id=tok.eos_id,
        nh=cfg.tokens_per_history_frame, nc=cfg.tokens_per_current_frame,
        capacity=cfg.history_capacity)

  @property
  def P(self) -> int:
    return len(self.prefix)

  def nav_prompt(self, instruction_ids: Sequence[int]) -> list[int]:
    """Prompt ids with the (already encoded, truncated) instruction inside, + ' ASSISTANT:'."""
    return list(self.prompt_head) + list(instruction_ids) + list(self.prompt_tail) + list(self.assistant)

  def text_prompt(self, tok, text: str) -> list[int]:
    """A non-navigation prompt (instruction reasoning, scene QA) + ' ASSISTANT:'."""
    return tok.encode(' ' + text) + list(self.assistant)

  def progress_prompt(self, tok, instruction_ids: Sequence[int]) -> list[int]:
    """PROGRESS_PROMPT with the (encoded) instruction inside, + ' ASSISTANT:'."""
    head, tail = PROGRESS_PROMPT.split('{instruction}')
    return tok.encode(' ' + head) + list(instruction_ids) + tok.encode(tail) + list(self.assistant)

  def branch_len(self, prompt_len: int, answer_len: int) -> int:
    return len(self.branch_open) + self.nc + len(self.branch_mid) + prompt_len + answer_len

  def hist_pos(self, k: int) -> int:
    """Position of the first token of history frame k."""
    return self.P + k * self.nh


class _Builder:
  """Accumulates token records on the host in blocks: each of a block's 11 fields (the
  TokenMeta columns, in order) is one value for all its tokens or an array of its length.
  A block per segment (the prefix, all history frames, a branch), not a Python tuple per
  token: the per-token form was most of the host's time building a `tiny` training batch."""

  def __init__(self, pad_id: int):
    self.pad_id = pad_id
    self.blocks: list[tuple[int, int, tuple]] = []  # (offset, length, fields)
    self.n = 0

  def add(self, n: int, ids, src, src_frame, src_tok, kind, frame, branch, cand, pos, target=-1, w=0.0):
    self.blocks.append((self.n, n, (ids, src, src_frame, src_tok, kind, frame, branch, cand, pos, target, w)))
    self.n += n

  def finish(self, length: int | None) -> TokenMeta:
    n = self.n
    if length is None:
      length = n
    if n > length:
      raise ValueError(f'sequence of {n} tokens does not fit the padded length {length}')
    pad = (self.pad_id, SRC_TEXT, 0, 0, PAD, 0, -1, -1, 0, -1, 0.0)
    cols = [np.full(length, v, np.float32 if c == 10 else np.int32) for c, v in enumerate(pad)]
    for o, m, fields in self.blocks:
      for col, v in zip(cols, fields):
        col[o:o + m] = v
    return TokenMeta(*cols)


def _prefix(b: _Builder, tp: Template) -> None:
  b.add(tp.P, np.asarray(tp.prefix, np.int32), SRC_TEXT, 0, 0, PREFIX, 0, -1, -1, np.arange(tp.P))


def _hist_frames(b: _Builder, tp: Template, count: int) -> None:
  """History frames 0 .. count-1, in order, tp.nh tokens each."""
  k = np.repeat(np.arange(count), tp.nh)
  b.add(count * tp.nh, tp.frame_id, SRC_HIST, k, np.tile(np.arange(tp.nh), count), HIST, k, -1, -1,
        tp.hist_pos(0) + np.arange(count * tp.nh))


def _branch(b: _Builder, tp: Template, t: int, branch: int, prompt: Sequence[int],
            answer: Sequence[int] | None, answer_w: Sequence[float] | None = None,
            scale: float = 1.0) -> None:
  """Branch tokens for the query at frame t; `answer` (with its </s>) gets the loss.
  `answer_w` (optional, one relative weight per answer token, > 0): token n's loss weight
  is answer_w[n] / sum(answer_w), so a branch's weights still sum to 1; default equal
  (1 / len(answer) each). `scale` (> 0) multiplies them: the branch then counts `scale`
  times in the loss's weighted mean over branches (`model.loss_fn`)."""
  if not scale > 0:
    raise ValueError(f'branch scale must be > 0, got {scale}')
  head, nc = len(tp.branch_open), tp.nc
  text = list(tp.branch_mid) + list(prompt)
  answer = [int(a) for a in answer] if answer else []
  a0 = head + nc + len(text)                     # the first answer token
  n = a0 + len(answer)
  ids = np.empty(n, np.int32)
  ids[:head] = tp.branch_open
  ids[head:head + nc] = tp.frame_id
  ids[head + nc:a0] = text
  ids[a0:] = answer
  cur = slice(head, head + nc)
  src = np.full(n, SRC_TEXT, np.int32)
  src[cur] = SRC_CUR
  src_frame = np.zeros(n, np.int32)
  src_frame[cur] = t
  src_tok = np.zeros(n, np.int32)
  src_tok[cur] = np.arange(nc)
  target, w = -1, 0.0
  if answer:
    if answer_w is None:
      ws = [1.0 / len(answer)] * len(answer)
    else:
      if len(answer_w) != len(answer) or min(answer_w) <= 0:
        raise ValueError(f'answer_w must hold one weight > 0 per answer token ({len(answer)}), '
                         f'got {list(answer_w)}')
      total = float(sum(answer_w))
      ws = [float(x) / total for x in answer_w]
    if a0 == 0:
      raise ValueError('a branch with an answer needs a token before it (template with no current-frame tokens)')
    # The token before each answer token predicts it; the last (</s>) predicts nothing.
    target = np.full(n, -1, np.int32)
    target[a0 - 1:n - 1] = answer
    w = np.zeros(n, np.float32)
    w[a0 - 1:n - 1] = [x * float(scale) for x in ws]
  b.add(n, ids, src, src_frame, src_tok, BRANCH, t, branch, -1, tp.hist_pos(t) + np.arange(n), target, w)


def window(tp: Template, t: int) -> range:
  """History frames visible to the query at frame t."""
  return range(max(0, t - tp.capacity), t)


def build_step(tp: Template, t: int, prompt: Sequence[int], answer: Sequence[int] | None = None,
               length: int | None = None) -> TokenMeta:
  """Step t of an episode built from scratch: prefix, history frames 0..t-1, one branch.
  The branch sees only the window (mask), but every earlier frame is laid out because a
  history frame's keys depend on its own window, and so on back to frame 0 (a sliding
  window, as the agent's ring buffer computes it). src_frame = absolute frame index."""
  if t < 0:
    raise ValueError(f'step t must be >= 0, got {t}')
  b = _Builder(tp.pad_id)
  _prefix(b, tp)
  _hist_frames(b, tp, t)  # all earlier frames: their keys depend on their own windows, recursively
  _branch(b, tp, t, 0, prompt, answer)
  return b.finish(length)


def pack_trajectory(tp: Template, branches: Sequence[tuple], length: int | None = None) -> TokenMeta:
  """One packed sequence: prefix, every history frame the branches need (once), then one
  branch per (t, prompt_ids, answer_ids) with answer ids ending in </s>, or per
  (t, prompt_ids, answer_ids, answer_weights[, scale]) (relative per-token loss weights,
  None for equal ones, and the branch's weight in the loss, `_branch`).

  History frames 0 .. max_t - 1 are laid out once, in order (see `build_step` for why
  frames before the window are needed)."""
  if not branches:
    raise ValueError('pack_trajectory needs at least one branch')
  ts = [br[0] for br in branches]
  if min(ts) < 0:
    raise ValueError(f'branch frames must be >= 0, got {ts}')
  b = _Builder(tp.pad_id)
  _prefix(b, tp)
  _hist_frames(b, tp, max(ts))
  for q, (t, prompt, answer, *extra) in enumerate(branches):
    if len(extra) > 2:
      raise ValueError(f'a branch is (t, prompt, answer[, answer_weights[, scale]]), got {len(extra) + 3} fields')
    _branch(b, tp, t, q, prompt, answer, *extra)
  return b.finish(length)


def packed_length(tp: Template, branches: Sequence[tuple[int, int, int]]) -> int:
  """Token count of `pack_trajectory` for branches given as (t, prompt_len, answer_len)."""
  n_hist = max(t for t, _, _ in branches)
  return tp.P + n_hist * tp.nh + sum(tp.branch_len(p, a) for _, p, a in branches)


def stack(metas: Sequence[TokenMeta]) -> TokenMeta:
  """Batch sequences of equal padded length."""
  lens = {m.ids.shape[-1] for m in metas}
  if len(lens) != 1:
    raise ValueError(f'sequences to stack must share one padded length, got {sorted(lens)}')
  return TokenMeta(*[np.stack(x) for x in zip(*metas)])


# ---- device side: mask and embedding assembly --------------------------------------------

def attention_mask(q: TokenMeta, k: TokenMeta, capacity: int) -> jax.Array:
  """bool [..., Tq, Sk]: may query token i attend to key token j (rules in module doc)."""
  qi = lambda x: jnp.asarray(x)[..., :, None]
  kj = lambda x: jnp.asarray(x)[..., None, :]
  q_kind, k_kind = qi(q.kind), kj(k.kind)
  q_frame, k_frame = qi(q.frame), kj(k.frame)
  real = (q_kind != PAD) & (k_kind != PAD) & (kj(k.pos) <= qi(q.pos))
  see_prefix = k_kind == PREFIX
  hist_hist = (q_kind == HIST) & (k_kind == HIST) & (k_frame <= q_frame) & (k_frame > q_frame - capacity)
  branch_hist = (q_kind == BRANCH) & (k_kind == HIST) & (k_frame < q_frame) & (k_frame >= q_frame - capacity)
  same_branch = ((q_kind == BRANCH) & (k_kind == BRANCH) & (qi(q.branch) == kj(k.branch))
                 & ((qi(q.cand) & ~kj(k.cand)) == 0))
  return real & (see_prefix | hist_hist | branch_hist | same_branch)


def assemble(meta: TokenMeta, text_TD: jax.Array, hist_FND: jax.Array | None,
             cur_FND: jax.Array | None) -> jax.Array:
  """Embeddings [T, D]: text embeddings where src is text, else the frame tokens
  hist_FND[src_frame, src_tok] / cur_FND[src_frame, src_tok]. Unbatched (vmap for B)."""
  out = text_TD
  src = jnp.asarray(meta.src)[:, None]
  f, j = jnp.asarray(meta.src_frame), jnp.asarray(meta.src_tok)
  if hist_FND is not None:
    h = hist_FND[jnp.clip(f, 0, hist_FND.shape[0] - 1), jnp.clip(j, 0, hist_FND.shape[1] - 1)]
    out = jnp.where(src == SRC_HIST, h.astype(out.dtype), out)
  if cur_FND is not None:
    c = cur_FND[jnp.clip(f, 0, cur_FND.shape[0] - 1), jnp.clip(j, 0, cur_FND.shape[1] - 1)]
    out = jnp.where(src == SRC_CUR, c.astype(out.dtype), out)
  return out


def prefix_meta(tp: Template) -> TokenMeta:
  """The prefix alone (positions 0..P-1): what the agent caches at reset."""
  b = _Builder(tp.pad_id)
  _prefix(b, tp)
  return b.finish(None)


def query_suffix(tp: Template, prompt: Sequence[int], length: int) -> TokenMeta:
  """The branch of a query at frame 0 without its answer, padded to `length`; the branch
  at frame t is this with frame = t and pos + t * Nh on its real tokens (`shift_suffix`)."""
  b = _Builder(tp.pad_id)
  _branch(b, tp, 0, 0, prompt, None)
  return b.finish(length)


def suffix_capacity(tp: Template, max_instruction_len: int) -> int:
  """Padded length of any query suffix (prompt with the longest instruction)."""
  return tp.branch_len(len(tp.nav_prompt([0] * max_instruction_len)), 0)
