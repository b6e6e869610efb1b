"""The committed GPU job scripts parse, and every setting they pass to training exists."""
import pathlib
import re
import shutil
import subprocess

import pytest

from experiments import train

JOBS = pathlib.Path(__file__).resolve().parents[2] / 'experiments' / 'gpujobs'


@pytest.mark.skipif(shutil.which('bash') is None, reason='needs bash')
@pytest.mark.parametrize('script', sorted(p.name for p in JOBS.glob('*.sh')))
def test_script_parses(script):
  r = subprocess.run(['bash', '-n', str(JOBS / script)], capture_output=True, text=True)
  assert r.returncode == 0, r.stderr


def _recipe(script: str) -> list[str]:
  """The --set fields of a job script's RECIPE, with the shell's defaults filled in as it does."""
  text = (JOBS / script).read_text()
  recipe = re.search(r'RECIPE="([^"]*)"', text, re.S).group(1)
  defaults = dict(re.findall(r'(\w+)=\$\{\1:-([^}]*)\}', text))
  fill = lambda m: m.group(2) if m.group(2) is not None else defaults[m.group(1)]
  return [x for x in (re.sub(r'\$\{?(\w+)(?::-([^}]*))?\}?', fill, s) for s in recipe.split()) if x]


def test_dagger_houses_recipe_is_houses_with_a_larger_pool():
  sets = _recipe('dagger_houses.sh')
  assert 'sim.num_train_scenes=65536' in sets and 'run.train_episodes=8192' in sets, sets
  # The h8k recipe exactly, but for the pool: the committed checkpoint's run resumes under it.
  assert sorted(x for x in sets if not x.startswith('sim.')) == sorted(
      x for x in _recipe('houses.sh') if not x.startswith('sim.'))
  job = train.parse(['--preset', 'tiny', '--run-dir', '/tmp/x', '--set', *sets, 'run.time_limit_s=440'])
  assert job.sim.num_train_scenes == 65536 and job.train.total_steps == 8000


def test_houses_recipe_is_valid():
  sets = _recipe('houses.sh')
  assert 'train.total_steps=8000' in sets and 'run.train_episodes=8192' in sets, sets
  for pool in ('1024', '8192'):
    job = train.parse(['--preset', 'tiny', '--run-dir', '/tmp/x', '--set', *sets,
                       f'sim.num_train_scenes={pool}', 'run.time_limit_s=440',
                       'model.history_capacity=64'])   # the EXTRA of the thirty-eighth session's run
    assert job.sim.num_train_scenes == int(pool)
    assert job.train.batch_size == 16 and job.model.vision.stem == 'conv'
    assert job.model.history_capacity == 64
