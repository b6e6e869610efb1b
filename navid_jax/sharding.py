"""Sharding with jax.sharding: a device mesh, parameter rules by name, batch placement.

Mesh axes: `data` and `fsdp`. The batch (and DAgger's worlds) is split over every device
(data x fsdp, as ZeRO-3/FSDP does); large parameters and their optimiser state are split
over `fsdp` and replicated over `data`; XLA inserts the all-gathers and reduce-scatters.

Rules: a leaf's path ('llm/layers_3/mlp/up_proj/kernel', or inside an optax state
'opt_state/1/0/mu/llm/...') is matched by `re.search` against `ShardingRules.rules` in
order; the first match says REPLICATE, or which axes may carry `fsdp` (None: any). Among
those, the largest axis divisible by the fsdp size is sharded. Leaves with fewer than
`min_elems` elements are replicated whatever their name.

Multi-host: `initialize_distributed()` calls `jax.distributed.initialize` when the
environment says there is more than one process (see README, "Several devices").
"""
from __future__ import annotations

import dataclasses
import math
import os
import re
from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXES = ('data', 'fsdp')
BATCH = P(AXES)           # leading axis over every device
REPLICATE = 'replicate'

# (pattern, REPLICATE | axes that may be sharded (negative: from the end; beyond ndim:
# ignored) | None = any axis)
DEFAULT_RULES: tuple[tuple[str, Any], ...] = (
    (r'(^|/)(step|rng|count)$', REPLICATE),
    (r'(norm|LayerNorm|layernorm)[^/]*/', REPLICATE),        # norm scales and biases
    (r'(^|/)[^/]*bias$', REPLICATE),
    (r'vision/layers/', (1, 2, 3, 4)),                        # not axis 0: the scanned block axis
    (r'(embed_tokens/embedding|word_embeddings|position_embeddings?)$', (-1,)),  # width, not vocab
    (r'.*', None),
)


@dataclasses.dataclass(frozen=True)
class ShardingRules:
  """Which parameter leaves are split over `fsdp`, and along which axis."""
  rules: tuple[tuple[str, Any], ...] = DEFAULT_RULES
  min_elems: int = 2 ** 18     # smaller leaves (1 MiB in fp32) are replicated

  def __post_init__(self):
    if self.min_elems < 1:
      raise ValueError(f'ShardingRules.min_elems={self.min_elems} must be >= 1')
    for pat, act in self.rules:
      re.compile(pat)
      if not (act == REPLICATE or act is None or (isinstance(act, tuple) and
                                                  all(isinstance(a, int) for a in act))):
        raise ValueError(f'rule {pat!r}: action {act!r} must be {REPLICATE!r}, None or a tuple of axes')


# ---- mesh ---------------------------------------------------------------------------------

def parse_mesh(spec: str, num_devices: int) -> dict[str, int]:
  """'data=4,fsdp=2' -> {'data': 4, 'fsdp': 2}. Missing axes are 1; one axis may be -1
  (all devices left). The sizes must multiply to `num_devices`."""
  sizes, rest = {a: 1 for a in AXES}, None
  for part in filter(None, (p.strip() for p in spec.split(','))):
    name, eq, val = part.partition('=')
    name = name.strip()
    if not eq or name not in AXES:
      raise ValueError(f'mesh {spec!r}: item {part!r} must be AXIS=SIZE with AXIS in {AXES}')
    try:
      n = int(val)
    except ValueError:
      raise ValueError(f'mesh {spec!r}: size {val!r} of {name!r} is not an integer') from None
    if n == -1:
      if rest is not None:
        raise ValueError(f'mesh {spec!r}: only one axis may be -1')
      rest = name
    elif n < 1:
      raise ValueError(f'mesh {spec!r}: size of {name!r} must be >= 1 or -1, got {n}')
    sizes[name] = n
  if rest is not None:
    known = math.prod(v for k, v in sizes.items() if k != rest)
    if num_devices % known:
      raise ValueError(f'mesh {spec!r}: {num_devices} devices are not a multiple of {known}')
    sizes[rest] = num_devices // known
  if math.prod(sizes.values()) != num_devices:
    raise ValueError(f'mesh {spec!r} has {math.prod(sizes.values())} devices '
                     f'({"x".join(map(str, sizes.values()))}); expected {num_devices} (jax.devices())')
  return sizes


