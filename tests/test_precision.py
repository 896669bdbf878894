"""float32 against float64 on the paper experiments.

float32 is offered: with compensated (Kahan) summation of alpha and float64 metric sums
every metric agrees with float64 within 2 % (or 1e-3 absolute in its unit). tv_u is the loosest:
float32 round-off adds about 1e-7 N of noise to each of the 2e6 samples of mu."""
import dataclasses

import pytest

import tabjax as tj
from tabjax.sim.experiments import PAPER_SETTINGS

REL, ABS = 0.02, 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["afsmc", "pid", "smpi", "lqr"])
@pytest.mark.parametrize("experiment", list(tj.EXPERIMENTS))
def test_float32_agrees_with_float64(experiment, controller, paper_results):
    reference = paper_results[0][experiment][controller]
    cfg, p = tj.build(experiment, controller, dataclasses.replace(PAPER_SETTINGS[controller], dtype="float32"))
    result = tj.simulate(cfg, p)
    assert int(result.status) == 0
    for name, value in result.metrics.items():
        value = float(value)
        assert abs(reference[name] - value) <= max(REL * abs(reference[name]), ABS), (name, reference[name], value)
