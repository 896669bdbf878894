"""Every paper metric is converged at the paper settings: halving the control period and the
plant step changes it by less than the stated tolerance, relative to the metric's own value.

Tolerance: 1 % relative (measured at most 3.2e-3, the PID's effort on the triangle; iae, ise,
itae, overshoot, settling time, max error after 3 s and disturbance peak move by <= 2.5e-4 of
themselves). Stated exceptions:

- max_abs_u and tv_u of the continuous-time comparators on triangle references, 2.5 % (measured
  1.5 % and 1.9 %, the LQR). At each corner the derivative term kicks mu by Kd * 6 deg/s (21 N
  for the PID) for M / Kd ~ 2e-6 s, far below any affordable step, and how much of that impulse
  the L-stable integrator shows in the sampled mu depends on the step;
- final_error_deg, 3 %: the AFSMC's on the triangle references is 1.9e-5 deg (the decay of the
  corner at 15 s, sampled every 1e-5 s) and moves by 1.7 % when T halves; the others by <= 0.4 %;
- times found on the sample grid (settling, recovery) are resolved to one control period;
- max_tde_error (the AFSMC's ideal time-delay estimate) is round-off, 1.0e-15 to 1.3e-15 N, and
  moves by 9 % of itself: instead both runs must be round-off on the scale of the 1 N friction
  amplitude, below 1e-12 N (any real estimation error, e.g. a friction sample one period old,
  T |dF/dt| = 1e-5 N, fails).
"""
import dataclasses

import pytest

import tabjax as tj
from tabjax.sim._experiments import PAPER_SETTINGS

REL = 0.01
CORNER_REL = 0.025
REL_BY_METRIC = {"final_error_deg": 0.03}
# chattering_power is the power of the sample-to-sample increment: it measures the input at the
# sample rate by definition (about T^2 mean(mu_dot^2) for a smooth input), so halving the step
# changes it; its definition is checked in test_oracles.py
RATE_DEPENDENT = ("chattering_power",)

TIMES = ("settling_time_s", "disturbance_recovery_s")
TDE_ROUNDOFF_N = 1e-12


def _half(settings):
    return dataclasses.replace(settings, control_period_s=settings.control_period_s / 2,
                               plant_step_s=settings.plant_step_s / 2)


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["afsmc", "pid", "smpi", "lqr"])
@pytest.mark.parametrize("experiment", list(tj.EXPERIMENTS))
def test_halving_the_step_changes_no_metric(experiment, controller, paper_results):
    base = paper_results[0][experiment][controller]
    settings = PAPER_SETTINGS[controller]
    cfg, p = tj.build(experiment, controller, _half(settings))
    result = tj.simulate(cfg, p)
    assert int(result.status) == 0
    half = {k: float(v) for k, v in result.metrics.items()}
    assert set(half) <= set(base)
    corner = tj.EXPERIMENTS[experiment].reference == "triangle" and cfg.loop == "continuous"
    for name, value in half.items():
        if name in RATE_DEPENDENT:
            continue
        if name == "max_tde_error":
            assert base[name] < TDE_ROUNDOFF_N and value < TDE_ROUNDOFF_N, (name, base[name], value)
            continue
        rel = CORNER_REL if corner and name in ("max_abs_u", "tv_u") else REL_BY_METRIC.get(name, REL)
        tol = rel * abs(value)
        if name in TIMES:
            tol = max(tol, settings.control_period_s)
        assert abs(base[name] - value) <= tol, (name, base[name], value, tol)
