"""Tests of navid_jax.tokenizer: trained byte-level BPE and the sentencepiece path."""
import io
import json
import os
import random

import hypothesis.strategies as st
import pytest
import sentencepiece as spm
from hypothesis import given, settings

from navid_jax import actions as A
from navid_jax.config import SPECIAL_TOKENS
from navid_jax.tokenizer import Tokenizer, train_bpe

PROMPT = ("Imagine you are a robot programmed for navigation tasks. You have been given a video "
          "of historical observations and an image of the current observation <image>. Your "
          "assigned task is: '{}'. Analyze this series of images to decide your next move, "
          "which could involve turning left or right by a specific degree or moving forward a "
          "certain distance.")
OBJECTS = ['sofa', 'bed', 'table', 'chair', 'door', 'sink', 'lamp', 'shelf', 'plant', 'tv']
COLOURS = ['red', 'blue', 'green', 'white', 'black', 'yellow']
ROOMS = ['kitchen', 'bedroom', 'hallway', 'bathroom', 'living room', 'office']


def r2r_instructions(n, seed=0):
  rng = random.Random(seed)
  out = []
  for _ in range(n):
    steps = [f'{rng.choice(["Walk", "Go", "Head"])} past the {rng.choice(COLOURS)} '
             f'{rng.choice(OBJECTS)}',
             f'turn {rng.choice(["left", "right"])} into the {rng.choice(ROOMS)}',
             f'stop next to the {rng.choice(OBJECTS)}']
    out.append(', '.join(steps[:rng.randint(2, 3)]) + '.')
  return out


RXR = [  # RxR-like: long, first-person, unseen words, unicode
    "Okay, so you're facing a whitewashed archway; pivot counter-clockwise until the "
    "mahogany wardrobe is on your eleven o'clock, then stroll ~3 metres onward.",
    'Gehen Sie geradeaus bis zur Küche und bleiben Sie neben dem Kühlschrank stehen.',
    'सीधे चलिए और दरवाज़े के पास रुकिए। 向前走，在沙发旁边停下。 🚪➡️🛋️',
]


@pytest.fixture(scope='module')
def corpus():
  instr = r2r_instructions(400)
  answers = [A.format_action(a) for a in A.all_actions()]
  return instr + [PROMPT.format(i) for i in instr[:50]] + answers * 20


@pytest.fixture(scope='module')
def bpe(corpus):
  return train_bpe(corpus, vocab_size=512)


def _train_sp(path, byte_fallback=True, pad_id=-1, vocab_size=400):
  """A small sentencepiece BPE with LLaMA's settings (byte fallback, identity
  normalisation, whitespace kept)."""
  sents = r2r_instructions(300, seed=1)
  f = io.BytesIO()
  spm.SentencePieceTrainer.train(
      sentence_iterator=iter(sents), model_writer=f, vocab_size=vocab_size, model_type='bpe',
      byte_fallback=byte_fallback, character_coverage=1.0, num_threads=1, pad_id=pad_id,
      normalization_rule_name='identity', remove_extra_whitespaces=False, minloglevel=2)
  path.write_bytes(f.getvalue())
  return path


@pytest.fixture(scope='module')
def sp_path(tmp_path_factory):
  return _train_sp(tmp_path_factory.mktemp('sp') / 'tokenizer.model')


@pytest.fixture(scope='module', params=['bpe', 'sentencepiece'])
def tok(request, bpe, sp_path):
  return bpe if request.param == 'bpe' else Tokenizer.from_sentencepiece(sp_path)


# ------------------------------------------------------------------------ BPE only

def test_bpe_special_ids_and_cap(bpe):
  assert [bpe.special_id(n) for n in SPECIAL_TOKENS] == list(range(len(SPECIAL_TOKENS)))
  assert (bpe.pad_id, bpe.bos_id, bpe.eos_id, bpe.unk_id) == (0, 1, 2, 3)
  assert (bpe.his_id, bpe.his_end_id, bpe.obs_id, bpe.obs_end_id, bpe.nav_id, bpe.img_sep_id,
          bpe.frame_id) == (4, 5, 6, 7, 8, 9, 10)
  assert 300 < bpe.vocab_size <= 512 and bpe.kind == 'bpe'
  with pytest.raises(ValueError, match='vocab_size 100'):
    train_bpe(['hello'], vocab_size=100)


def test_bpe_learns_merges_and_is_deterministic(corpus, bpe):
  text = r2r_instructions(1, seed=99)[0]
  assert len(bpe.encode(text)) < len(text.encode()) / 2
  again = train_bpe(corpus, vocab_size=512)
  for t in corpus[:50] + RXR:
    assert again.encode(t) == bpe.encode(t)




# ---------------------------------------------------------------- both backends

def test_round_trip_instructions(tok):
  for text in r2r_instructions(30, seed=7) + [A.format_action(a) for a in A.all_actions()]:
    ids = tok.encode(text)
    assert all(0 <= i < tok.vocab_size for i in ids)
    assert tok.decode(ids) == text


@given(st.text(max_size=120))
@settings(max_examples=150, deadline=None)
def test_lossless_on_any_text(tok, text):
  ids = tok.encode(text)
  assert tok.decode(ids) == text
  assert not any(tok.is_special(i) for i in ids)   # no unk, no injected control ids


