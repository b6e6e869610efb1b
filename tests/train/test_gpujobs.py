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


def test_houses_recipe_is_valid():
  text = (JOBS / 'houses.sh').read_text()
  recipe = re.search(r'RECIPE="([^"]*)"', text, re.S).group(1)
  # Fill the shell's defaults in, as the script does.
  defaults = dict(re.findall(r'(\w+)=\$\{\1:-([^}]*)\}', text))
  fill = lambda m: m.group(2) if m.group(2) is not None else defaults[m.group(1)]
  sets = [x for x in (re.sub(r'\$\{?(\w+)(?::-([^}]*))?\}?', fill, s) for s in recipe.split()) if x]
  assert 'train.total_steps=8000' in sets and 'run.train_episodes=8192' in sets, sets
  for pool in ('1024', '8192'):
    job = train.parse(['--preset', 'tiny', '--run-dir', '/tmp/x', '--set', *sets,
                       f'sim.num_train_scenes={pool}', 'run.time_limit_s=440',
                       'model.history_capacity=64'])   # the EXTRA of the thirty-eighth session's run
    assert job.sim.num_train_scenes == int(pool)
    assert job.train.batch_size == 16 and job.model.vision.stem == 'conv'
    assert job.model.history_capacity == 64
