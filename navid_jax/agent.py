"""The incremental NaVid policy: ring-buffer history with a KV cache, batched `act()`.

Axis legend: B episodes, S cache slots, L layers, K kv heads, H head dim, D width,
V vocab, A valid actions, La answer tokens, Ln / Lf candidate tokens fed / in all, Ls suffix tokens, Nh / Nc tokens per
history / current frame, C history capacity (frames), M primitives per action.

Cache slots (fixed layout, S = P + Ls + max(Lf, La) + (C+1)*Nh rounded up to 8):
  [0, P)                 prefix  <s> USER: <HIS>          (computed once at reset)
  [P, P + Ls)            the current query's suffix  </HIS> <OBS> c_t </OBS> <NAV> prompt
  [.., + max(Lf, La))    answer tokens (greedy, at most La = max_answer_len) or the Ln
                         candidate tokens that score the A answers (`actions.candidate_layout`:
                         the leading tokens all answers share, "The next action is", once;
                         then each answer's tokens, Ln = Lf, or with the 'trie' score only
                         the trie nodes a choice is predicted from, each once, Ln <= Lf)
  [ring0, + (C+1)*Nh)    ring: history frame k at ring0 + (k mod (C+1))*Nh
The slots a step uses are a prefix of the cache: the fixed regions first, then the ring,
which fills from its front and is full only once the episode passes C+1 frames. Every LLM
pass reads keys up to the last slot in use (`kv_len`, cuDNN's key length on a GPU), so the
attention of a query costs what the history holds, not S (the order of the slots is free:
masks and RoPE positions come from each slot's metadata, not from its index).
Every slot carries the `sequence.TokenMeta` fields that matter for the mask (kind, frame,
branch, cand, pos), and masks come from `sequence.attention_mask`, so what the agent
attends to is what the packed training sequence showed, also after the ring wraps.

Per call of `act` with frame x_t: the frame passes the ViT once; its history tokens are
appended to the ring (keys/values computed over the cache); if the episode's queue of
primitives is empty, the suffix is computed over the cached prefix + history in the same
LLM pass, and with candidate scoring all A answers too (one read of the LLM weights per
query step; the mask keeps frame t's own history tokens out of the query at t, and the
ring's spare frame slot keeps frame t-C visible to it). The answer is chosen (candidate
scoring, or greedy decoding + the regex parser), the queue filled, one primitive popped.
Greedy decoding (temperature 0) also runs the candidates in that pass: where one of them
is the greedy answer token by token, it is taken without any further pass
(`AgentConfig.greedy_tree`); otherwise the answer is decoded one token at a time.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from navid_jax import actions, llm, model, sequence
from navid_jax.config import NaVidConfig
from navid_jax.sequence import BRANCH, HIST, PAD, SRC_CUR, TokenMeta

Params = dict[str, Any]


class Slots(NamedTuple):
  """Mask metadata of each cache slot, int32 [B,S]."""
  kind: jax.Array
  frame: jax.Array
  branch: jax.Array
  cand: jax.Array
  pos: jax.Array


class AgentState(NamedTuple):
  cache: llm.KVCache        # k, v: L arrays [B,S,K,H] each
  slots: Slots              # [B,S]
  t: jax.Array              # i32[B] index of the next frame (= frames in the history)
  queue: jax.Array          # i32[B,M] pending primitives (front first), -1 padded
  qlen: jax.Array           # i32[B]
  steps: jax.Array          # i32[B] primitives executed
  done: jax.Array           # bool[B]
  instr_ids: jax.Array      # i32[B,Lq] Q-Former text input
  instr_mask: jax.Array     # bool[B,Lq]
  sfx: TokenMeta            # the episode's query suffix at frame 0, [B,Ls]
  sfx_last: jax.Array       # i32[B] index of the suffix's last real token
  prev: jax.Array           # i32[B] primitive executed before the next frame (-1 at the
                            #   start; the frame's prev input with cfg.prev_action)


class Info(NamedTuple):
  queried: jax.Array        # bool[B] the model was asked at this step
  action: jax.Array         # i32[B] chosen action index (-1 where not queried / invalid)
  logits: jax.Array         # f32[B,V] next-token logits after the suffix (first answer token)
  answer: jax.Array         # i32[B,La] greedy answer tokens (pad where candidate mode)
  invalid: jax.Array        # bool[B] greedy answer did not parse (executed as stop)
  scores: jax.Array         # f32[B,A] candidate scores (AgentConfig.score; 0 in greedy mode
                            #   and where not queried), in actions.all_actions order
  one_pass: jax.Array       # bool[B] queried and answered by the query's one LLM pass
                            #   (candidates: always; greedy: the answer is in the candidate
                            #   tree, no token-by-token decoding ran for this row)


@dataclasses.dataclass(frozen=True)
class AgentConfig:
  decode: str = 'candidates'   # 'candidates' (100% valid by construction) or 'greedy'
  temperature: float = 0.0     # 0 = argmax; > 0 samples (tokens or candidates)
  max_steps: int = 400         # primitive step cap; a forced stop ends the episode there
  # Candidate score (actions.score_candidates): 'trie' = the choice's probability under
  # decoding constrained to the candidates (tokens fixed by earlier ones count 0); 'sum' /
  # 'mean' = total / length-normalised token log-likelihood. 'sum' makes an under-trained
  # model always answer the shortest sentence ('stop'); 'trie' equals it once trained.
  score: str = 'trie'
  # Instruction tokens the LLM's query suffix has room for (0 = model.max_instruction_len).
  # The suffix is padded to this, so sizing it to the instructions in use (e.g. 64 for R2R
  # with a 256-token model limit) shrinks every query's LLM pass; longer ones are refused.
  suffix_instruction_len: int = 0
  # Candidate mode: the leading tokens every candidate answer shares ("The next action is")
  # go through the LLM once, not once per candidate (the same hidden states: the tails
  # attend to them as to their own; at navid_7b 87 -> 51 candidate tokens per query).
  share_answer_prefix: bool = True
  # Candidate mode with the 'trie' score: only the candidate tokens a choice of the answer
  # trie is predicted from go through the LLM, and those before them, each trie node once
  # (at navid_7b 51 -> 9 candidate tokens per query). Exact: that score counts a token with
  # no alternative 0 whatever its logits. Off: every token an answer token is predicted from.
  prune_candidates: bool = True
  # Greedy mode at temperature 0: the A candidate answers go through the LLM with the
  # suffix (as in candidate mode), and where the greedy token at every position of one of
  # them is that candidate's own token, that candidate *is* the greedy answer (the logits at
  # a position depend only on the tokens before it), so no token-by-token pass is needed.
  # Rows whose greedy answer leaves the candidate tree are decoded token by token after it,
  # from the suffix, as without this. Exact either way; one LLM pass per query when the
  # model answers an action sentence (a trained model nearly always does).
  greedy_tree: bool = True
  # Candidate mode: added to the stop answer's log-score before the choice (argmax, or the
  # sampling at a temperature), so e^stop_bias scales the odds of stopping against every
  # other answer. 0 = the model's own choice. A calibration knob, not NaVid's: an agent that
  # stops too soon (a false stop at a few % of its queries ends most episodes early) takes a
  # negative one. The returned `scores` stay the model's.
  stop_bias: float = 0.0

  def __post_init__(self):
    if self.suffix_instruction_len < 0:
      raise ValueError(f'suffix_instruction_len must be >= 0, got {self.suffix_instruction_len}')
    if self.decode not in ('candidates', 'greedy'):
      raise ValueError(f"decode must be 'candidates' or 'greedy', got {self.decode!r}")
    if self.score not in actions.SCORE_MODES:
      raise ValueError(f'score must be one of {actions.SCORE_MODES}, got {self.score!r}')
    if not (math.isfinite(self.temperature) and self.temperature >= 0):
      raise ValueError(f'temperature must be a finite number >= 0, got {self.temperature}')
    if not math.isfinite(self.stop_bias):
      raise ValueError(f'stop_bias must be finite, got {self.stop_bias}')
    if self.stop_bias and self.decode != 'candidates':
      raise ValueError(f"stop_bias={self.stop_bias} needs decode='candidates' (greedy text has no stop score), "
                       f'got decode={self.decode!r}')


class Agent:
  """Constants of a policy (config, template, candidate table); `reset` and `act` are pure
  functions of (params, state, inputs). `act_fn` is the unjitted form for `lax.scan`."""

  def __init__(self, cfg: NaVidConfig, tokenizer, agent_cfg: AgentConfig = AgentConfig()):
    self.cfg, self.acfg, self.tok = cfg, agent_cfg, tokenizer
    self.tp = sequence.Template.build(tokenizer, cfg)
    tp = self.tp
    self.P, self.C, self.nh, self.nc = tp.P, tp.capacity, tp.nh, tp.nc
    if agent_cfg.suffix_instruction_len > cfg.max_instruction_len:
      raise ValueError(f'suffix_instruction_len={agent_cfg.suffix_instruction_len} exceeds the model\'s '
                       f'max_instruction_len={cfg.max_instruction_len}')
    self.lq_sfx = agent_cfg.suffix_instruction_len or cfg.max_instruction_len
    self.Ls = sequence.suffix_capacity(tp, self.lq_sfx)
    ids, mask, _ = actions.candidate_batch(tokenizer, cfg.actions, cfg.max_answer_len)
    # The candidate table is only as long as its longest answer (at navid_7b with the bench
    # tokenizer 10 of max_answer_len 16 tokens): pad columns would only cost LLM tokens.
    lc = int(mask.sum(axis=1).max())
    ids, mask = ids[:, :lc], mask[:, :lc]
    self.cand_ids, self.cand_mask = jnp.asarray(ids), jnp.asarray(mask)
    self.cand_sib = jnp.asarray(actions.candidate_siblings(ids, mask))
    self.A, self.Lc = ids.shape
    self.La = cfg.max_answer_len
    # The candidate tokens of a query's LLM pass (actions.candidate_layout): only those some
    # answer token is predicted from; with the 'trie' score only those a choice is.
    self.prune = agent_cfg.prune_candidates and agent_cfg.decode == 'candidates' and agent_cfg.score == 'trie'
    full = actions.candidate_layout(ids, mask, agent_cfg.share_answer_prefix, False)
    lay = actions.candidate_layout(ids, mask, agent_cfg.share_answer_prefix, True) if self.prune else full
    self.Ln, self.Lf = len(lay.ids), len(full.ids)
    self.cand_tok, self.cand_depth, self.cand_set, self.cand_src = map(jnp.asarray, lay)
    self.prims = jnp.asarray(actions.primitives_table(cfg.actions))
    self.counts = jnp.asarray(actions.counts_table(cfg.actions))
    self.R = self.C + 1  # ring frames: frame t can be written while the query at t still sees t-C
    self.sfx0 = self.P
    self.ans0 = self.sfx0 + self.Ls
    self.ring0 = self.ans0 + max(self.Lf, self.La)
    # The same S in both decode modes and with or without pruning (the answer region holds
    # every candidate token), rounded up to a multiple of 8: the slack slots are
    # never written, and an even cache length keeps attention on cuDNN without padding it.
    self.S = -(-(self.ring0 + self.R * self.nh) // 8) * 8
    last_pos = tp.hist_pos(agent_cfg.max_steps) + self.Ls + self.La
    if last_pos >= cfg.llm.max_len:
      raise ValueError(f'max_steps={agent_cfg.max_steps} needs positions up to {last_pos}, beyond '
                       f'llm.max_len={cfg.llm.max_len}; lower max_steps or raise max_len')
    if tokenizer.vocab_size > cfg.llm.vocab_size:
      raise ValueError(f'tokenizer has {tokenizer.vocab_size} ids, more than llm.vocab_size '
                       f'{cfg.llm.vocab_size}')
    self.act = jax.jit(self.act_fn)
    self._prefill = jax.jit(self._prefill_fn)

  # ---- reset --------------------------------------------------------------------------

  def reset(self, params: Params, instructions: Sequence[Sequence[int]]) -> AgentState:
    """New episodes, one per instruction (token ids from `Tokenizer.encode_instruction`)."""
    if len(instructions) == 0:
      raise ValueError('reset needs at least one instruction')
    lq = self.cfg.max_instruction_len
    ids = np.full((len(instructions), lq), self.tp.pad_id, np.int32)
    msk = np.zeros((len(instructions), lq), bool)
    sfx = []
    for b, ins in enumerate(instructions):
      ins = list(ins)
      if not ins:
        raise ValueError(f'instruction {b} is empty; expected at least one token')
      if len(ins) > lq:
        raise ValueError(f'instruction {b} has {len(ins)} tokens, more than max_instruction_len '
                         f'{lq}; encode it with Tokenizer.encode_instruction(text, {lq})')
      if len(ins) > self.lq_sfx:
        raise ValueError(f'instruction {b} has {len(ins)} tokens, more than the agent\'s '
                         f'suffix_instruction_len {self.lq_sfx}; raise it (up to {lq}) or encode the '
                         f'instruction with Tokenizer.encode_instruction(text, {self.lq_sfx})')
      ids[b, :len(ins)], msk[b, :len(ins)] = ins, True
      sfx.append(sequence.query_suffix(self.tp, self.tp.nav_prompt(ins), self.Ls))
    sfx = sequence.stack(sfx)
    last = (sfx.kind != PAD).sum(-1).astype(np.int32) - 1
    return self._prefill(params, jnp.asarray(ids), jnp.asarray(msk),
                         jax.tree_util.tree_map(jnp.asarray, sfx), jnp.asarray(last))

  def _prefill_fn(self, params, ids, msk, sfx, last) -> AgentState:
    b = ids.shape[0]
    cfg = self.cfg
    cache = llm.init_cache(cfg.llm, b, self.S, cfg.compute_dtype)
    z = jnp.zeros((b, self.S), jnp.int32)
    slots = Slots(z, z, z - 1, z - 1, z)
    pm = sequence.prefix_meta(self.tp)
    meta = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(jnp.asarray(a), (b,) + a.shape), pm)
    emb = llm.embed(params['llm'], meta.ids, cfg.compute_dtype)
    slot_idx = jnp.broadcast_to(jnp.arange(self.P), (b, self.P))
    cache, slots = self._run(params, cache, slots, meta, emb, slot_idx)[1:]
    m = cfg.actions.max_primitives
    zb = jnp.zeros((b,), jnp.int32)
    return AgentState(cache, slots, zb, jnp.full((b, m), -1, jnp.int32), zb, zb,
                      jnp.zeros((b,), bool), ids, msk, sfx, last, zb - 1)

  # ---- one LLM pass over new tokens, written into the cache ---------------------------

  def _run(self, params, cache, slots, meta: TokenMeta, emb, slot_idx, write=None):
    """Write the new tokens' metadata and keys/values at slot_idx [B,T] (where `write`),
    attend over the whole cache; returns (hidden [B,T,D], cache, slots)."""
    if write is None:
      write = meta.kind != PAD
    idx = jnp.where(write, slot_idx, -1)
    bidx = jnp.arange(idx.shape[0])[:, None]
    safe = jnp.where(write, slot_idx, self.S)  # out of range -> dropped
    upd = lambda old, new: old.at[bidx, safe].set(new, mode='drop')
    slots = Slots(upd(slots.kind, meta.kind), upd(slots.frame, meta.frame),
                  upd(slots.branch, meta.branch), upd(slots.cand, meta.cand), upd(slots.pos, meta.pos))
    mask = sequence.attention_mask(meta, TokenMeta(*([None] * 4), slots.kind, slots.frame, slots.branch,
                                                   slots.cand, slots.pos, None, None), self.C)
    # Keys past the last slot in use are PAD, which the mask never allows: leave them out.
    in_use = jnp.max(jnp.where(slots.kind != PAD, jnp.arange(self.S), -1), axis=1) + 1
    _, hidden, cache = llm.forward(params['llm'], self.cfg.llm, emb, meta.pos, mask, cache, idx,
                                   dtype=self.cfg.compute_dtype, return_logits=False, kv_len_B=in_use)
    return hidden, cache, slots

  # ---- act ----------------------------------------------------------------------------

  def act_fn(self, params: Params, state: AgentState, frame_BHW3: jax.Array, key: jax.Array,
             forced_action: jax.Array | None = None):
    """(state, frame uint8 [B,H,W,3], key) -> (state, primitive i32[B], Info).

    forced_action i32[B] (optional): where >= 0 at a query, that action index is executed
    instead of the model's (DAgger's expert mixing, tests); Info.action still reports the
    model's own choice."""
    cfg = self.cfg
    b = state.t.shape[0]
    s = cfg.vision.image_size
    if tuple(frame_BHW3.shape) != (b, s, s, 3):
      raise ValueError(f'frame must be [B,H,W,3]=[{b},{s},{s},3] (batch of the state, '
                       f'vision.image_size), got shape {tuple(frame_BHW3.shape)}')
    if frame_BHW3.dtype != jnp.uint8:
      raise ValueError(f'frame must be uint8 RGB, got dtype {frame_BHW3.dtype}')
    hist_BND, cur_BND = model.encode_frames(params, cfg, frame_BHW3, state.instr_ids, state.instr_mask,
                                            state.prev)
    live = ~state.done
    need = live & (state.qlen == 0)
    kq, _ = jax.random.split(key)
    v = cfg.llm.vocab_size
    # This frame's history tokens, to the ring (live episodes only).
    t = state.t
    j = jnp.arange(self.nh)
    pos = self.P + t[:, None] * self.nh + j
    hm = TokenMeta(None, None, None, None, jnp.where(live[:, None], HIST, PAD) * jnp.ones_like(pos),
                   jnp.broadcast_to(t[:, None], pos.shape), -jnp.ones_like(pos), -jnp.ones_like(pos),
                   pos, None, None)
    ring = self.ring0 + (t % self.R)[:, None] * self.nh + j
    hist = (hm, hist_BND, ring)

    def append_only():
      _, cache, slots = self._run(params, state.cache, state.slots, hm, hist_BND, ring)
      return (cache, slots, jnp.full((b,), -1, jnp.int32), jnp.zeros((b, v), jnp.float32),
              jnp.full((b, self.La), self.tp.pad_id, jnp.int32), jnp.zeros((b,), bool),
              jnp.zeros((b, self.A), jnp.float32), jnp.zeros((b,), bool))

    cache, slots, action, logits, answer, invalid, scores, one_pass = jax.lax.cond(
        jnp.any(need), lambda: self._query(params, state, hist, cur_BND, need, kq), append_only)
    action = jnp.where(need, action, -1)
    # Fill the queue where queried (an invalid greedy answer executes as stop).
    act_ok = jnp.where(action >= 0, action, 0)
    if forced_action is not None:
      if tuple(forced_action.shape) != (b,):
        raise ValueError(f'forced_action must be [B]=[{b}], got shape {tuple(forced_action.shape)}')
      act_ok = jnp.where(forced_action >= 0, jnp.minimum(forced_action, self.A - 1), act_ok)
    queue = jnp.where(need[:, None], self.prims[act_ok], state.queue)
    qlen = jnp.where(need, self.counts[act_ok], state.qlen)
    # Pop one primitive; the step cap forces a stop.
    prim = jnp.where(qlen > 0, queue[:, 0], 0)
    capped = state.steps + 1 >= self.acfg.max_steps
    prim = jnp.where(live, jnp.where(capped, 0, prim), 0)
    queue = jnp.where((live & (qlen > 0))[:, None],
                      jnp.concatenate([queue[:, 1:], jnp.full((b, 1), -1, jnp.int32)], 1), queue)
    qlen = jnp.where(live, jnp.maximum(qlen - 1, 0), qlen)
    done = state.done | (live & (prim == 0))
    new = state._replace(cache=cache, slots=slots, t=t + live, queue=queue, qlen=qlen,
                         steps=state.steps + live, done=done, prev=jnp.where(live, prim, state.prev))
    scores = jnp.where(need[:, None], scores, 0.0)
    return new, prim, Info(need, action, logits, answer, invalid, scores, one_pass & need)

  def _query(self, params, state: AgentState, hist, cur_BND, need, key):
    """One LLM pass over [frame t's history tokens, the suffix, (the A candidates)] for the
    whole batch, then the action choice. Rows not in `need` write only their history."""
    cfg, b = self.cfg, state.t.shape[0]
    t = state.t
    sfx = state.sfx
    real = (sfx.kind != PAD) & need[:, None]
    shift = lambda a: jnp.where(real, a, 0)
    tt = jnp.broadcast_to(t[:, None], sfx.kind.shape)
    meta = TokenMeta(sfx.ids, sfx.src, sfx.src_frame, sfx.src_tok, jnp.where(real, sfx.kind, PAD),
                     shift(tt), shift(tt), jnp.full(sfx.kind.shape, -1, jnp.int32),
                     shift(sfx.pos + t[:, None] * self.nh), sfx.target, sfx.loss_w)
    text = llm.embed(params['llm'], sfx.ids, cfg.compute_dtype)
    cur = jnp.take_along_axis(cur_BND, jnp.clip(sfx.src_tok, 0, self.nc - 1)[..., None], axis=1)
    emb = jnp.where((sfx.src == SRC_CUR)[..., None], cur, text)
    sidx = jnp.broadcast_to(self.sfx0 + jnp.arange(self.Ls), (b, self.Ls))
    pos_last = jnp.take_along_axis(meta.pos, state.sfx_last[:, None], axis=1)[:, 0]
    hm, hemb, ring = hist
    parts = [(hm, hemb, ring), (meta, emb, sidx)]
    tree = self.acfg.decode == 'greedy' and self.acfg.greedy_tree and self.acfg.temperature == 0
    if self.acfg.decode == 'candidates' or tree:
      parts.append(self._candidate_tokens(params, t, pos_last, need))
    cat = lambda *xs: jnp.concatenate(xs, axis=1)
    fields = ('kind', 'frame', 'branch', 'cand', 'pos')
    allm = TokenMeta(None, None, None, None, *[cat(*[getattr(p[0], f) for p in parts]) for f in fields],
                     None, None)
    # Clear the previous query's suffix and answer slots, then write everything in one pass.
    region = (jnp.arange(self.S) >= self.sfx0) & (jnp.arange(self.S) < self.ring0)
    slots = state.slots._replace(kind=jnp.where(region & need[:, None], PAD, state.slots.kind))
    hidden, cache, slots = self._run(params, state.cache, slots, allm, cat(*[p[1] for p in parts]),
                                     cat(*[p[2] for p in parts]))
    h_sfx = hidden[:, self.nh:self.nh + self.Ls]
    h_last = jnp.take_along_axis(h_sfx, state.sfx_last[:, None, None], axis=1)
    logits = llm.logits_from_hidden(params['llm'], cfg.llm, h_last)[:, 0]
    if self.acfg.decode == 'candidates':
      action, scores = self._choose(params, hidden[:, self.nh + self.Ls:], logits, key)
      answer = jnp.full((b, self.La), self.tp.pad_id, jnp.int32)
      invalid = jnp.zeros((b,), bool)
      return cache, slots, action, logits, answer, invalid, scores, need
    free = lambda rows, cache, slots: self._free_text(params, cache, slots, logits, t, pos_last, rows, key)
    if tree:
      aligned = self._aligned(params, hidden[:, self.nh + self.Ls:], logits)
      hit_BA = self._greedy_hits(aligned)
      hit = need & hit_BA.any(-1)
      a_hit = jnp.where(hit, jnp.argmax(hit_BA, -1), -1).astype(jnp.int32)
      cand_ans = jnp.full((b, self.La), self.tp.pad_id, jnp.int32).at[:, :self.Lc].set(
          jnp.where(hit[:, None], self.cand_ids[jnp.maximum(a_hit, 0)], self.tp.pad_id))
      miss = need & ~hit

      def fallback():
        # The candidates' slots are cleared for the rows decoded token by token.
        ans = (jnp.arange(self.S) >= self.ans0) & (jnp.arange(self.S) < self.ring0) & miss[:, None]
        sl = slots._replace(kind=jnp.where(ans, PAD, slots.kind))
        answer, action, c, sl = free(miss, cache, sl)
        return (jnp.where(hit[:, None], cand_ans, answer), jnp.where(hit, a_hit, action), c, sl)

      answer, action, cache, slots = jax.lax.cond(
          self._tree_fallback(miss), fallback, lambda: (cand_ans, a_hit, cache, slots))
    else:
      answer, action, cache, slots = free(need, cache, slots)
      hit = jnp.zeros((b,), bool)
    invalid = need & (action < 0)
    action = jnp.where(invalid, 0, action)
    scores = jnp.zeros((b, self.A), jnp.float32)
    return cache, slots, action, logits, answer, invalid, scores, hit

  def _tree_fallback(self, miss_B):
    """Whether any row's greedy answer left the candidate tree (the token-by-token pass
    runs then). A method so that `bench agent` can time the in-tree path alone."""
    return jnp.any(miss_B)

  def _free_text(self, params, cache, slots, logits_last, t, pos_last, rows, key):
    """Token-by-token decoding for `rows`, then the regex parser on the host:
    (answer i32[B,La], action i32[B] (-1: did not parse), cache, slots)."""
    b = t.shape[0]
    answer, cache, slots = self._greedy(params, cache, slots, logits_last, t, pos_last, rows, key)
    action = jax.pure_callback(self._parse_host, jax.ShapeDtypeStruct((b,), jnp.int32), answer)
    return answer, action, cache, slots

  def _greedy_hits(self, aligned_BALV):
    """bool[B,A]: at every real token of candidate a, the greedy pick (argmax over the
    tokenizer's ids, as `_greedy`) is a's own token."""
    v = aligned_BALV.shape[-1]
    lg = jnp.where(jnp.arange(v) < self.tok.vocab_size, aligned_BALV, -jnp.inf)
    ok = (jnp.argmax(lg, -1) == self.cand_ids) | ~self.cand_mask
    return ok.all(-1)

  def _candidate_tokens(self, params, t, pos_last, need):
    """(meta, embeddings, slots) after the suffix, [B, Ln]: the candidate tokens of
    `actions.candidate_layout`, each at its position in the answer (after the suffix's last
    token) and with the bit set of the candidates through it as `cand` (the branch's
    shared "The next action is" seen by all of them, a tail only by its own answers)."""
    b, n = t.shape[0], self.Ln
    fill = lambda x: jnp.broadcast_to(x, (b, n))
    real = jnp.broadcast_to(need[:, None], (b, n))
    meta = TokenMeta(fill(self.cand_tok[None]), None, None, None, jnp.where(real, BRANCH, PAD),
                     fill(t[:, None]), fill(t[:, None]), fill(self.cand_set[None]),
                     pos_last[:, None] + self.cand_depth[None], None, None)
    emb = llm.embed(params['llm'], fill(self.cand_tok[None]), self.cfg.compute_dtype)
    return meta, emb, fill(self.ans0 + jnp.arange(n)[None])

  def _aligned(self, params, hidden_cand, logits_last):
    """f32[B,A,Lc,V]: [b, a, j] are the logits for token j of candidate a (from the position
    before it: the suffix's last token for j = 0, else the candidate token `cand_src` names).
    Where the layout fed no token (a token fixed under the 'trie' score, or padding) the
    suffix's logits stand in: that score counts such a token 0 whatever its logits."""
    lg = llm.logits_from_hidden(params['llm'], self.cfg.llm, hidden_cand)
    return jnp.concatenate([logits_last[:, None], lg.astype(logits_last.dtype)], axis=1)[:, self.cand_src]

  def _choose(self, params, hidden_cand, logits_last, key):
    """Score the A candidates (`AgentConfig.score`) and pick one: (action i32[B], scores
    f32[B,A])."""
    aligned = self._aligned(params, hidden_cand, logits_last)
    scores = actions.score_candidates(aligned, self.cand_ids, self.cand_mask, self.acfg.score, self.cand_sib)
    biased = scores.at[:, actions.STOP_INDEX].add(self.acfg.stop_bias) if self.acfg.stop_bias else scores
    if self.acfg.temperature > 0:
      action = jax.random.categorical(key, biased / self.acfg.temperature, axis=-1)
    else:
      action = jnp.argmax(biased, -1)
    return action.astype(jnp.int32), scores

  def _greedy(self, params, cache, slots, logits_last, t, pos_last, need, key):
    """Free decoding of at most La tokens with the KV cache (greedy, or sampled with
    temperature). The loop ends when every row has ended (EOS) and never runs the LLM on
    the last token it picks: an 8-token answer costs 7 one-token passes, not La."""
    b, la = t.shape[0], self.La
    eos, pad = self.tp.eos_id, self.tp.pad_id

    def pick(lg, k):
      lg = jnp.where(jnp.arange(lg.shape[-1]) < self.tok.vocab_size, lg, -jnp.inf)  # real ids only
      if self.acfg.temperature > 0:
        return jax.random.categorical(k, lg / self.acfg.temperature, axis=-1).astype(jnp.int32)
      return jnp.argmax(lg, -1).astype(jnp.int32)

    def forward(i, tok, real, cache, slots):
      meta = TokenMeta(tok[:, None], None, None, None, jnp.where(real, BRANCH, PAD)[:, None],
                       t[:, None], t[:, None], -jnp.ones((b, 1), jnp.int32), (pos_last + 1 + i)[:, None],
                       None, None)
      emb = llm.embed(params['llm'], tok[:, None], self.cfg.compute_dtype)
      hidden, cache, slots = self._run(params, cache, slots, meta, emb,
                                       jnp.full((b, 1), self.ans0 + i, jnp.int32))
      return (cache, slots), llm.logits_from_hidden(params['llm'], self.cfg.llm, hidden)[:, 0]

    toks, (cache, slots) = decode(logits_last, lambda i, tok, real, cs: forward(i, tok, real, *cs),
                                  (cache, slots), la, ~need, eos, pad, pick, key)
    return toks, cache, slots

  def _parse_host(self, answer_BL) -> np.ndarray:
    out = []
    for row in np.asarray(answer_BL):
      row = until_eos(row, self.tp.eos_id)
      if any(i < 0 or i >= self.tok.vocab_size for i in row):
        out.append(-1)
        continue
      a = actions.parse(self.tok.decode([int(i) for i in row]), self.cfg.actions)
      out.append(actions.action_index(a, self.cfg.actions) if actions.is_valid(a, self.cfg.actions) else -1)
    return np.asarray(out, np.int32)


