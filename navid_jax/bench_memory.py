"""Memory plan of full fine-tuning with AdamW, bytes per device, from `jax.eval_shape`.

`python -m experiments.bench memory [flags]` calls `main(argv)`. Nothing is allocated and
no device is needed: the plan is for a mesh of N devices given by its sizes.

Per device, on a mesh data=N/fsdp, fsdp (default fsdp=N: every device holds 1/N):
  params       fp32 TrainState params under the sharding rules (`navid_jax.sharding`)
  grads        fp32 gradients of the trainable leaves, sharded like their params
               (train_vision=False: the ViT gets none)
  opt_state    the optax state of `optim.make_optimizer` (AdamW mu, nu), sharded alike
  activations  residuals the backward pass keeps, with the preset's remat, for the
               device's share of the batch (batch / N rows): the outputs of the jaxpr of
               `jax.vjp(loss)` that are not inputs (params, batch), each counted once
  block_peak   one LLM block's internals recomputed in the backward pass (remat): the
               residuals of a 1-block LLM without remat minus those with it
  batch        the device's rows of the input batch
total = the sum. A lower bound of the peak: XLA's temporaries (fusion buffers, collectives'
gathered weights of one layer) come on top.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from navid_jax import data, model, optim, sequence, sharding, train_state
from navid_jax.config import NaVidConfig, get_config, override

GIB = 2 ** 30
H100_BYTES = 80 * 10 ** 9      # HBM3 of one H100 SXM (80 GB)
PARTS = ('params', 'grads', 'opt_state', 'activations', 'block_peak', 'batch')


def abstract_batch(cfg: NaVidConfig, batch: int, seq_len: int, frames: int) -> model.Batch:
  """ShapeDtypeStructs of a training batch: meta [B,T], frames uint8 [B,F,H,W,3]."""
  i32 = lambda *s: jax.ShapeDtypeStruct(s, jnp.int32)
  meta = sequence.TokenMeta(*[i32(batch, seq_len)] * (len(sequence.TokenMeta._fields) - 1),
                            loss_w=jax.ShapeDtypeStruct((batch, seq_len), jnp.float32))
  hw = cfg.vision.image_size
  return model.Batch(meta, jax.ShapeDtypeStruct((batch, frames, hw, hw, 3), jnp.uint8),
                     i32(batch, cfg.max_instruction_len),
                     jax.ShapeDtypeStruct((batch, cfg.max_instruction_len), jnp.bool_))


def _nbytes(avals) -> int:
  return int(sum(math.prod(a.shape) * np.dtype(a.dtype).itemsize for a in avals))


def residuals(cfg: NaVidConfig, tcfg: train_state.TrainConfig, batch: model.Batch) -> list:
  """Avals of the residuals `jax.vjp` of the loss keeps for the backward pass (w.r.t. the
  trainable parameters; frozen ones behind stop_gradient), inputs excluded, each once."""
  params = model.abstract_params(cfg)
  frozen = optim.frozen_keys(tcfg, params)
  train = {k: v for k, v in params.items() if k not in frozen}
  fixed = {k: v for k, v in params.items() if k in frozen}

  def bwd(t, f, b):
    loss = lambda t_: model.loss_fn({**t_, **jax.lax.stop_gradient(f)}, cfg, b)[0]
    return jax.vjp(loss, t)[1]

  closed = jax.make_jaxpr(bwd)(train, fixed, batch)
  jaxpr = closed.jaxpr
  inputs = set(map(id, jaxpr.invars))
  seen, avals = set(), []
  for v in jaxpr.outvars:
    if isinstance(v, jax.extend.core.Literal) or id(v) in inputs or id(v) in seen:
      continue
    seen.add(id(v))
    avals.append(v.aval)
  return avals


def top_residuals(avals: list, n: int = 6) -> list[dict]:
  """The n largest groups of residuals of one shape and dtype: bytes, shape, dtype, count."""
  groups: dict = {}
  for a in avals:
    k = (tuple(a.shape), str(a.dtype))
    groups[k] = groups.get(k, 0) + 1
  rows = [dict(bytes=_nbytes([jax.ShapeDtypeStruct(s, d)]) * c, shape=list(s), dtype=d, count=c)
          for (s, d), c in groups.items()]
  return sorted(rows, key=lambda r: -r['bytes'])[:n]


def plan(cfg: NaVidConfig, tcfg: train_state.TrainConfig, devices: int, batch: int, seq_len: int,
         frames: int, mesh: str = '', rules: sharding.ShardingRules = sharding.ShardingRules(),
         activations: bool = True) -> dict[str, Any]:
  """Bytes per device of each of PARTS (and 'total') on a mesh of `devices` devices
  (`mesh` as `sharding.parse_mesh`, default fsdp over all of them), global `batch` rows."""
  sizes = sharding.parse_mesh(mesh or f'fsdp={devices}', devices)
  if batch % devices:
    raise ValueError(f'batch {batch} does not split over {devices} devices; expected a multiple')
  state = train_state.abstract_train_state(cfg, tcfg)
  fsdp = sizes['fsdp']
  specs = sharding.tree_specs(state, fsdp, rules)
  frozen = optim.frozen_keys(tcfg, state.params)
  trainable = {k: v for k, v in state.params.items() if k not in frozen}
  out = dict(devices=devices, mesh=sizes, batch=batch, local_batch=batch // devices, seq_len=seq_len,
             frames=frames, params_count=model.num_params(state.params),
             trainable_count=model.num_params(trainable))
  out['params'] = sharding.per_device_bytes(state.params, specs.params, sizes)
  out['grads'] = sharding.per_device_bytes(trainable, {k: specs.params[k] for k in trainable}, sizes)
  out['opt_state'] = sharding.per_device_bytes(state.opt_state, specs.opt_state, sizes)
  local = abstract_batch(cfg, batch // devices, seq_len, frames)
  out['batch'] = _nbytes(jax.tree.leaves(local))
  if activations:
    res = residuals(cfg, tcfg, local)
    out['activations'], out['top_residuals'] = _nbytes(res), top_residuals(res)
    one = lambda remat: dataclasses.replace(cfg, remat=remat, llm=dataclasses.replace(cfg.llm, depth=1))
    out['block_peak'] = max(0, _nbytes(residuals(one(False), tcfg, local))
                            - _nbytes(residuals(one(True), tcfg, local)))
  else:
    out['activations'] = out['block_peak'] = 0
    out['top_residuals'] = []
  out['total'] = sum(out[k] for k in PARTS)
  return out


def _fmt(n: int) -> str:
  return f'{n / GIB:.2f} GiB' if n >= GIB else f'{n / 2 ** 20:.1f} MiB'


def table(rows: list[dict]) -> str:
  head = ['devices', 'mesh', 'B/dev'] + list(PARTS) + ['total', f'fits {H100_BYTES / 1e9:.0f} GB']
  lines = [' | '.join(head)]
  for r in rows:
    mesh = f'{r["mesh"]["data"]}x{r["mesh"]["fsdp"]}'
    lines.append(' | '.join([str(r['devices']), mesh, str(r['local_batch'])]
                            + [_fmt(r[k]) for k in PARTS + ('total',)]
                            + ['yes' if r['total'] < H100_BYTES else 'no']))
  return '\n'.join(lines)


def parse_args(argv):
  p = argparse.ArgumentParser(prog='python -m experiments.bench memory', description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--preset', default='navid_7b', help='model and train preset')
  p.add_argument('--devices', default='8,16', help='device counts, comma-separated')
  p.add_argument('--mesh', default='', help="e.g. 'data=2,fsdp=-1'; default fsdp over all devices")
  p.add_argument('--batch', type=int, default=0, help='global batch; 0 = the train preset batch_size')
  p.add_argument('--seq-len', type=int, default=4096, help='packed sequence length T (the LLM max_len)')
  p.add_argument('--frames', type=int, default=400, help='frames per trajectory F (sim max_steps)')
  p.add_argument('--train-vision', choices=('preset', 'true', 'false'), default='preset')
  p.add_argument('--set', nargs='*', default=[], metavar='FIELD=VALUE', help='model overrides')
  p.add_argument('--no-activations', action='store_true', help='parameters and optimiser only')
  p.add_argument('--out', default='bench_memory.json')
  return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
  """CLI entry: prints the table, writes JSON to --out (atomically), returns the result."""
  a = parse_args(argv)
  cfg = override(get_config(a.preset), a.set)
  tcfg = train_state.get_train_config(a.preset if a.preset in train_state.TRAIN_PRESETS else 'tiny')
  if a.train_vision != 'preset':
    tcfg = dataclasses.replace(tcfg, train_vision=a.train_vision == 'true')
  batch = a.batch or tcfg.batch_size
  try:
    counts = [int(x) for x in a.devices.split(',') if x]
  except ValueError:
    raise SystemExit(f'--devices {a.devices!r}: expected comma-separated integers') from None
  rows = [plan(cfg, tcfg, n, batch, a.seq_len, a.frames, a.mesh, activations=not a.no_activations)
          for n in counts]
  dev = jax.devices()[0]
  result = dict(device=f'none needed (eval_shape; ran on {dev.platform})', preset=a.preset,
                dtype=cfg.dtype, remat=cfg.remat, train_vision=tcfg.train_vision, args=vars(a), rows=rows)
  print(f'memory plan: {a.preset} AdamW, {cfg.dtype} compute, remat={cfg.remat}, '
        f'train_vision={tcfg.train_vision}, global batch {batch}, T={a.seq_len}, F={a.frames}; '
        f'{rows[0]["params_count"] / 1e9:.2f}B params ({rows[0]["trainable_count"] / 1e9:.2f}B trained); '
        f'from eval_shape on {dev.platform}, nothing allocated')
  print(table(rows))
  for r in rows[:1]:
    for t in r['top_residuals'][:3]:
      print(f'  largest residuals at {r["devices"]} devices: {t["count"]} x {t["dtype"]}{t["shape"]} = '
            f'{t["bytes"] / GIB:.2f} GiB')
  data.write_json_atomic(a.out, result, indent=1, default=str)
  print(f'wrote {a.out}')
  return result


if __name__ == '__main__':
  main()
