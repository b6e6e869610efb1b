"""Text tokenizer: a byte-level BPE trained on the train split, or a sentencepiece model
(real Vicuna), both with the NaVid special tokens (`config.SPECIAL_TOKENS`) as single ids.

Special tokens are control ids only. `encode` treats its input as plain text, always: an
instruction containing "<HIS>" encodes as the characters '<', 'H', 'I', 'S', '>', never as
the <HIS> id. Control ids enter a sequence only through `special_id` / the properties
(`bos_id`, `his_id`, ...) and `encode(..., add_bos, add_eos)`; `sequence.py` places them.

Id assignment:
* BPE (`train_bpe`): SPECIAL_TOKENS take ids 0..10 in their order (pad=0, bos=1, eos=2,
  unk=3, <HIS>=4, </HIS>=5, <OBS>=6, </OBS>=7, <NAV>=8, <IMG_SEP>=9, <FRAME>=10), then
  the 256 byte symbols, then merges up to `vocab_size`. Byte-level: every string (any
  unicode) encodes losslessly with no unknown token; `decode(encode(s)) == s`.
* sentencepiece (`from_sentencepiece`): base ids are the model's own. A special token
  whose string is already a piece of the model (LLaMA: <unk>=0, <s>=1, </s>=2) keeps that
  id, so pretrained bos/eos embeddings are used; the others are appended after the base
  vocabulary in SPECIAL_TOKENS order (LLaMA: <pad>=32000, <HIS>=32001, ..., <FRAME>=32007,
  vocab_size 32008). Unknown characters map to unk unless the model has byte fallback
  (LLaMA's does); `decode(encode(s)) == s` only under identity normalisation with
  whitespace kept (LLaMA's settings; a default NFKC model folds e.g. '，' to ',').

Saved as ONE JSON file ({"format", "version", "kind", ...}; the sentencepiece proto is
embedded base64), written atomically (temp file in the same folder, then os.replace).
"""
from __future__ import annotations

import base64
import json
import os
import tempfile
from typing import Iterable, Sequence

import sentencepiece as spm
import tokenizers
from tokenizers import decoders, models, pre_tokenizers, trainers

from navid_jax.config import SPECIAL_TOKENS

FORMAT = 'navid_jax.tokenizer'
VERSION = 1
_NUM_BYTES = 256