def make_mesh(spec: str = 'data=-1', devices: Sequence[Any] | None = None) -> Mesh:
  """A ('data', 'fsdp') Mesh over `devices` (default: all, in the topology-aware order of
  mesh_utils); `spec` as `parse_mesh`."""
  devices = list(jax.devices() if devices is None else devices)
  sizes = parse_mesh(spec, len(devices))
  shape = tuple(sizes[a] for a in AXES)
  try:
    from jax.experimental import mesh_utils
    grid = mesh_utils.create_device_mesh(shape, devices)
  except (ValueError, NotImplementedError, AssertionError):  # odd shapes on some topologies
    grid = np.asarray(devices, dtype=object).reshape(shape)
  return Mesh(grid, AXES)


# ---- parameter rules -------------------------------------------------------------------------

def leaf_name(path) -> str:
  """A tree path as 'a/b/0/c' (dict keys, attribute names and indices)."""
  out = []
  for k in path:
    for attr in ('key', 'name', 'idx'):
      if hasattr(k, attr):
        out.append(str(getattr(k, attr)))
        break
    else:
      out.append(str(k))
  return '/'.join(out)


def spec_for(name: str, shape: Sequence[int], fsdp: int, rules: ShardingRules = ShardingRules()) -> P:
  """PartitionSpec of one leaf by its name and shape, for an fsdp axis of size `fsdp`."""
  shape = tuple(shape)
  if fsdp == 1 or math.prod(shape) < rules.min_elems:
    return P()
  for pat, act in rules.rules:
    if re.search(pat, name):
      break
  else:
    return P()
  if act == REPLICATE:
    return P()
  nd = len(shape)
  axes = range(nd) if act is None else sorted({a % nd for a in act if -nd <= a < nd})
  ok = [a for a in axes if shape[a] % fsdp == 0]
  if not ok:
    return P()
  best = max(ok, key=lambda a: (shape[a], -a))  # largest, the first on ties
  return P(*(('fsdp' if a == best else None) for a in range(nd)))


def tree_specs(tree: Any, fsdp: int, rules: ShardingRules = ShardingRules()) -> Any:
  """PartitionSpecs for every leaf of `tree` (arrays or ShapeDtypeStructs)."""
  return jax.tree_util.tree_map_with_path(
      lambda p, x: spec_for(leaf_name(p), np.shape(x), fsdp, rules), tree)


def tree_shardings(tree: Any, mesh: Mesh, rules: ShardingRules = ShardingRules()) -> Any:
  """NamedShardings on `mesh` for every leaf of `tree` by the rules."""
  return jax.tree.map(lambda s: NamedSharding(mesh, s), tree_specs(tree, mesh.shape['fsdp'], rules),
                      is_leaf=lambda s: isinstance(s, P))


def shard_shape(shape: Sequence[int], spec: P, axis_sizes: dict[str, int]) -> tuple[int, ...]:
  """Per-device shape of a global `shape` under `spec` on a mesh of `axis_sizes`."""
  out = list(shape)
  for i, names in enumerate(tuple(spec)):
    if names is None:
      continue
    for n in (names if isinstance(names, tuple) else (names,)):
      if out[i] % axis_sizes[n]:
        raise ValueError(f'axis {i} of shape {tuple(shape)} is not divisible by {n}={axis_sizes[n]}')
      out[i] //= axis_sizes[n]
  return tuple(out)


def per_device_bytes(tree: Any, specs: Any, axis_sizes: dict[str, int]) -> int:
  """Bytes one device holds of `tree` (ShapeDtypeStructs) under `specs` (no devices needed)."""
  leaves = jax.tree.leaves(tree)
  spec_leaves = jax.tree.leaves(specs, is_leaf=lambda s: isinstance(s, P))
  return int(sum(math.prod(shard_shape(x.shape, s, axis_sizes)) * np.dtype(x.dtype).itemsize
                 for x, s in zip(leaves, spec_leaves, strict=True)))


# ---- placement ---------------------------------------------------------------------------------

