"""Every paper metric is converged at the paper settings: halving the control period and the
plant step changes it by less than the stated tolerance.

Tolerance: 1 % relative, or an absolute floor of 1e-3 in the metric's unit (deg, s, N) for
metrics near zero. Exception, stated: max_abs_u and tv_u of the continuous-time comparators on
triangle references, 2.5 %. At each corner the derivative term kicks mu by Kd * 6 deg/s (21 N for
the PID) for M / Kd ~ 2e-6 s, far below any affordable step, and how much of that impulse the
L-stable integrator shows in the sampled mu depends on the step."""
import dataclasses

import pytest

import tabjax as tj
from tabjax.sim.experiments import PAPER_SETTINGS

REL, ABS = 0.01, 1e-3
CORNER_REL = 0.025


def _half(settings):
    return dataclasses.replace(settings, control_period_s=settings.control_period_s / 2,
                               plant_step_s=settings.plant_step_s / 2)


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["afsmc", "pid", "smpi", "lqr"])
@pytest.mark.parametrize("experiment", list(tj.EXPERIMENTS))
def test_halving_the_step_changes_no_metric(experiment, controller, paper_results):
    base = paper_results[0][experiment][controller]
    cfg, p = tj.build(experiment, controller, _half(PAPER_SETTINGS[controller]))
    result = tj.simulate(cfg, p)
    assert int(result.status) == 0
    half = {k: float(v) for k, v in result.metrics.items()}
    corner = tj.EXPERIMENTS[experiment].reference == "triangle" and cfg.loop == "continuous"
    for name, value in half.items():
        rel = CORNER_REL if corner and name in ("max_abs_u", "tv_u") else REL
        assert abs(base[name] - value) <= max(rel * abs(value), ABS), (name, base[name], value)
