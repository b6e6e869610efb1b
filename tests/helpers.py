"""Shared tiny fixtures for model-level tests: a tokenizer trained on a few sentences,
the tiny config, random parameters."""
from __future__ import annotations

import functools
import os

import jax
import numpy as np

from navid_jax import actions, model, sequence
from navid_jax.config import get_config
from navid_jax.tokenizer import train_bpe

TEXTS = [
    'walk past the red sofa and turn left into the kitchen, stop near the fridge',
    'go forward through the door, then turn right at the blue table and stop',
    'exit the bedroom, walk down the hallway and wait by the green plant',
] * 20


# One jitted program for the tests' whole-episode encodes (cfg static): eager, the tiny
# ViT + Q-Former dispatch op by op, about 14 s a call cold on 2 cores against about 4 s
# for the compile, and the cache then shares it across tests and runs.
encode_episode = jax.jit(model.encode_episode, static_argnums=(1,))


def cpu_devices_env(n: int) -> dict:
  """The environment for a subprocess on n CPU devices (the count is fixed when jax
  starts), keeping the XLA flags this process has (conftest's compile level)."""
  flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n}".strip()
  return dict(os.environ, JAX_PLATFORMS='cpu', XLA_FLAGS=flags)


@functools.lru_cache(maxsize=None)
def tokenizer():
  texts = TEXTS + [actions.format_action(a) for a in actions.all_actions()] * 5
  texts += [sequence.NAV_PROMPT, sequence.REASON_PROMPT, 'USER: ASSISTANT:']
  return train_bpe(texts, 400)


@functools.lru_cache(maxsize=None)
def tiny(**overrides):
  cfg = get_config('tiny', **overrides)
  return cfg, model.init_params(jax.random.key(0), cfg)


def instruction_arrays(cfg, instrs):
  ids = np.zeros((len(instrs), cfg.max_instruction_len), np.int32)
  msk = np.zeros_like(ids, bool)
  for b, ins in enumerate(instrs):
    ids[b, :len(ins)], msk[b, :len(ins)] = ins, True
  return ids, msk


def tiny_packed_episode(cfg, params, frames: int = 10, queries=(0, 3, 6, 9)):
  """A one-row packed trajectory of the tiny model and its encoded frames: (template,
  branches, meta, hist, cur); branch t asks at frame t with the answer of action t % 10."""
  tok = tokenizer()
  tp = sequence.Template.build(tok, cfg)
  ins = tok.encode_instruction(TEXTS[1], cfg.max_instruction_len)
  br = [(t, tp.nav_prompt(ins[:8]), actions.answer_ids(tok, actions.action_from_index(t % 10))) for t in queries]
  meta = sequence.stack([sequence.pack_trajectory(tp, br)])
  pix = np.random.default_rng(0).integers(0, 256, (1, frames, cfg.vision.image_size, cfg.vision.image_size, 3))
  ids, msk = instruction_arrays(cfg, [ins])
  hist, cur = encode_episode(params, cfg, jax.numpy.asarray(pix.astype(np.uint8)), jax.numpy.asarray(ids),
                             jax.numpy.asarray(msk))
  return tp, br, meta, hist, cur