def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Leading axis split over every device of the mesh."""
  return NamedSharding(mesh, BATCH)


def put_global(tree: Any, shardings: Any) -> Any:
  """Host arrays that every process holds whole -> global jax.Arrays with `shardings`
  (a sharding or a matching tree). Each process fills only its addressable shards, so
  this is right on several hosts too."""
  if isinstance(shardings, jax.sharding.Sharding):
    shardings = jax.tree.map(lambda _: shardings, tree)

  def put(x, s):
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, s, lambda idx: x[idx])
  return jax.tree.map(put, tree, shardings)


def shard_batch(tree: Any, mesh: Mesh) -> Any:
  """A batch (every leaf [B, ...], B divisible by the device count) split over the mesh."""
  n = mesh.size
  for x in jax.tree.leaves(tree):
    if np.ndim(x) == 0 or np.shape(x)[0] % n:
      raise ValueError(f'batch leaf of shape {np.shape(x)}: leading axis must be a multiple of '
                       f'the {n} devices of the mesh {dict(mesh.shape)}')
  return put_global(jax.device_get(tree), batch_sharding(mesh))


def to_host(tree: Any) -> Any:
  """Numpy copies of global arrays: `jax.device_get` on one host; on several, gathered
  from every process first (every process must call it)."""
  if jax.process_count() == 1:
    return jax.device_get(tree)
  from jax.experimental import multihost_utils
  return multihost_utils.process_allgather(tree, tiled=True)


def pad_batch(tree: Any, multiple: int) -> tuple[Any, int]:
  """Pad every leaf's leading axis to a multiple of `multiple` by repeating the last row.
  Returns (padded tree, the original batch size)."""
  tree = jax.device_get(tree)
  b = int(np.shape(jax.tree.leaves(tree)[0])[0])
  pad = (-b) % multiple
  if pad:
    tree = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], pad, 0)], 0), tree)
  return tree, b


def place(tree: Any, mesh: Mesh, rules: ShardingRules = ShardingRules()) -> Any:
  """Put a tree of (host or device) arrays onto the mesh by the parameter rules."""
  return jax.device_put(tree, tree_shardings(tree, mesh, rules))


def abstract_with_shardings(abstract: Any, mesh: Mesh, rules: ShardingRules = ShardingRules()) -> Any:
  """ShapeDtypeStructs carrying the rules' shardings (orbax restore targets, jit specs)."""
  sh = tree_shardings(abstract, mesh, rules)
  return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract, sh)


def sharded_init(init_fn, mesh: Mesh, *args, rules: ShardingRules = ShardingRules()) -> Any:
  """`init_fn(*args)` created directly sharded: the output shapes from `jax.eval_shape`,
  then `jit(init_fn, out_shardings=...)`, so no device ever holds the whole tree."""
  shardings = tree_shardings(jax.eval_shape(init_fn, *args), mesh, rules)
  return jax.jit(init_fn, out_shardings=shardings)(*args)


# ---- several hosts ---------------------------------------------------------------------------------

def initialize_distributed(env: dict | None = None) -> bool:
  """`jax.distributed.initialize` when the environment names more than one process:
  JAX_COORDINATOR_ADDRESS (host:port), JAX_NUM_PROCESSES, JAX_PROCESS_ID; or a SLURM /
  Open MPI job of several tasks (jax detects those itself). Returns True if initialised.
  Call before any other jax call; a second call does nothing."""
  if jax.distributed.is_initialized():
    return True
  env = os.environ if env is None else env
  n = env.get('JAX_NUM_PROCESSES')
  if n is not None:
    try:
      n_i, pid = int(n), int(env.get('JAX_PROCESS_ID', ''))
    except ValueError:
      raise ValueError(f'JAX_NUM_PROCESSES={n!r} and JAX_PROCESS_ID={env.get("JAX_PROCESS_ID")!r} '
                       'must be integers') from None
    if n_i <= 1:
      return False
    addr = env.get('JAX_COORDINATOR_ADDRESS')
    if not addr:
      raise ValueError(f'JAX_NUM_PROCESSES={n_i} needs JAX_COORDINATOR_ADDRESS=host:port of process 0')
    if not 0 <= pid < n_i:
      raise ValueError(f'JAX_PROCESS_ID={pid} must lie in [0, {n_i})')
    jax.distributed.initialize(coordinator_address=addr, num_processes=n_i, process_id=pid)
    return True
  for var in ('SLURM_NTASKS', 'OMPI_COMM_WORLD_SIZE'):
    if int(env.get(var, '1') or 1) > 1:
      jax.distributed.initialize()
      return True
  return False
