"""Analytic check: on the sliding surface s = e_dot + c e = 0 the error decays as e^{-ct}."""
import math

import numpy as np

import tabjax as tj

RAD_TO_DEG = 180 / math.pi


def test_error_decays_exponentially_on_the_sliding_surface():
    cfg, p = tj.build("tracking_step", "afsmc", record_every=500)
    result = tj.simulate(cfg, p)
    tr = result.trajectory
    t = np.asarray(tr.t)
    e = (np.asarray(tr.alpha_ref) - np.asarray(tr.alpha)) * RAD_TO_DEG
    c = p.gains.c
    e0 = 15.0  # 20 deg target from 5 deg
    window = (t >= 0.02) & (t <= 4.0)  # after the ~1 ms reaching phase, while e is resolvable
    predicted = e0 * np.exp(-c * t[window])
    # stated tolerance: 0.2 % of the predicted error (the reaching phase delays the decay by ~1 ms)
    np.testing.assert_allclose(e[window], predicted, rtol=2e-3)


def test_step_iae_and_settling_time_match_the_exponential():
    cfg, p = tj.build("tracking_step", "afsmc")
    m = {k: float(v) for k, v in tj.simulate(cfg, p).metrics.items()}
    c, e0, tf, band = p.gains.c, 15.0, 20.0, 0.3
    iae_exact = e0 / c * (1 - math.exp(-c * tf))  # int_0^tf 15 e^{-2t} dt = 7.5 deg s
    itae_exact = e0 / c**2  # int_0^inf t 15 e^{-2t} dt = 3.75 deg s^2
    settling_exact = math.log(e0 / band) / c  # 1.956 s
    assert abs(m["iae"] - iae_exact) / iae_exact < 2e-3, m["iae"]
    assert abs(m["itae"] - itae_exact) / itae_exact < 2e-3, m["itae"]
    assert abs(m["settling_time_s"] - settling_exact) < 5e-3, m["settling_time_s"]
    assert m["overshoot_deg"] == 0.0


def test_smpi_also_slides_with_its_own_c():
    # SMPI's surface s = e_dot + 1.5 e is reached quickly by its large integral gain; its IAE is e0/c.
    cfg, p = tj.build("tracking_step", "smpi")
    iae = float(tj.simulate(cfg, p).metrics["iae"])
    assert abs(iae - 15.0 / 1.5) / 10.0 < 0.02, iae
