"""float32 against float64 on the paper experiments.

float32 is offered: with compensated (Kahan) summation of alpha and float64 metric sums every
paper metric agrees with float64 within 2 %. Each metric is compared on its own scale:

- relative 1e-3 by default: measured at most 4.2e-5 (overshoot), 3.9e-5 (max error after 3 s),
  1.9e-5 (itae), 4.4e-6 (effort), 1.1e-7 (settling time);
- tv_u, relative 2 %: float32 round-off adds about 1e-7 N of noise to each of the 2e5-2e6 samples
  of mu, and tv_u sums its absolute increments: measured up to 1.03 % (PID on the eq. 37 triangle);
- angles near zero (final error, disturbance peak, overshoot, max error after 3 s) are compared
  against float32's resolution of the angle, one ulp of alpha on [14.3, 28.6) deg = 1.7e-6 deg:
  the AFSMC's disturbance peak (6.7e-7 deg at float64) and final error on a step (4.2e-7 deg)
  lie below it (measured 1.0e-6 and 1.9e-8 deg apart). A factor 10 on either fails;
- times (settling, recovery) are found on the sample grid: at least one control period;
- max_tde_error is round-off in both (1e-15 N at float64): float32's F_hat = mu_prev - M a - C v - G
  carries a few float32 ulps of |mu|: measured up to 1.24 eps32 max|mu| (6.8e-7 N); tolerance
  4 eps32 max|mu| (2.2e-6 N at the step).
"""
import dataclasses
import math

import numpy as np
import pytest

import tabjax as tj
from tabjax.sim._experiments import PAPER_SETTINGS

REL = 1e-3
REL_BY_METRIC = {"tv_u": 0.02}
EPS32 = float(np.finfo(np.float32).eps)
ANGLE_RESOLUTION_DEG = float(np.spacing(np.float32(math.radians(25.0)))) * 180 / math.pi  # 1.7e-6 deg
ANGLES = ("overshoot_deg", "final_error_deg", "max_error_after_3s_deg", "disturbance_peak_deg")
TIMES = ("settling_time_s", "disturbance_recovery_s")


def tolerance(name, reference, period_s):
    """Allowed |float32 - float64| of metric ``name``, given the float64 metrics ``reference``."""
    if name == "max_tde_error":
        return 4 * EPS32 * reference["max_abs_u"]
    tol = REL_BY_METRIC.get(name, REL) * abs(reference[name])
    if name in ANGLES:
        return max(tol, ANGLE_RESOLUTION_DEG)
    if name in TIMES:
        return max(tol, period_s)
    return tol


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["afsmc", "pid", "smpi", "lqr"])
@pytest.mark.parametrize("experiment", list(tj.EXPERIMENTS))
def test_float32_agrees_with_float64(experiment, controller, paper_results):
    reference = paper_results[0][experiment][controller]
    settings = dataclasses.replace(PAPER_SETTINGS[controller], dtype="float32")
    cfg, p = tj.build(experiment, controller, settings)
    result = tj.simulate(cfg, p)
    assert int(result.status) == 0
    assert set(result.metrics) <= set(reference)
    for name, value in result.metrics.items():
        value = float(value)
        tol = tolerance(name, reference, settings.control_period_s)
        assert abs(reference[name] - value) <= tol, (name, reference[name], value, tol)
