"""Trajectory summaries (`experiments.summaries`: the paper's instruction reasoning): the
cached greedy decoder equals the packed training forward, landmark matching, the report
sections and the argument checks. The end-to-end run on a checkpoint is in
test_evaluate.py::test_agent_rollout."""
import importlib.util
import json
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import eval_report, evaluate, evaluation, pipeline, summaries
from navid_jax import agent as agent_lib
from navid_jax import bleu, model, sequence
from sim.config import get_sim_config

_spec = importlib.util.spec_from_file_location('helpers', pathlib.Path(__file__).parents[1] / 'helpers.py')
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)


def test_decoder_equals_packed_forward():
  """Each generated token is the argmax of the full (no-cache) packed forward over the
  reasoning sequence holding the tokens generated before it: the sequence training's
  reasoning branch builds, so cached decoding sees what training saw."""
  cfg, params = helpers.tiny()
  tok = helpers.tokenizer()
  f, la = 5, 4 * cfg.max_answer_len   # describe_trajectories' default length: shared with the next test
  frames = np.asarray(jax.random.randint(jax.random.key(3), (2, f, 32, 32, 3), 0, 256), np.uint8)
  lengths = [5, 3]
  texts, toks = summaries.describe_trajectories(params, cfg, tok, frames, lengths)
  tp = sequence.Template.build(tok, cfg)
  prompt = tp.text_prompt(tok, sequence.REASON_PROMPT)
  ins = tok.encode_instruction(sequence.REASON_PROMPT, cfg.max_instruction_len)
  ids, msk = helpers.instruction_arrays(cfg, [ins])
  hist, cur = jax.jit(model.encode_episode, static_argnums=1)(params, cfg, frames, *np.repeat(np.stack([ids, msk]), 2, 1))
  forward = jax.jit(lambda m, h, c: model.forward_sequence(params, cfg, m, h, c)[0])
  length = sequence.packed_length(tp, [(f - 1, len(prompt), la)])   # one padded length: one compile
  generated = 0
  for b, n in enumerate(lengths):
    row = list(toks[b])
    k = row.index(tp.eos_id) + 1 if tp.eos_id in row else la
    assert all(t == tp.pad_id for t in row[k:])
    generated += k
    meta = sequence.pack_trajectory(tp, [(n - 1, prompt, row[:k])], length)
    logits = forward(jax.tree.map(lambda x: jnp.asarray(x)[None], meta), hist[b:b + 1], cur[b:b + 1])
    a0 = tp.hist_pos(n - 1) + tp.branch_len(len(prompt), 0)
    pred = np.argmax(np.asarray(logits[0, a0 - 1:a0 - 1 + k, :tok.vocab_size]), -1)
    np.testing.assert_array_equal(pred, row[:k])
    want = row[:k - 1] if tp.eos_id in row else row
    assert texts[b] == tok.decode(want).strip()
  assert generated >= 4   # not a trivial immediate </s>
  with pytest.raises(ValueError, match='trajectory 1 has length 6; expected 1..5'):
    summaries.describe_trajectories(params, cfg, tok, frames, [5, 6])


def test_trajectory_summaries(monkeypatch):
  """Per-episode entries and corpus figures of the untrained tiny agent on two val_seen
  episodes; the expert's frames are replaced by random ones of 5 steps (the decoder's
  compile is the test above's; the real collector is the training pipeline's)."""
  cfg, params = helpers.tiny()
  tok = helpers.tokenizer()
  scfg = get_sim_config('tiny', max_steps=60)
  frames = np.asarray(jax.random.randint(jax.random.key(3), (2, 5, 32, 32, 3), 0, 256), np.uint8)
  monkeypatch.setattr(pipeline, 'collect_oracle', lambda w, s: dict(frames=frames, lengths=np.array([5, 3]),
                                                                     primitives=np.ones((2, 5), np.int32)))
  policy = evaluation.Policy('navid', 'agent', agent_lib.Agent(cfg, tok, agent_lib.AgentConfig(max_steps=60)), params)
  sm = summaries.trajectory_summaries(policy, 'val_seen', 2, scfg)
  w = pipeline.worlds('val_seen', [0, 1], scfg)
  texts, _ = summaries.describe_trajectories(params, cfg, tok, frames, [5, 3])
  assert [e['reference'] for e in sm['entries']] == w.texts and [e['generated'] for e in sm['entries']] == texts
  assert [e['expert_steps'] for e in sm['entries']] == [5, 3]
  assert sm['landmarks'] == sum(len(e['landmarks']) for e in sm['entries']) >= 2
  assert sm['landmark_share'] == sum(sum(e['named']) for e in sm['entries']) / sm['landmarks']
  assert sm['bleu4'] == bleu.corpus_bleu([[bleu.tokenize(t)] for t in w.texts], [bleu.tokenize(t) for t in texts])
  assert all(0 <= e['bleu4'] <= 1 for e in sm['entries'])
  # With model.prev_action the decoder needs the executed primitives, and says so.
  pcfg, pparams = helpers.tiny(prev_action=True)
  with pytest.raises(ValueError, match='prev_action=True.*primitives_BF'):
    summaries.describe_trajectories(pparams, pcfg, tok, frames, [5, 3])


