"""DAgger's expert schedule and its config checks (no simulator, no model)."""
import math

import pytest

from experiments import dagger_loop


def test_default_schedule_is_vlnce():
  """beta_r = 0.75^r: VLN-CE's p^i with IL.DAGGER.p = 0.75 (its iteration 0 is our oracle
  collection), for every preset."""
  for name, dc in dagger_loop.DAGGER_PRESETS.items():
    betas = [dagger_loop.beta_of(dc, r) for r in range(1, 6)]
    assert all(math.isclose(b, 0.75 ** r) for r, b in zip(range(1, 6), betas)), (name, betas)
  halving = dagger_loop.DaggerConfig(beta_decay=0.5)
  assert [dagger_loop.beta_of(halving, r) for r in (1, 2, 3)] == [0.75, 0.375, 0.1875]


@pytest.mark.parametrize('field,value', [('beta', 1.5), ('beta', float('nan')), ('beta_decay', -0.1),
                                         ('beta_decay', float('nan')), ('rounds', 0), ('steps_per_round', -1)])
def test_bad_values_are_named(field, value):
  with pytest.raises(ValueError, match=field):
    dagger_loop.DaggerConfig(**{field: value})
