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
  # One recipe for both (recipe.sh): the committed h8k checkpoint's run resumes under it.
  for script in ('houses.sh', 'dagger_houses.sh'):
    assert 'source experiments/gpujobs/recipe.sh' in (JOBS / script).read_text(), script
  text = (JOBS / 'dagger_houses.sh').read_text()
  assert '--set $RECIPE sim.num_train_scenes=$POOL ' in text
  pool = dict(re.findall(r'(\w+)=\$\{\1:-([^}]*)\}', text))['POOL']
  sets = _recipe('recipe.sh') + [f'sim.num_train_scenes={pool}']
  assert 'sim.num_train_scenes=65536' in sets and 'run.train_episodes=8192' in sets, sets
  job = train.parse(['--preset', 'tiny', '--run-dir', '/tmp/x', '--set', *sets, 'run.time_limit_s=440'])
  assert job.sim.num_train_scenes == 65536 and job.train.total_steps == 8000


def test_houses_recipe_is_valid():
  sets = _recipe('recipe.sh')
  assert 'train.total_steps=8000' in sets and 'run.train_episodes=8192' in sets, sets
  for pool in ('1024', '8192'):
    job = train.parse(['--preset', 'tiny', '--run-dir', '/tmp/x', '--set', *sets,
                       f'sim.num_train_scenes={pool}', 'run.time_limit_s=440',
                       'model.history_capacity=64'])   # the EXTRA of the thirty-eighth session's run
    assert job.sim.num_train_scenes == int(pool)
    assert job.train.batch_size == 16 and job.model.vision.stem == 'conv'
    assert job.model.history_capacity == 64