def test_worlds_any_count_one_compile():
  """pipeline.worlds builds episodes in blocks of 64, the rest in blocks of 8 (two compiled
  shapes for every count): a world is the same whether built alone, in a pair or past a
  block boundary. The step cap is a traced bound on the episode length: another cap, the
  same compiles."""
  scfg = get_sim_config('tiny', max_steps=60)
  many = pipeline.worlds('val_seen', list(range(66)), scfg)
  few = pipeline.worlds('val_seen', [65, 0], scfg)
  assert few.texts == [many.texts[65], many.texts[0]]
  for a, b in zip(jax.tree.leaves((few.scenes, few.episodes)), jax.tree.leaves((many.scenes, many.episodes))):
    assert a.shape[0] == 2 and b.shape[0] == 66
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[[65, 0]])
  assert pipeline._make_batch_fn(scfg, 0)._cache_size() == 2
  short = pipeline.worlds('val_seen', list(range(4)), get_sim_config('tiny', max_steps=40))
  assert pipeline._make_batch_fn(scfg, 0)._cache_size() == 2
  # the bound is applied: a 40-step cap's episodes are shorter than 0.4 * 40 * 0.25 m
  geo = np.asarray(short.episodes.geodesic)
  assert (geo <= 4.0).all() and (np.asarray(many.episodes.geodesic) > 4.0).any()


def test_landmarks_of_the_route():
  """Every landmark of the reference route is named, with its colour, by the reference
  instruction itself; matching is by whole words."""
  scfg = get_sim_config('tiny', max_steps=60)
  w = pipeline.worlds('val_seen', [0, 1], scfg)
  s_np, e_np = jax.device_get((w.scenes, w.episodes))
  for b in range(2):
    lms = summaries.route_landmarks(type(s_np)(*(x[b] for x in s_np)), type(e_np)(*(x[b] for x in e_np)))
    assert lms and len(set(lms)) == len(lms)
    cat, col = summaries.landmarks_named(w.texts[b], lms)
    assert all(cat) and all(col), (w.texts[b], lms)
  lms = [('red', 'chair'), ('blue', 'tv')]
  assert summaries.landmarks_named('Walk to the chair, then the BLUE TV.', lms) == ([True, True], [False, True])
  assert summaries.landmarks_named('pass the armchair and the tvs', lms) == ([False, False], [False, False])


def _results():
  entry = dict(episode_id='val_seen:0', reference='Walk past the red chair. Stop next to the <blue> sofa.',
               generated='walk past the chair', expert_steps=20, bleu4=0.0,
               landmarks=['red chair', 'blue sofa'], named=[True, False], named_with_colour=[False, False])
  split = dict(radius={'1.0': dict(episodes=1, tl=1.0, ne=2.0, oracle_success=0.0, success=0.0, spl=0.0,
                                   ndtw=0.1, sdtw=0.0)},
               valid_action_share=1.0, sec_per_episode_step=1e-3)
  return dict(policy='navid@0', kind='agent', source={}, seed=0, episodes=1, max_steps=60, splits={'val_seen': split},
              summaries={'val_seen': dict(episodes=1, bleu4=0.1234, landmarks=2, landmark_share=0.5,
                                          landmark_share_with_colour=0.0, entries=[entry])})


def test_report_sections(tmp_path):
  res = _results()
  md = eval_report.markdown_table(res)
  assert '| val_seen | 1 | 12.34 | 2 | 50.0 | 0.0 |' in md
  assert 'generated: walk past the chair' in md
  eval_report.write_results(str(tmp_path), res, [], {})
  html = open(tmp_path / 'report.html').read()
  assert 'Trajectory summaries' in html and '&lt;blue&gt; sofa' in html and 'BLEU-4 12.34' in html
  assert json.load(open(tmp_path / 'results.json'))['summaries']['val_seen']['landmark_share'] == 0.5
  assert sorted(os.listdir(tmp_path)) == ['episodes.jsonl', 'report.html', 'results.json', 'results.md']
  res['summaries'] = {}
  assert 'Trajectory summaries' not in eval_report.markdown_table(res)


def test_summaries_need_a_navid_agent(tmp_path, capsys):
  scfg = get_sim_config('tiny', max_steps=60)
  with pytest.raises(ValueError, match="summaries=2: expected 0, or >= 1 with a NaVid agent \\(not 'forward'\\)"):
    evaluation.run_evaluation(evaluation.baseline_policy('forward'), scfg, str(tmp_path), summaries=2)
  with pytest.raises(ValueError, match='need a NaVid agent'):
    summaries.trajectory_summaries(evaluation.baseline_policy('expert'), 'val_seen', 1, scfg)
  assert evaluate.main(['--baseline', 'expert', '--summaries', '2']) == 2
  assert '--summaries 2' in capsys.readouterr().err
