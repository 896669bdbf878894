"""Stability margins: the search, the classical time-delay-estimation condition, linear margins
against closed-form Routh-Hurwitz bounds and crossover equations, and the CI check."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

import tabjax as tj
from tabjax.model import linear
from tabjax.studies import margins
from tabjax.model.controllers.lqr import LQRGains, riccati_gain
from tabjax.model.controllers.pid import PIDGains
from tabjax.model.controllers.smpi import SMPIGains
from tabjax.model.plant import PlantParams, elastic_stiffness, inertia

from sweep_helpers import ROOT


def test_search_brackets_a_known_boundary():
    calls = []

    def evaluate(values):
        calls.append(len(values))
        return np.asarray(values) < 3.7

    r = margins.search(evaluate, 1.0, 100.0, points=12, rounds=3)
    assert r["margin"] < 3.7 <= r["first_fail"]
    assert r["first_fail"] / r["margin"] < 100 ** (1 / 12 ** 3) * 1.0001  # the bracket shrank points^rounds-fold
    assert calls == [1, 12, 12, 12]
    beyond = margins.search(lambda v: np.ones(len(v), bool), 1.0, 50.0, points=4, rounds=3)
    assert beyond["margin"] == 50.0 and beyond["beyond_limit"]
    nominal_fail = margins.search(lambda v: np.zeros(len(v), bool), 1.0, 50.0, points=4, rounds=3)
    assert nominal_fail["fails_at_nominal"] and nominal_fail["margin"] is None
    integer = margins.search(lambda v: np.asarray(v) <= 13, 0, 64, points=8, rounds=3, integer=True)
    assert integer["margin"] == 13 and integer["first_fail"] == 14
    # not monotone: the margin is the first failure along the search, not a later recovery
    bumpy = margins.search(lambda v: (np.asarray(v) < 2) | (np.asarray(v) > 10), 1.0, 100.0, points=12, rounds=2)
    assert bumpy["margin"] < 2


@pytest.mark.slow
def test_lower_mass_ratio_margin_is_the_time_delay_estimation_condition():
    # The estimate's error obeys a_k = (1 - M_nom / M) a_{k-1} (tabjax/controllers/afsmc.py): stable
    # iff m / m_nom > 1/2. With a stability-only specification the empirical margin must sit there;
    # the other loops (a s, the sampled plant) move it by less than the stated 2 %.
    plan = margins.resolve(overrides=[
        ("controllers", ["afsmc"]), ("margins", ["mass_ratio_lower"]), ("experiments", ["tracking_step"]),
        ("spec.afsmc", {"settling_time_s": 1e9, "overshoot_deg": 1e9, "final_error_deg": 1e9}), ("search.rounds", 3)])
    r = margins.empirical(plan, progress=False)["afsmc"]["mass_ratio_lower"]
    assert r["first_fail"] < r["margin"]
    assert abs(r["margin"] - 0.5) / 0.5 < 0.02 and abs(r["first_fail"] - 0.5) / 0.5 < 0.02, r


def _pm_from_crossover_equation(num, den):
    """Phase margin and crossover from the positive real roots of |N(jw)|^2 - |D(jw)|^2, a
    polynomial in w (w scaled by w0 = 1e4 rad/s to keep its coefficients representable)."""
    w0 = 1e4

    def squared_magnitude(p):
        n = len(p) - 1
        re, im = np.zeros(n + 1), np.zeros(n + 1)  # ascending powers of w / w0
        for i, c in enumerate(p):
            k = n - i
            z = (1j) ** k
            re[k] += c * z.real * w0**k
            im[k] += c * z.imag * w0**k
        re, im = re[::-1], im[::-1]
        return np.polyadd(np.polymul(re, re), np.polymul(im, im))

    poly = np.polysub(squared_magnitude(num), squared_magnitude(den))
    roots = [w0 * r.real for r in np.roots(poly) if abs(r.imag) < 1e-6 * max(1.0, abs(r)) and r.real > 0]
    pms = []
    for w in roots:
        L = np.polyval(num, 1j * w) / np.polyval(den, 1j * w)
        if abs(abs(L) - 1) < 1e-6:
            pms.append(((math.degrees(np.angle(L)) + 360) % 360 - 180, w))
    return min(pms)


@pytest.mark.parametrize("angle", [5.0, 12.5, 20.0])
def test_linear_margins_against_closed_form_bounds(angle):
    model = PlantParams()
    m_star, k_g = float(inertia(model, math.radians(angle))), float(elastic_stiffness(model))
    pid, smpi = PIDGains(), SMPIGains()
    # Routh-Hurwitz on the cubic characteristic polynomials (written out by hand):
    # PID:  M s^3 + k Kd s^2 + (k_G + k Kp) s + k Ki       stable iff k > (M Ki / Kd - k_G) / Kp
    # SMPI: M s^3 + k Ksp s^2 + (k_G + k (Ksp c + Ksi)) s + k Ksi c
    #                                                      stable iff k > (M Ksi c / Ksp - k_G) / (Ksp c + Ksi)
    lower = {
        "pid": (m_star * pid.ki / pid.kd - k_g) / pid.kp,
        "smpi": (m_star * smpi.ksi * smpi.c / smpi.ksp - k_g) / (smpi.ksp * smpi.c + smpi.ksi),
    }
    for name, gains in (("pid", pid), ("smpi", smpi), ("lqr", LQRGains(linearization_angle_rad=math.radians(20)))):
        num, den = linear.loop_polynomials(name, gains, model, math.radians(angle))
        m = linear.margins(num, den)
        assert m["nominal_stable"]
        assert m["gain_margin_upper"] == math.inf
        if name in lower:
            assert m["gain_margin_lower"] == pytest.approx(lower[name], rel=1e-6)
        else:  # LQR: M s^2 + k K2 s + (k_G + k K1): stable for every k > 0
            assert m["gain_margin_lower"] == 0.0
        pm, w = _pm_from_crossover_equation(num, den)
        assert m["phase_margin_deg"] == pytest.approx(pm, abs=1e-6)
        assert m["gain_crossover_rad_s"] == pytest.approx(w, rel=1e-8)
        assert m["delay_margin_s"] == pytest.approx(math.radians(pm) / w, rel=1e-6)
        assert 0 < m["disk_margin_alpha"] <= 2.0 + 1e-9


def test_lqr_loop_uses_the_riccati_gain():
    model = PlantParams()
    fb = riccati_gain(LQRGains(), model)
    num, den = linear.loop_polynomials("lqr", LQRGains(), model, math.radians(20))
    np.testing.assert_allclose(num, [float(fb.k_e_dot), float(fb.k_e)])


def _check(*sets, timeout=600):
    args = [sys.executable, "-m", "tabjax.margins", "--check"]
    for s in sets:
        args += ["--set", s]
    return subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_check_passes_on_the_shipped_controller_and_fails_on_a_weakened_one():
    only = ['controllers=["afsmc"]', 'margins=["control_period_s", "gain_scale_upper"]']
    shipped = _check(*only)
    assert shipped.returncode == 0, shipped.stderr
    assert "margin check passed" in shipped.stdout
    # a thinner boundary layer: the in-layer gain a + b / Delta grows from 25 to 105, so the sampled
    # sliding loop tolerates a 4x shorter period
    weakened = _check(*only, "base.set.afsmc.gains.boundary_layer=0.02")
    assert weakened.returncode == 1
    assert "margin check failed: afsmc control_period_s" in weakened.stderr and "below the floor" in weakened.stderr


def test_quick_run_writes_the_outputs(tmp_path):
    out = tmp_path / "m"
    proc = subprocess.run([sys.executable, "-m", "tabjax.margins", "--quick", "--out", str(out),
                           "--set", 'controllers=["afsmc", "lqr"]', "--set", 'margins=["gain_scale_upper", "friction_scale"]'],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((out / "margins.json").read_text())
    r = data["empirical"]["afsmc"]["gain_scale_upper"]
    assert r["margin"] < 2.0 < r["first_fail"] * 1.5 and r["tested"]  # the estimate's limit k < 2
    assert "lyapunov" in data["nominal"]["afsmc"] and "pid" not in data["linear"]
    assert set(data["linear"]["lqr"]) == {"5", "12.5", "20"}
    report = (out / "report.md").read_text()
    assert "Lyapunov diagnostics" in report and "Linear margins" in report
    assert (out / "margin_gain_scale_upper.png").stat().st_size > 5000


def test_lyapunov_diagnostics_are_consistent():
    cfg, p = tj.build("tracking_step", "afsmc", tj.Settings(2e-5, 2e-5), final_time_s=3.0)
    import dataclasses
    cfg = dataclasses.replace(cfg, lyapunov=True)
    d = {k: float(v) for k, v in tj.rollout(cfg, p).diagnostics.items()}
    assert d["sufficient_condition_slack_N"] == pytest.approx(2.0 - d["max_fuzzy_residual_N"] - d["max_tde_error_after_N"])
    assert 0 <= d["reaching_violation_fraction"] <= 1 and 0 < d["outside_layer_fraction"] < 0.01
    # a lighter true plant than the model: the time-delay estimate now errs, the slack shrinks
    lighter = {k: float(v) for k, v in tj.rollout(cfg, tj.set_leaf(p, "plant.m", 0.008)).diagnostics.items()}
    assert lighter["max_tde_error_after_N"] > 1e3 * max(d["max_tde_error_after_N"], 1e-12)
    assert lighter["sufficient_condition_slack_N"] < d["sufficient_condition_slack_N"]