def test_unseen_words_and_unicode_encode_without_unk(tok):
  for text in RXR:
    ids = tok.encode(text)
    assert tok.unk_id not in ids
    assert tok.decode(ids) == text


def test_special_tokens_are_single_ids_not_injected(tok):
  ids = [tok.special_id(n) for n in SPECIAL_TOKENS]
  assert len(set(ids)) == len(SPECIAL_TOKENS) and all(0 <= i < tok.vocab_size for i in ids)
  assert tok.decode(ids, skip_special=False) == ''.join(SPECIAL_TOKENS)
  assert tok.decode(ids) == ''
  text = 'walk to the <HIS> door </s> then <NAV><FRAME> stop <s><pad><unk>'
  enc = tok.encode(text)
  assert not any(tok.is_special(i) for i in enc)
  assert tok.decode(enc) == text
  with pytest.raises(ValueError, match="'<BAD>'"):
    tok.special_id('<BAD>')


def test_bos_eos_and_decode_checks(tok):
  ids = tok.encode('go left', add_bos=True, add_eos=True)
  assert ids[0] == tok.bos_id and ids[-1] == tok.eos_id
  assert ids[1:-1] == tok.encode('go left')
  assert tok.decode(ids) == 'go left'
  assert tok.encode('') == []
  with pytest.raises(ValueError, match=str(tok.vocab_size)):
    tok.decode([tok.vocab_size])
  with pytest.raises(TypeError, match='bytes'):
    tok.encode(b'go left')


def test_save_load_identity(tok, corpus, tmp_path):
  path = tmp_path / 'tokenizer.json'
  tok.save(path)
  tok.save(path)                                          # overwrite in place
  assert os.listdir(tmp_path) == ['tokenizer.json']       # no temp file left behind
  blob = json.loads(path.read_text(encoding='utf-8'))
  assert blob['kind'] == tok.kind and blob['format'] == 'navid_jax.tokenizer'
  back = Tokenizer.load(path)
  assert back.special_ids == tok.special_ids and back.vocab_size == tok.vocab_size
  for t in corpus[:100] + RXR + ['<HIS> plain'] + r2r_instructions(20, seed=3):
    assert back.encode(t, add_bos=True, add_eos=True) == tok.encode(t, add_bos=True, add_eos=True)


def test_load_rejects_foreign_files(tmp_path):
  bad = tmp_path / 'bad.json'
  bad.write_text(json.dumps({'format': 'something-else'}))
  with pytest.raises(ValueError, match='something-else'):
    Tokenizer.load(bad)
  bad.write_text(json.dumps({'format': 'navid_jax.tokenizer', 'version': 1, 'kind': 'wordpiece'}))
  with pytest.raises(ValueError, match='wordpiece'):
    Tokenizer.load(bad)


def test_encode_instruction(tok):
  for bad in ['', '   ', '\n\t ']:
    with pytest.raises(ValueError, match=repr(bad).replace('\\', '\\\\')):
      tok.encode_instruction(bad, max_len=16)
  with pytest.raises(ValueError, match='max_len must be >= 1, got 0'):
    tok.encode_instruction('go', max_len=0)
  short = 'Walk past the sofa.'
  assert tok.encode_instruction(f'  {short}\n', 64) == tok.encode(short)
  long = ' and then '.join(r2r_instructions(20, seed=5)) + ' Finally stop at the red lamp.'
  full = tok.encode(long)
  got = tok.encode_instruction(long, max_len=16)
  assert len(full) > 16 and got == full[-16:]            # keeps the END
  assert tok.decode(got).endswith('red lamp.')


# -------------------------------------------------------------- sentencepiece only

def test_sentencepiece_id_assignment(sp_path):
  tok = Tokenizer.from_sentencepiece(sp_path)
  sp = spm.SentencePieceProcessor(model_file=str(sp_path))
  base = sp.get_piece_size()
  # LLaMA layout: <unk>, <s>, </s> are the model's own ids; the rest follow the base vocab.
  assert (tok.unk_id, tok.bos_id, tok.eos_id) == (sp.unk_id(), sp.bos_id(), sp.eos_id()) == (0, 1, 2)
  appended = [n for n in SPECIAL_TOKENS if n not in ('<unk>', '<s>', '</s>')]
  assert [tok.special_id(n) for n in appended] == list(range(base, base + len(appended)))
  assert tok.vocab_size == base + len(appended) and tok.kind == 'sentencepiece'
  text = 'Walk past the red sofa, turn left into the kitchen.'
  assert tok.encode(text) == sp.encode(text)


def test_sentencepiece_reuses_defined_pad(tmp_path):
  tok = Tokenizer.from_sentencepiece(_train_sp(tmp_path / 'pad.model', pad_id=3))
  assert tok.pad_id == 3
  assert tok.vocab_size == 400 + len(SPECIAL_TOKENS) - 4


def test_sentencepiece_without_byte_fallback_maps_unknown_to_unk(tmp_path):
  tok = Tokenizer.from_sentencepiece(_train_sp(tmp_path / 'nobf.model', byte_fallback=False,
                                               vocab_size=120))
  assert tok.unk_id in tok.encode('沙发')                  # documented limitation


def test_from_sentencepiece_missing_file(tmp_path):
  with pytest.raises(FileNotFoundError, match='nope.model'):
    Tokenizer.from_sentencepiece(tmp_path / 'nope.model')