def until_eos(ids: Sequence[int], eos_id: int) -> list[int]:
  """Answer token ids up to (not including) the first eos_id (all of them if none)."""
  ids = [int(i) for i in ids]
  return ids[:ids.index(eos_id)] if eos_id in ids else ids


def decode(logits_BV: jax.Array, forward: Callable, carry: Any, length: int, ended_B: jax.Array,
           eos_id: int, pad_id: int, pick: Callable, key: jax.Array) -> tuple[jax.Array, Any]:
  """Token-by-token decoding shared by the agent and the NaVid-style baseline benchmark.
  `pick(logits, key) -> ids[B]`; `forward(i, tok[B], real[B], carry) -> (carry, logits)`
  runs the LLM on token i (rows with real=False write padding). Rows already ended give
  pad_id. Stops once every row has emitted eos_id (or after `length` tokens) and never
  runs the LLM on the last token picked. Returns (ids[B, length], carry)."""
  b = ended_B.shape[0]

  def body(c):
    i, carry, lg, ended, toks = c
    tok = jnp.where(ended, pad_id, pick(lg, jax.random.fold_in(key, i)))
    done = ended | (tok == eos_id)
    carry, lg = jax.lax.cond((i + 1 < length) & ~jnp.all(done),
                             lambda cr: forward(i, tok, ~ended, cr), lambda cr: (cr, lg), carry)
    return i + 1, carry, lg, done, toks.at[:, i].set(tok)

  init = (jnp.int32(0), carry, logits_BV, ended_B, jnp.full((b, length), pad_id, jnp.int32))
  _, carry, _, _, toks = jax.lax.while_loop(lambda c: (c[0] < length) & ~jnp.all(c[3]), body, init)
  return toks, carry