class Tokenizer:
  """A BPE (`kind == 'bpe'`) or sentencepiece (`kind == 'sentencepiece'`) tokenizer with
  the NaVid special tokens. Build with `train_bpe`, `Tokenizer.load` or
  `Tokenizer.from_sentencepiece`; the constructor is private."""

  def __init__(self, *, hf: tokenizers.Tokenizer | None = None,
               sp: spm.SentencePieceProcessor | None = None,
               special_ids: dict[str, int] | None = None, vocab_size: int | None = None):
    if (hf is None) == (sp is None):
      raise ValueError('Tokenizer needs exactly one of hf= or sp=; use train_bpe, load or '
                       'from_sentencepiece')
    self._hf, self._sp = hf, sp
    if hf is not None:
      hf.encode_special_tokens = True   # special strings in text are plain text
      special_ids = {name: hf.token_to_id(name) for name in SPECIAL_TOKENS}
      vocab_size = hf.get_vocab_size(with_added_tokens=True)
    if special_ids is None or vocab_size is None:
      raise ValueError('a sentencepiece Tokenizer needs special_ids= and vocab_size=')
    missing = [n for n in SPECIAL_TOKENS if special_ids.get(n) is None]
    if missing:
      raise ValueError(f'tokenizer lacks special tokens {missing}; expected all of {SPECIAL_TOKENS}')
    self._special = dict(special_ids)
    self._special_set = frozenset(self._special.values())
    self._vocab_size = int(vocab_size)

  # ------------------------------------------------------------------ construction
  @classmethod
  def from_sentencepiece(cls, model_path: str | os.PathLike) -> 'Tokenizer':
    """Wrap a sentencepiece `tokenizer.model`; special ids as in the module docstring."""
    path = os.fspath(model_path)
    if not os.path.isfile(path):
      raise FileNotFoundError(f'sentencepiece model {path!r} does not exist')
    with open(path, 'rb') as f:
      return cls._from_sp_proto(f.read())

  @classmethod
  def _from_sp_proto(cls, proto: bytes) -> 'Tokenizer':
    sp = spm.SentencePieceProcessor(model_proto=proto)
    base = sp.get_piece_size()
    special, nxt = {}, base
    for name in SPECIAL_TOKENS:
      i = sp.piece_to_id(name)
      if 0 <= i < base and sp.id_to_piece(i) == name:
        special[name] = i
      else:
        special[name], nxt = nxt, nxt + 1
    return cls(sp=sp, special_ids=special, vocab_size=nxt)

  @classmethod
  def load(cls, path: str | os.PathLike) -> 'Tokenizer':
    """Load a tokenizer written by `save`."""
    path = os.fspath(path)
    with open(path, encoding='utf-8') as f:
      blob = json.load(f)
    if not isinstance(blob, dict) or blob.get('format') != FORMAT:
      raise ValueError(f'{path!r} is not a {FORMAT} file (format={blob.get("format")!r})'
                       if isinstance(blob, dict) else f'{path!r} is not a {FORMAT} file')
    if blob.get('version') != VERSION:
      raise ValueError(f'{path!r}: version {blob.get("version")!r}, expected {VERSION}')
    kind = blob.get('kind')
    needed = {'bpe': 'hf', 'sentencepiece': 'sp_model'}.get(kind)
    if needed is not None and needed not in blob:
      raise ValueError(f'{path!r}: kind {kind!r} but no {needed!r} entry')
    if kind == 'bpe':
      return cls(hf=tokenizers.Tokenizer.from_str(json.dumps(blob['hf'])))
    if kind == 'sentencepiece':
      tok = cls._from_sp_proto(base64.b64decode(blob['sp_model']))
      if tok._special != blob['special_ids']:
        raise ValueError(f'{path!r}: stored special ids {blob["special_ids"]} differ from '
                         f'the ones derived from its model {tok._special}')
      return tok
    raise ValueError(f"{path!r}: kind {kind!r}, expected 'bpe' or 'sentencepiece'")

  def save(self, path: str | os.PathLike) -> None:
    """Write one JSON file atomically (temp file beside `path`, then os.replace)."""
    path = os.fspath(path)
    blob = {'format': FORMAT, 'version': VERSION, 'kind': self.kind,
            'special_tokens': list(SPECIAL_TOKENS), 'special_ids': self._special,
            'vocab_size': self._vocab_size}
    if self._hf is not None:
      blob['hf'] = json.loads(self._hf.to_str())
    else:
      blob['sp_model'] = base64.b64encode(self._sp.serialized_model_proto()).decode('ascii')
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix='.tokenizer-', suffix='.json.tmp', dir=folder)
    try:
      os.chmod(tmp, 0o644)        # mkstemp's 0600 would make a shared checkpoint unreadable
      with os.fdopen(fd, 'w', encoding='utf-8') as f:
        json.dump(blob, f, ensure_ascii=False)
        f.flush()
        os.fsync(f.fileno())
      os.replace(tmp, path)
    except BaseException:
      if os.path.exists(tmp):
        os.remove(tmp)
      raise

  # ------------------------------------------------------------------------ ids
  @property
  def kind(self) -> str:
    return 'bpe' if self._hf is not None else 'sentencepiece'

  @property
  def vocab_size(self) -> int:
    """Number of ids incl. special tokens; every id is in [0, vocab_size)."""
    return self._vocab_size

  def special_id(self, name: str) -> int:
    """Id of a special token by its string, e.g. special_id('<HIS>')."""
    if name not in self._special:
      raise ValueError(f'unknown special token {name!r}; expected one of {SPECIAL_TOKENS}')
    return self._special[name]

  @property
  def special_ids(self) -> dict[str, int]:
    return dict(self._special)

  def is_special(self, i: int) -> bool:
    return int(i) in self._special_set

  pad_id = property(lambda self: self._special['<pad>'])
  bos_id = property(lambda self: self._special['<s>'])
  eos_id = property(lambda self: self._special['</s>'])
  unk_id = property(lambda self: self._special['<unk>'])
  his_id = property(lambda self: self._special['<HIS>'])
  his_end_id = property(lambda self: self._special['</HIS>'])
  obs_id = property(lambda self: self._special['<OBS>'])
  obs_end_id = property(lambda self: self._special['</OBS>'])
  nav_id = property(lambda self: self._special['<NAV>'])
  img_sep_id = property(lambda self: self._special['<IMG_SEP>'])
  frame_id = property(lambda self: self._special['<FRAME>'])

  # ------------------------------------------------------------------ encode/decode
  def encode(self, text: str, add_bos: bool = False, add_eos: bool = False) -> list[int]:
    """Plain text -> ids (special-token strings in `text` are text, never control ids).
    sentencepiece adds its dummy-prefix space at the start of each call, as LLaMA does."""
    if not isinstance(text, str):
      raise TypeError(f'encode expects str, got {type(text).__name__} {text!r:.80}')
    if self._hf is not None:
      ids = self._hf.encode(text, add_special_tokens=False).ids
    else:
      ids = self._sp.encode(text, out_type=int) if text else []
    return [self.bos_id] * add_bos + list(ids) + [self.eos_id] * add_eos

  def decode(self, ids: Sequence[int], skip_special: bool = True) -> str:
    """Ids -> text. skip_special drops every special id (pad, bos, eos, unk, NaVid
    tokens); otherwise they appear as their strings. Ids outside the vocab raise."""
    ids = [int(i) for i in ids]
    bad = [i for i in ids if not 0 <= i < self._vocab_size]
    if bad:
      raise ValueError(f'ids {bad[:8]} out of range; expected 0..{self._vocab_size - 1}')
    if self._hf is not None:
      return self._hf.decode(ids, skip_special_tokens=skip_special)
    names = {v: k for k, v in self._special.items()}
    out, run = [], []
    for i in ids + [None]:
      if i is None or i in self._special_set:
        if run:
          out.append(self._sp.decode(run))
          run = []
        if i is not None and not skip_special:
          out.append(names[i])
      else:
        run.append(i)
    return ''.join(out)

  def encode_instruction(self, text: str, max_len: int) -> list[int]:
    """Instruction -> at most `max_len` ids, no bos/eos.

    Leading/trailing whitespace is stripped. An empty or whitespace-only instruction
    raises ValueError. A longer one is truncated keeping its END (the last `max_len`
    ids, as LLaMA-VID does: the goal is usually stated last); with byte-level BPE the cut
    may fall inside a multi-byte character, which the model sees as a partial byte run.
    """
    if not isinstance(text, str):
      raise TypeError(f'instruction must be str, got {type(text).__name__} {text!r:.80}')
    if max_len < 1:
      raise ValueError(f'max_len must be >= 1, got {max_len}')
    stripped = text.strip()
    if not stripped:
      raise ValueError(f'instruction is empty or whitespace-only: {text!r:.80}')
    return self.encode(stripped)[-max_len:]

  def __repr__(self) -> str:
    return f'Tokenizer(kind={self.kind!r}, vocab_size={self._vocab_size})'


