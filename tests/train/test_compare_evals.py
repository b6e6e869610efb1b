"""`python -m experiments.compare_evals`: the paired comparison of two evaluations (counts,
the exact sign test, episodes matched by id, errors that name the file)."""
import json

import pytest

from experiments import compare_evals


def _write(d, recs):
  d.mkdir(parents=True, exist_ok=True)
  with open(d / 'episodes.jsonl', 'w') as f:
    for split, i, ok, ndtw, *err in recs:
      f.write(json.dumps(dict(split=split, index=i, episode_id=f'{split}:{i}', error=bool(err),
                              metrics={'1.0': dict(success=float(ok), ndtw=ndtw)})) + '\n')
  return str(d)


def test_counts_and_sign_test(tmp_path, capsys):
  # 17 discordant pairs, 13 against 4 (the twenty-second session's val_seen ablation): p = 0.049
  a = [('val_seen', i, i < 16, 0.5) for i in range(40)]
  b = [('val_seen', i, 13 <= i < 20, 0.25) for i in range(40)]
  a += [('val_unseen', 0, True, 1.0), ('val_unseen', 1, True, 1.0, 'err'), ('objectnav', 0, True, 1.0)]
  b += [('val_unseen', 0, False, 0.0), ('val_unseen', 1, False, 0.0), ('val_unseen', 9, True, 1.0)]
  da, db = _write(tmp_path / 'a', a), _write(tmp_path / 'b', b)
  rows = compare_evals.compare(compare_evals.read_episodes(da), compare_evals.read_episodes(db))
  seen, unseen = rows[0], rows[1]
  assert [r['split'] for r in rows] == ['val_seen', 'val_unseen']   # objectnav only in A
  assert (seen['episodes'], seen['both'], seen['only_a'], seen['only_b']) == (40, 3, 13, 4)
  assert seen['p_sign'] == pytest.approx(0.049041748046875)
  assert seen['sr_a'] == 0.4 and seen['sr_b'] == 7 / 40 and seen['ndtw_b'] == 0.25
  assert (unseen['episodes'], unseen['only_a'], unseen['p_sign']) == (1, 1, 1.0)  # the failed sample left out
  assert compare_evals.sign_test(0, 0) == 1.0 and compare_evals.sign_test(5, 0) == pytest.approx(0.0625)
  out = tmp_path / 'c.json'
  assert compare_evals.main([da, db, '--out', str(out)]) == 0
  assert '| val_seen | 40 | 40.0 | 17.5 | 3 | 13 | 4 | 0.049 |' in capsys.readouterr().out
  assert json.loads(out.read_text())['rows'][0]['only_a'] == 13


def test_bad_inputs(tmp_path, capsys):
  da = _write(tmp_path / 'a', [('val_seen', 0, True, 1.0)])
  db = _write(tmp_path / 'b', [('val_unseen', 0, True, 1.0)])
  with pytest.raises(ValueError, match='share no episode'):
    compare_evals.compare(compare_evals.read_episodes(da), compare_evals.read_episodes(db))
  with pytest.raises(ValueError, match="radius '3.0' not in the records; they have \\['1.0'\\]"):
    compare_evals.compare(compare_evals.read_episodes(da), compare_evals.read_episodes(da), '3.0')
  assert compare_evals.main([da, str(tmp_path / 'nowhere')]) == 2
  err = capsys.readouterr().err
  assert 'nowhere' in err and 'episodes.jsonl' in err and 'python -m experiments.evaluate' in err
  (tmp_path / 'bad').mkdir()
  (tmp_path / 'bad' / 'episodes.jsonl').write_text('{"split": "val_seen"}\nnot json\n')
  with pytest.raises(ValueError, match='line 1: not an episode record'):
    compare_evals.read_episodes(tmp_path / 'bad')
