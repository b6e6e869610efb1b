"""Evaluate a NaVid checkpoint or a baseline: `python -m experiments.evaluate
(--run-dir DIR [--checkpoint best|latest|STEP] [--summaries N] | --baseline random|forward|expert [--expert-noise P [--expert-noise-move random|forward]]
| --baseline seq2seq-rgb --run-dir DIR [--checkpoint ...]) [--preset tiny]
[--splits val_seen val_unseen val_unseen_rxr objectnav] [--episodes N] [--seed S] [--out DIR]
[--videos K] [--max-steps T] [--batch-size B] [--decode candidates|greedy] [--stop-bias B]
[--temperature T] [--instruction own|other]`.

Runs N episodes per split batched on the device (step cap and forced stop at the sim
config's max_steps), reports TL, NE, OS, SR, SPL, nDTW, SDTW at success radii 1 m and 3 m,
the share of valid action outputs and the seconds per step, and writes results.json,
results.md, episodes.jsonl, media/ (GIF + top-down map of the first K episodes per split)
and report.html under --out. seq2seq-rgb is the RGB-Seq2Seq baseline of a run directory
written by `python -m experiments.train_seq2seq`. --summaries N (NaVid runs): for episodes
0..N-1 of each route split, the instruction the model writes for the expert's trajectory
beside the reference, with corpus BLEU-4 and the share of the route's landmarks it names.
--instruction other (a NaVid run or seq2seq-rgb) runs the unimodal ablation: each
episode's policy reads the next episode's instruction of its batch (episodes.jsonl keeps
the episode's own as "instruction" and adds "instruction_read").
The logic lives in `experiments/evaluation.py` (summaries: `experiments/summaries.py`).
A missing or unreadable run directory or checkpoint prints the reason and exits 2.
"""
from __future__ import annotations

import argparse
import sys

from experiments import eval_report, evaluation, run_dirs, training


def parse(argv: list[str]) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog='python -m experiments.evaluate', description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument('--run-dir', help='training run directory (checkpoints/, tokenizer, config); with '
                 '--baseline seq2seq-rgb, its train_seq2seq run directory')
  p.add_argument('--baseline', choices=evaluation.BASELINES)
  p.add_argument('--checkpoint', default='best', help="'best' (by SPL), 'latest' or a step number")
  p.add_argument('--preset', default=None, choices=sorted(training.SIM_PRESET),
                 help='sim preset; default: tiny for baselines, by image size for a run')
  p.add_argument('--splits', nargs='+', default=list(evaluation.SPLITS), choices=evaluation.SPLITS)
  p.add_argument('--episodes', type=int, default=8, help='episodes per split')
  p.add_argument('--seed', type=int, default=0, help='episode sampling and policy randomness')
  p.add_argument('--out', default=None, help='output directory; default eval/<policy>')
  p.add_argument('--videos', type=int, default=2, help='episodes per split with a GIF and a map')
  p.add_argument('--max-steps', type=int, default=None, help='step cap; default: the sim preset')
  p.add_argument('--batch-size', type=int, default=64, help='worlds per device batch')
  p.add_argument('--decode', default='candidates', choices=('candidates', 'greedy'))
  p.add_argument('--stop-bias', type=float, default=0.0,
                 help="agent, candidate decoding: added to the stop answer's log-score (negative: stops less)")
  p.add_argument('--temperature', type=float, default=0.0,
                 help='agent: 0 takes the best-scored answer (argmax); > 0 samples candidates (or tokens) '
                      'from the softmax of the scores over the temperature, with --seed')
  p.add_argument('--instruction', default='own', choices=evaluation.INSTRUCTIONS,
                 help="NaVid run or seq2seq-rgb: the instruction each episode's policy reads: its own, or the "
                      "next episode's of the batch ('other'): the unimodal ablation")
  p.add_argument('--random-stop-prob', type=float, default=0.01, help='random baseline: STOP chance per step')
  p.add_argument('--expert-noise', type=float, default=0.0,
                 help='expert baseline: chance per step that a random move replaces its primitive')
  p.add_argument('--expert-noise-move', default='random', choices=evaluation.NOISE_MOVES,
                 help='what replaces it: a uniform random move, or FORWARD (a policy biased to drive on)')
  p.add_argument('--summaries', type=int, default=0,
                 help='NaVid runs: episodes per route split whose expert trajectory the model describes')
  return p.parse_args(argv)


def main(argv: list[str]) -> int:
  a = parse(argv)
  problems = [f'--{n.replace("_", "-")} must be >= 1, got {getattr(a, n)}' for n in ('episodes', 'batch_size')
              if getattr(a, n) < 1]
  if a.run_dir is None and a.baseline is None:
    problems.append('give --run-dir DIR (a NaVid run) or --baseline NAME')
  elif a.baseline in evaluation.TRAINED_BASELINES and a.run_dir is None:
    problems.append(f'--baseline {a.baseline} needs --run-dir DIR, its run directory '
                    f'(python -m experiments.train_seq2seq --run-dir DIR)')
  elif a.baseline is not None and a.baseline not in evaluation.TRAINED_BASELINES and a.run_dir is not None:
    problems.append(f'--baseline {a.baseline} takes no --run-dir (got {a.run_dir!r})')
  if a.summaries < 0 or (a.summaries and a.baseline is not None):
    problems.append(f'--summaries {a.summaries}: expected 0, or N >= 1 with a NaVid --run-dir and no --baseline')
  for flag, value in (('--stop-bias', a.stop_bias), ('--temperature', a.temperature)):  # agent-only knobs
    if value and (a.baseline is not None or a.run_dir is None):
      problems.append(f'{flag} {value}: expected 0 unless a NaVid --run-dir is evaluated (no --baseline)')
  if a.instruction == 'other' and min(a.episodes, a.batch_size) < 2:
    problems.append(f'--instruction other needs batches of at least 2 episodes (the next episode\'s text), '
                    f'got --episodes {a.episodes} --batch-size {a.batch_size}')
  if problems:
    print('error: ' + '; '.join(problems), file=sys.stderr)
    return 2
  try:  # the user's inputs: run directory, checkpoint, preset, step cap
    if a.baseline in evaluation.TRAINED_BASELINES:
      policy, scfg = run_dirs.load_seq2seq(a.run_dir, a.checkpoint, a.preset, a.max_steps)
    elif a.run_dir is not None:
      policy, scfg = run_dirs.load_agent(a.run_dir, a.checkpoint, a.preset, a.max_steps, a.decode,
                                            a.stop_bias, a.temperature)
    else:
      policy = evaluation.baseline_policy(a.baseline, a.random_stop_prob, a.expert_noise, a.expert_noise_move)
      scfg = run_dirs.sim_config_for(None, a.preset, a.max_steps)
    policy = evaluation.with_instruction(policy, a.instruction)
  except (FileNotFoundError, ValueError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  out = a.out or f'eval/{policy.name}'
  print(f'NaVid-JAX evaluation: {policy.name} on {a.splits}, {a.episodes} episodes each, '
        f'step cap {scfg.max_steps} -> {out}', flush=True)
  results = evaluation.run_evaluation(policy, scfg, out, a.splits, a.episodes, a.seed, a.videos,
                                      a.batch_size, log=lambda s: print(s, flush=True), summaries=a.summaries)
  print(eval_report.markdown_table(results))
  return 0


if __name__ == '__main__':
  sys.exit(main(sys.argv[1:]))