def train_bpe(texts: Iterable[str], vocab_size: int, min_frequency: int = 2) -> Tokenizer:
  """Train a byte-level BPE on `texts` (the train split's instructions, prompts, answers).

  vocab_size caps the total (special tokens + 256 bytes + merges); it must be at least
  len(SPECIAL_TOKENS) + 256 = 267. A small corpus may give fewer ids: read `.vocab_size`.
  Deterministic for a given corpus. Special-token strings inside `texts` are split out
  of training words, so no merge learns them.
  """
  floor = len(SPECIAL_TOKENS) + _NUM_BYTES
  if vocab_size < floor:
    raise ValueError(f'vocab_size {vocab_size} too small; byte-level BPE needs >= {floor} '
                     f'({len(SPECIAL_TOKENS)} special tokens + {_NUM_BYTES} bytes)')
  hf = tokenizers.Tokenizer(models.BPE())
  hf.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
  hf.decoder = decoders.ByteLevel()
  trainer = trainers.BpeTrainer(vocab_size=vocab_size, min_frequency=min_frequency,
                                special_tokens=list(SPECIAL_TOKENS), show_progress=False,
                                initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
  hf.train_from_iterator((t for t in texts if isinstance(t, str)), trainer=trainer)
  for i, name in enumerate(SPECIAL_TOKENS):
    if hf.token_to_id(name) != i:
      raise RuntimeError(f'special token {name!r} got id {hf.token_to_id(name)}, expected {i}')
  return Tokenizer(hf=hf)
