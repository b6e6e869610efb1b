"""RGB-Seq2Seq: the recurrent RGB-only baseline of the NaVid paper's tables (VLN-CE's
Seq2Seq policy with its depth encoder removed), acting in primitives, not in words.

Axis legend: B episodes, T steps, H = W image size, L instruction tokens, E word
embedding, I instruction state, R RGB feature, P previous-action embedding, D GRU state,
A = 4 primitives (0 stop, 1 forward, 2 turn left, 3 turn right, as `sim.config`).

  instruction  i   = LSTM_I(Embed_E(ids))[last real token]                     [B,I]
  frame t      r_t = ReLU(Dense_R(flatten(ConvNet(x_t / 255 - 0.5))))         [B,R]
  previous     p_t = Embed_P(a_{t-1} + 1), index 0 at t = 0 (VLN-CE's start)   [B,P]
  state        h_t = GRU_D(h_{t-1}, [i, r_t, p_t]),  h_{-1} = 0               [B,D]
  logits       l_t = Dense_A(h_t)                                              [B,A]

`apply` runs a whole trajectory with teacher forcing (a_{t-1} the reference previous
action); `Seq2SeqAgent.act_fn` runs one step with a carried state, feeding back its
own previous action, so `apply` on the agent's own actions gives the agent's logits.
`loss_fn`: cross-entropy per step, optionally inflection-weighted (VLN-CE: a step whose
reference action differs from the previous one, and the first step, weigh `coef`),
a weighted mean per episode, then the mean over episodes.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from navid_jax import optim, train_state

NUM_ACTIONS = 4
Params = dict[str, Any]


@dataclasses.dataclass(frozen=True)
class Seq2SeqConfig:
  """Sizes (VLN-CE: 50-d word vectors, LSTM 128, RGB 256, previous action 32, GRU 512)."""
  image_size: int = 64
  channels: tuple[int, ...] = (32, 64, 64)   # 3x3 stride-2 conv layers
  rgb_dim: int = 256
  vocab_size: int = 2048
  max_instruction_len: int = 96
  embed_dim: int = 50
  instr_dim: int = 128
  prev_action_dim: int = 32
  hidden: int = 512
  inflection_weighting: bool = True          # loss option (VLN-CE's inflection weighting)
  dtype: str = 'float32'

  def __post_init__(self):
    for name in ('image_size', 'rgb_dim', 'vocab_size', 'max_instruction_len', 'embed_dim', 'instr_dim',
                 'prev_action_dim', 'hidden'):
      if getattr(self, name) < 1:
        raise ValueError(f'Seq2SeqConfig.{name}={getattr(self, name)} must be >= 1')
    if not self.channels or min(self.channels) < 1:
      raise ValueError(f'Seq2SeqConfig.channels={self.channels} must be a non-empty tuple of ints >= 1')
    if self.image_size % (2 ** len(self.channels)):
      raise ValueError(f'image_size {self.image_size} must be a multiple of 2^{len(self.channels)} '
                       f'(one halving per conv layer in channels={self.channels})')
    if self.dtype not in ('float32', 'bfloat16'):
      raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {self.dtype!r}")


PRESETS = {
    'tiny': Seq2SeqConfig(image_size=32, channels=(16, 32), rgb_dim=32, vocab_size=512, max_instruction_len=48,
                          embed_dim=16, instr_dim=32, prev_action_dim=8, hidden=64),
    'small': Seq2SeqConfig(image_size=64),
    'base': Seq2SeqConfig(image_size=112, channels=(32, 64, 64, 64), max_instruction_len=128, vocab_size=8192),
}


def get_config(name: str = 'tiny', **overrides) -> Seq2SeqConfig:
  if name not in PRESETS:
    raise ValueError(f'unknown seq2seq preset {name!r}; expected one of {sorted(PRESETS)}')
  return dataclasses.replace(PRESETS[name], **overrides)


class Seq2Seq(nn.Module):
  cfg: Seq2SeqConfig

  def setup(self):
    c, dt = self.cfg, jnp.dtype(self.cfg.dtype)
    self.embed = nn.Embed(c.vocab_size, c.embed_dim)
    self.instr_rnn = nn.RNN(nn.OptimizedLSTMCell(c.instr_dim, dtype=dt), return_carry=True)
    self.convs = [nn.Conv(ch, (3, 3), strides=(2, 2), dtype=dt) for ch in c.channels]
    self.rgb_fc = nn.Dense(c.rgb_dim, dtype=dt)
    self.prev = nn.Embed(NUM_ACTIONS + 1, c.prev_action_dim)
    self.gru = nn.GRUCell(c.hidden, dtype=dt)
    self.head = nn.Dense(NUM_ACTIONS)

  def encode_instruction(self, ids_BL, mask_BL):
    """-> the LSTM state after the last real token [B,I]."""
    x_BLE = self.embed(ids_BL)
    (_, h_BI), _ = self.instr_rnn(x_BLE, seq_lengths=jnp.sum(mask_BL, -1).astype(jnp.int32))
    return h_BI

  def encode_frames(self, frames_NHW3):
    """uint8 [N,H,W,3] -> RGB features [N,R]."""
    x = frames_NHW3.astype(jnp.dtype(self.cfg.dtype)) / 255.0 - 0.5
    for conv in self.convs:
      x = nn.relu(conv(x))
    return nn.relu(self.rgb_fc(x.reshape(x.shape[0], -1)))

  def step(self, h_BD, instr_BI, rgb_BR, prev_B):
    """One GRU step -> (h [B,D], logits [B,A] fp32)."""
    x = jnp.concatenate([instr_BI.astype(rgb_BR.dtype), rgb_BR, self.prev(prev_B).astype(rgb_BR.dtype)], -1)
    h_BD, _ = self.gru(h_BD, x)
    return h_BD, self.head(h_BD.astype(jnp.float32))

  def __call__(self, ids_BL, mask_BL, frames_BHW3, prev_B):
    b = ids_BL.shape[0]
    h = jnp.zeros((b, self.cfg.hidden), jnp.dtype(self.cfg.dtype))
    return self.step(h, self.encode_instruction(ids_BL, mask_BL), self.encode_frames(frames_BHW3), prev_B)[1]


def _call(params: Params, cfg: Seq2SeqConfig, method: str, *args):
  return Seq2Seq(cfg).apply({'params': params}, *args, method=getattr(Seq2Seq, method))


@functools.partial(jax.jit, static_argnums=1)
def init_params(key: jax.Array, cfg: Seq2SeqConfig) -> Params:
  """Random fp32 parameters (jitted: one compile instead of many eager initialiser ops)."""
  s, lq = cfg.image_size, cfg.max_instruction_len
  return Seq2Seq(cfg).init(key, jnp.zeros((1, lq), jnp.int32), jnp.ones((1, lq), bool),
                           jnp.zeros((1, s, s, 3), jnp.uint8), jnp.zeros((1,), jnp.int32))['params']


def _check_frames(cfg: Seq2SeqConfig, frames) -> None:
  s = cfg.image_size
  if tuple(frames.shape[-3:]) != (s, s, 3) or frames.dtype != jnp.uint8:
    raise ValueError(f'frames must be uint8 [...,{s},{s},3] (image_size), got {frames.dtype}{list(frames.shape)}')


def _check(cfg: Seq2SeqConfig, frames, ids_BL, mask_BL) -> None:
  _check_frames(cfg, frames)
  lq = cfg.max_instruction_len
  if np.shape(ids_BL)[1:] != (lq,) or np.shape(mask_BL) != np.shape(ids_BL):
    raise ValueError(f'instruction ids and mask must be [B,{lq}] (max_instruction_len), got '
                     f'{list(np.shape(ids_BL))} and {list(np.shape(mask_BL))}')


def prev_actions(actions_BT: jax.Array) -> jax.Array:
  """Previous-action inputs [B,T]: 0 at t = 0, a_{t-1} + 1 after (teacher forcing)."""
  a = jnp.asarray(actions_BT, jnp.int32)
  return jnp.concatenate([jnp.zeros_like(a[:, :1]), jnp.clip(a[:, :-1], 0, NUM_ACTIONS - 1) + 1], 1)


def apply(params: Params, cfg: Seq2SeqConfig, frames_BTHW3: jax.Array, ids_BL: jax.Array, mask_BL: jax.Array,
          actions_BT: jax.Array) -> jax.Array:
  """Teacher-forced logits [B,T,A] fp32 of a trajectory: step t sees frames 0..t and the
  reference actions 0..t-1 (actions_BT; entries past an episode's end are ignored)."""
  _check(cfg, frames_BTHW3, ids_BL, mask_BL)
  b, t = frames_BTHW3.shape[:2]
  instr = _call(params, cfg, 'encode_instruction', ids_BL, mask_BL)
  rgb_BTR = _call(params, cfg, 'encode_frames', frames_BTHW3.reshape((b * t,) + frames_BTHW3.shape[2:]))
  rgb_TBR = jnp.swapaxes(rgb_BTR.reshape(b, t, -1), 0, 1)

  def body(h, x):
    return _call(params, cfg, 'step', h, instr, *x)

  h0 = jnp.zeros((b, cfg.hidden), jnp.dtype(cfg.dtype))
  _, logits_TBA = jax.lax.scan(body, h0, (rgb_TBR, prev_actions(actions_BT).T))
  return jnp.swapaxes(logits_TBA, 0, 1)


class Batch(NamedTuple):
  """Trajectories padded to T: frames uint8 [B,T,H,W,3], instruction ids/mask [B,L],
  reference primitives i32 [B,T], valid bool [B,T] (steps before the end, STOP included)."""
  frames: jax.Array
  instr_ids: jax.Array
  instr_mask: jax.Array
  actions: jax.Array
  valid: jax.Array


def inflections(actions_BT, valid_BT):
  """bool [B,T]: valid steps whose reference action differs from the previous step's (the
  first step counts), VLN-CE's inflection points. numpy in, numpy out; else jax."""
  xp = np if isinstance(actions_BT, np.ndarray) else jnp
  a = actions_BT
  change = xp.concatenate([xp.ones_like(a[:, :1], bool), a[:, 1:] != a[:, :-1]], 1)
  return change & valid_BT


def inflection_coef(actions_BT: np.ndarray, valid_BT: np.ndarray) -> float:
  """VLN-CE's inflection weight: valid steps / inflection steps over a dataset (>= 1)."""
  valid = np.asarray(valid_BT, bool)
  if not valid.any():
    raise ValueError('inflection_coef needs at least one valid step')
  return float(valid.sum() / max(int(inflections(np.asarray(actions_BT), valid).sum()), 1))


def loss_fn(params: Params, cfg: Seq2SeqConfig, batch: Batch, coef: float | jax.Array = 1.0
            ) -> tuple[jax.Array, dict]:
  """Weighted cross-entropy: per episode sum_t w_t CE_t / sum_t w_t over valid steps, with
  w_t = coef at inflections and 1 elsewhere (coef = 1: plain mean), then the mean over
  episodes that have a valid step. Metrics: loss, acc (argmax == reference on valid steps)."""
  logits = apply(params, cfg, batch.frames, batch.instr_ids, batch.instr_mask, batch.actions)
  tgt = jnp.clip(jnp.asarray(batch.actions, jnp.int32), 0, NUM_ACTIONS - 1)
  valid = jnp.asarray(batch.valid, bool)
  ce = -jnp.take_along_axis(jax.nn.log_softmax(logits, -1), tgt[..., None], -1)[..., 0]
  w = jnp.where(inflections(tgt, valid), coef, 1.0) * valid
  has = jnp.sum(w, 1) > 0
  per_ep = jnp.sum(w * ce, 1) / jnp.maximum(jnp.sum(w, 1), 1e-9)
  loss = jnp.sum(jnp.where(has, per_ep, 0.0)) / jnp.maximum(jnp.sum(has), 1)
  acc = jnp.sum((jnp.argmax(logits, -1) == tgt) & valid) / jnp.maximum(jnp.sum(valid), 1)
  return loss, {'loss': loss, 'acc': acc, 'steps': jnp.sum(valid)}


# ---- the policy in a rollout ------------------------------------------------------------

class State(NamedTuple):
  h: jax.Array          # [B,D] GRU state
  prev: jax.Array       # i32[B] previous-action input (0 before the first step)
  instr: jax.Array      # [B,I] instruction encoding (computed at reset)


@dataclasses.dataclass(frozen=True)
class Seq2SeqAgent:
  """Greedy (argmax) per-step policy. Equal configs compare equal, so jitted rollouts keyed
  by the agent are shared between training's evaluation and the evaluator; the tokenizer
  (host side, for `encode`) takes no part in that."""
  cfg: Seq2SeqConfig
  tok: Any = dataclasses.field(default=None, compare=False)

  def encode(self, texts: Sequence[str]) -> list[list[int]]:
    if self.tok is None:
      raise ValueError('Seq2SeqAgent.encode needs the tokenizer (tok=...)')
    return [self.tok.encode_instruction(t, self.cfg.max_instruction_len) for t in texts]

  def reset(self, params: Params, instructions: Sequence[Sequence[int]]) -> State:
    """New episodes, one per instruction (token ids, at most max_instruction_len each)."""
    lq = self.cfg.max_instruction_len
    if len(instructions) == 0:
      raise ValueError('reset needs at least one instruction')
    ids = np.zeros((len(instructions), lq), np.int32)
    msk = np.zeros((len(instructions), lq), bool)
    for b, ins in enumerate(instructions):
      ins = list(ins)
      if not 1 <= len(ins) <= lq:
        raise ValueError(f'instruction {b} has {len(ins)} tokens; expected 1..{lq} (max_instruction_len)')
      if max(ins) >= self.cfg.vocab_size or min(ins) < 0:
        raise ValueError(f'instruction {b} has token ids outside 0..{self.cfg.vocab_size - 1} (vocab_size)')
      ids[b, :len(ins)], msk[b, :len(ins)] = ins, True
    instr = _call(params, self.cfg, 'encode_instruction', jnp.asarray(ids), jnp.asarray(msk))
    b = len(instructions)
    return State(jnp.zeros((b, self.cfg.hidden), jnp.dtype(self.cfg.dtype)), jnp.zeros((b,), jnp.int32), instr)

  def act_fn(self, params: Params, state: State, frame_BHW3: jax.Array) -> tuple[State, jax.Array, jax.Array]:
    """(state, frame uint8 [B,H,W,3]) -> (state, primitive i32[B], logits f32[B,A])."""
    _check_frames(self.cfg, frame_BHW3)
    rgb = _call(params, self.cfg, 'encode_frames', frame_BHW3)
    h, logits = _call(params, self.cfg, 'step', state.h, state.instr, rgb, state.prev)
    prim = jnp.argmax(logits, -1).astype(jnp.int32)
    return State(h, prim + 1, state.instr), prim, logits


# ---- training state (optim's AdamW, train_state's TrainState and checkpoints) -------------

RUN_FILE = 'seq2seq.json'   # marks a seq2seq-rgb run directory: configs and data provenance


def init_train_state(key: jax.Array, cfg: Seq2SeqConfig, tcfg: train_state.TrainConfig) -> train_state.TrainState:
  """Fresh `train_state.TrainState` at step 0 (params from `key`, AdamW of `optim.make_optimizer`)."""
  return _init_train_state(key, cfg, tcfg)


@functools.partial(jax.jit, static_argnums=(1, 2))
def _init_train_state(key, cfg, tcfg):
  kp, kr = jax.random.split(key)
  params = init_params(kp, cfg)
  opt = optim.make_optimizer(tcfg, params).init(params)
  return train_state.TrainState(jnp.zeros((), jnp.int32), params, opt, jax.random.key_data(kr))


def abstract_train_state(cfg: Seq2SeqConfig, tcfg: train_state.TrainConfig) -> train_state.TrainState:
  """ShapeDtypeStructs of `init_train_state` (the restore template)."""
  return jax.eval_shape(lambda k: _init_train_state(k, cfg, tcfg), jax.random.key(0))


def train_step(state: train_state.TrainState, batch: Batch, coef: jax.Array, cfg: Seq2SeqConfig,
               tcfg: train_state.TrainConfig) -> tuple[train_state.TrainState, dict]:
  """One AdamW update (`train_state.train_step`'s contract: a non-finite loss or gradient
  leaves the state unchanged and reports finite=False). coef: the inflection weight."""
  (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, cfg, batch, coef)
  return train_state.apply_gradients(state, loss, grads, metrics, tcfg)


def jit_train_step(cfg: Seq2SeqConfig, tcfg: train_state.TrainConfig):
  """`train_step` jitted for these configs, donating the state: f(state, batch, coef)."""
  f = jax.jit(train_step, static_argnums=(3, 4), donate_argnums=(0,))
  return lambda state, batch, coef: f(state, batch, jnp.float32(coef), cfg, tcfg)
