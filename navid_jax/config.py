"""Model sizes: frozen dataclasses and named presets (tiny, small, base, navid_7b).

Nothing reads global state: a preset is looked up by name and fields are overridden
with `dataclasses.replace` (CLI flags `--set llm.depth=4` go through `override`).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

# Special tokens of the NaVid prompt; each is a single id in every tokenizer.
SPECIAL_TOKENS = ('<pad>', '<s>', '</s>', '<unk>', '<HIS>', '</HIS>', '<OBS>', '</OBS>',
                  '<NAV>', '<IMG_SEP>', '<FRAME>')


@dataclasses.dataclass(frozen=True)
class VisionConfig:
  """EVA-CLIP-style ViT. `depth` is the number of blocks run (NaVid: 39 of ViT-g's 40)."""
  image_size: int = 224
  patch_size: int = 14
  width: int = 1408
  depth: int = 39
  heads: int = 16
  mlp_dim: int = 6144
  norm_eps: float = 1e-6
  # Blocks per iteration of the compiled loop over blocks (`nn.scan`'s unroll): 1 compiles
  # one block and loops; `depth` unrolls the tower (longer compile, no per-block loop
  # overhead: what a batch-1 agent step on a GPU wants). Same parameters and results.
  scan_unroll: int = 1
  # How pixels become patch tokens. 'patch': one linear map per patch (EVA-CLIP's conv with
  # stride = kernel = patch_size; what real weights need). 'conv': log2(patch_size) 3x3
  # stride-2 conv layers with GELU, then a linear map to `width` (Xiao et al. 2021, "Early
  # convolutions help transformers see better"): the convolutional inductive bias for a
  # tower trained from scratch. Same token grid and everything after it.
  stem: str = 'patch'

  def __post_init__(self):
    if self.stem not in ('patch', 'conv'):
      raise ValueError(f"vision stem={self.stem!r} must be 'patch' or 'conv'")
    if self.stem == 'conv' and (self.patch_size < 2 or self.patch_size & (self.patch_size - 1)):
      raise ValueError(f"vision stem='conv' needs patch_size a power of two >= 2 (one stride-2 "
                       f"conv per halving), got patch_size={self.patch_size}")
    if self.scan_unroll < 1:
      raise ValueError(f'vision scan_unroll={self.scan_unroll} must be >= 1 (1 = a loop over blocks)')
    if self.image_size % self.patch_size:
      raise ValueError(f'image_size {self.image_size} must be a multiple of patch_size {self.patch_size}')
    if self.width % self.heads:
      raise ValueError(f'vision width {self.width} must be divisible by heads {self.heads}')

  @property
  def grid(self) -> int:
    return self.image_size // self.patch_size

  @property
  def num_patches(self) -> int:
    return self.grid * self.grid

  @property
  def stem_channels(self) -> tuple[int, ...]:
    """Output channels of the 'conv' stem's stride-2 layers (doubling, ending at width/2,
    at least 16), e.g. width 256, patch 8 -> (32, 64, 128)."""
    n = self.patch_size.bit_length() - 1
    return tuple(max(16, self.width >> (n - i)) for i in range(n))


@dataclasses.dataclass(frozen=True)
class QFormerConfig:
  """BERT-style Q-Former (InstructBLIP layout): queries + instruction text share self-attention,
  queries cross-attend to patch features every `cross_every` layers."""
  width: int = 768
  depth: int = 12
  heads: int = 12
  mlp_dim: int = 3072
  num_queries: int = 32
  cross_every: int = 2
  vocab_size: int = 30522      # its own text embedding table (BERT's for real weights)
  max_text_len: int = 512      # absolute position embeddings
  norm_eps: float = 1e-12


@dataclasses.dataclass(frozen=True)
class LLMConfig:
  """LLaMA-style decoder."""
  vocab_size: int = 32000 + len(SPECIAL_TOKENS)
  width: int = 4096
  depth: int = 32
  heads: int = 32
  kv_heads: int = 32
  mlp_dim: int = 11008
  rope_theta: float = 10000.0
  max_len: int = 4096
  norm_eps: float = 1e-5
  tie_embeddings: bool = False

  def __post_init__(self):
    if self.width % self.heads:
      raise ValueError(f'llm width {self.width} must be divisible by heads {self.heads}')
    if self.heads % self.kv_heads:
      raise ValueError(f'heads {self.heads} must be a multiple of kv_heads {self.kv_heads}')

  @property
  def head_dim(self) -> int:
    return self.width // self.heads


@dataclasses.dataclass(frozen=True)
class ActionConfig:
  """Language actions: forward in `forward_cm` steps, turns in `turn_deg` steps,
  at most `max_primitives` primitives per action (the public code's 3)."""
  forward_cm: int = 25
  turn_deg: int = 15
  max_primitives: int = 3

  def __post_init__(self):
    if self.forward_cm <= 0:
      raise ValueError(f'forward_cm must be positive, got {self.forward_cm}')
    if self.turn_deg <= 0 or 360 % self.turn_deg:
      raise ValueError(f'turn_deg must be a positive divisor of 360, got {self.turn_deg}')
    if self.max_primitives < 1:
      raise ValueError(f'max_primitives must be >= 1, got {self.max_primitives}')


PACKED_ATTENTION = ('auto', 'dense', 'blocked', 'pallas')


def check_packed_block(block: Any) -> int:
  """`block` (an int, or its text) as a packed-attention block size: a multiple of 8 (cuDNN
  needs even lengths), at least 8; else ValueError naming it."""
  try:
    b = int(block) if not isinstance(block, (bool, float)) else 0
  except (TypeError, ValueError):
    b = 0
  if b < 8 or b % 8:
    raise ValueError(f'packed_block={block!r}: expected a multiple of 8, at least 8')
  return b


FRAME_AUX_POOLS = ('flat', 'mean')


@dataclasses.dataclass(frozen=True)
class NaVidConfig:
  vision: VisionConfig = VisionConfig()
  qformer: QFormerConfig = QFormerConfig()
  llm: LLMConfig = LLMConfig()
  actions: ActionConfig = ActionConfig()
  current_grid: int = 8          # current frame -> current_grid^2 tokens (64)
  history_grid: int = 2          # each history frame -> history_grid^2 tokens (4)
  use_context_token: bool = True # paper eq. 2 instruction-queried token; False = public code
  use_image_sep: bool = False    # public code: <IMG_SEP> between history frames
  use_nav_token: bool = True     # ablation: no <NAV>
  use_his_obs_tokens: bool = True  # ablation: no <HIS></HIS><OBS></OBS>
  # Not in NaVid: add a learned embedding of the primitive executed just before each frame
  # (stop / forward / left / right, or none at frame 0) to that frame's tokens: VLN-CE
  # Seq2Seq's previous-action input, which NaVid leaves to the video.
  prev_action: bool = False
  # Not in NaVid: > 0 adds a linear head on each query frame's current-frame grid tokens (as
  # the projector gives them, before the previous-primitive embedding and without the
  # instruction-queried token) that predicts the expert's action kind there (stop / forward /
  # left / right); its mean cross-entropy over the batch's query frames, times this weight,
  # joins the loss. A direct training signal for the vision tower, which otherwise learns
  # only through the LLM: the side of a turn is in the pixels, and the answer loss alone does
  # not put it into the frame tokens (experiments.side_probe, experiments/RESULTS.md).
  frame_aux_weight: float = 0.0
  # The frame head's input: 'flat', the Ng grid tokens side by side (Ng*D: which token holds a
  # feature counts), or 'mean', their mean (D: the tower must put the action into every token,
  # where any attention over the frame's tokens finds it, as the previous-primitive embedding).
  frame_aux_pool: str = 'flat'
  # > 0: the training loss gathers at most this many target tokens per packed row (the answer
  # tokens: 5-8% of a `base` pack) and runs the LM head and its log-softmax on those alone,
  # instead of on every token; the same loss (tested). A row with more targets is an error:
  # the batch builders raise naming the count (`model.check_loss_targets`), and inside the
  # step the loss turns non-finite, so the loop stops without saving (metric 'targets_over').
  # 0: the head over every token.
  loss_targets: int = 0
  history_capacity: int = 64     # frames kept in the history window (ring buffer)
  max_instruction_len: int = 96  # tokens; longer instructions keep their end
  max_answer_len: int = 16       # tokens of an answer (action sentence) incl. </s>
  dtype: str = 'float32'         # compute dtype; params stay fp32
  remat: bool = False            # rematerialise LLM blocks in training
  # Attention of the packed training forward (`model.packed_attention_kind`): 'auto' (blocked
  # on CPU, where XLA's dense path computes every pair; pallas on one GPU, 1.5-1.7x faster per
  # packed step than cuDNN's dense kernel on H100 and H200, experiments/BENCHMARKS.md),
  # 'dense', 'blocked' (block-sparse, exact: `layers.block_mask`, each query block's key
  # blocks gathered) or 'pallas' (the same blocks by `flash_sparse`'s Pallas kernels, which
  # read the block lists themselves; on a GPU packed_block must be 16, 32, 64 or 128), with
  # query and key blocks of packed_block tokens (a multiple of 8, at least 8; 32 was the
  # fastest for `base` on an H100, 128 for `small`, which sets it). Static config, so a
  # jitted step is traced once per value.
  packed_attention: str = 'auto'
  packed_block: int = 32

  def __post_init__(self):
    g = self.vision.grid
    for name in ('current_grid', 'history_grid'):
      v = getattr(self, name)
      if v < 1 or g % v:
        raise ValueError(f'{name}={v} must divide the patch grid {g}')
    if self.dtype not in ('float32', 'bfloat16', 'float16'):
      raise ValueError(f"dtype must be 'float32', 'bfloat16' or 'float16', got {self.dtype!r}")
    if self.packed_attention not in PACKED_ATTENTION:
      raise ValueError(f'packed_attention={self.packed_attention!r} unknown; expected one of {PACKED_ATTENTION}')
    check_packed_block(self.packed_block)
    if not self.frame_aux_weight >= 0:
      raise ValueError(f'frame_aux_weight={self.frame_aux_weight} must be >= 0 (0 = no frame head)')
    if self.frame_aux_pool not in FRAME_AUX_POOLS:
      raise ValueError(f'frame_aux_pool={self.frame_aux_pool!r} unknown; expected one of {FRAME_AUX_POOLS}')
    if not isinstance(self.loss_targets, int) or self.loss_targets < 0:
      raise ValueError(f'loss_targets={self.loss_targets!r} must be an int >= 0 (0 = the head over every token)')

  @property
  def compute_dtype(self) -> Any:
    return jnp.dtype(self.dtype)

  @property
  def tokens_per_history_frame(self) -> int:
    return self.history_grid ** 2 + int(self.use_context_token) + int(self.use_image_sep)

  @property
  def tokens_per_current_frame(self) -> int:
    return self.current_grid ** 2 + int(self.use_context_token)


PRESETS: dict[str, NaVidConfig] = {
    # CI: seconds on a CPU.
    'tiny': NaVidConfig(
        vision=VisionConfig(image_size=32, patch_size=8, width=32, depth=2, heads=2, mlp_dim=64),
        qformer=QFormerConfig(width=32, depth=2, heads=2, mlp_dim=64, num_queries=4,
                              cross_every=2, vocab_size=512, max_text_len=128),
        llm=LLMConfig(vocab_size=512, width=64, depth=2, heads=4, kv_heads=2, mlp_dim=128,
                      rope_theta=10000.0, max_len=2048),
        current_grid=4, history_grid=2, history_capacity=16, max_instruction_len=48,
        max_answer_len=12),
    # One GPU, about 35M parameters, 64 px frames.
    'small': NaVidConfig(
        vision=VisionConfig(image_size=64, patch_size=8, width=256, depth=6, heads=4, mlp_dim=1024),
        qformer=QFormerConfig(width=256, depth=2, heads=4, mlp_dim=1024, num_queries=8,
                              cross_every=2, vocab_size=2048, max_text_len=128),
        llm=LLMConfig(vocab_size=2048, width=512, depth=8, heads=8, kv_heads=4, mlp_dim=1408,
                      rope_theta=10000.0, max_len=4096),
        current_grid=4, history_grid=2, history_capacity=64, max_instruction_len=96,
        packed_block=128),
    # Larger single-GPU model, 112 px frames.
    'base': NaVidConfig(
        vision=VisionConfig(image_size=112, patch_size=14, width=384, depth=8, heads=6, mlp_dim=1536),
        qformer=QFormerConfig(width=384, depth=4, heads=6, mlp_dim=1536, num_queries=16,
                              cross_every=2, vocab_size=8192, max_text_len=256),
        llm=LLMConfig(vocab_size=8192, width=768, depth=12, heads=12, kv_heads=4, mlp_dim=2048,
                      rope_theta=10000.0, max_len=4096),
        current_grid=8, history_grid=2, history_capacity=128, max_instruction_len=128),
    # The paper's model: EVA-CLIP ViT-g/14 (39 blocks), BERT-base Q-Former, Vicuna-7B v1.5.
    'navid_7b': NaVidConfig(
        vision=VisionConfig(), qformer=QFormerConfig(), llm=LLMConfig(),
        current_grid=8, history_grid=2, history_capacity=400, max_instruction_len=256,
        dtype='bfloat16', remat=True),
}


def get_config(name: str = 'tiny', **overrides) -> NaVidConfig:
  """Preset by name, top-level fields replaced by `overrides`."""
  if name not in PRESETS:
    raise ValueError(f'unknown preset {name!r}; expected one of {sorted(PRESETS)}')
  return dataclasses.replace(PRESETS[name], **overrides)


def override(cfg: Any, assignments: list[str]) -> Any:
  """Apply 'a.b=value' strings to a nested frozen dataclass; values parsed by field type.
  All assignments to one dataclass are applied together, so its checks see the final values
  (train.total_steps=2 train.warmup_steps=1 works in either order); the last of repeated
  assignments to a field wins."""
  tree: dict = {}
  for item in assignments:
    if '=' not in item:
      raise ValueError(f'override {item!r} must look like field.sub=value')
    path, raw = item.split('=', 1)
    node = tree
    *heads, last = path.split('.')
    for h in heads:
      node = node.setdefault(h, {})
      if not isinstance(node, dict):
        raise ValueError(f'override {item!r}: {h!r} is set as a value elsewhere and used as a section here')
    if isinstance(node.get(last), dict):
      raise ValueError(f'override {item!r}: {last!r} is a section; set one of its fields')
    node[last] = (raw, item)
  return _apply(cfg, tree, lambda cur, name, ch: _parse(cur, name, *ch))


def replace_nested(obj: Any, changes: dict) -> Any:
  """dataclasses.replace through sections: a dict for a dataclass-valued field replaces
  within it (replace_nested(cfg, {'llm': {'max_len': 4096}})); each dataclass is replaced
  once, with all its changes, so its checks see the final values."""
  return _apply(obj, changes, lambda cur, name, v: v)


def _apply(obj: Any, changes: dict, leaf) -> Any:
  names = {f.name: f for f in dataclasses.fields(obj)}
  new = {}
  for name, ch in changes.items():
    if name not in names:
      item = ch[1] if isinstance(ch, tuple) else f'{name}.*' if isinstance(ch, dict) else name
      raise ValueError(f'override {item!r}: {type(obj).__name__} has no field {name!r}; '
                       f'expected one of {sorted(names)}')
    cur = getattr(obj, name)
    if isinstance(ch, dict):
      if not dataclasses.is_dataclass(cur):
        raise ValueError(f'override {name}.*: field {name!r} of {type(obj).__name__} is not a section')
      new[name] = _apply(cur, ch, leaf)
    else:
      new[name] = leaf(cur, name, ch)
  return dataclasses.replace(obj, **new)


def _parse(cur: Any, name: str, raw: str, item: str) -> Any:
  if isinstance(cur, bool):
    if raw.lower() not in ('true', 'false', '1', '0'):
      raise ValueError(f'override {item!r}: expected a boolean, got {raw!r}')
    return raw.lower() in ('true', '1')
  if isinstance(cur, (int, float, str)):
    try:
      return type(cur)(raw)
    except ValueError:
      raise ValueError(f'override {item!r}: expected {type(cur).__name__}, got {raw!r}') from None
  raise ValueError(f'override {item!r}: field {name!r} is not a scalar')
