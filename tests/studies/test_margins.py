"""Stability margins: the search, the classical time-delay-estimation condition, linear margins
against closed-form Routh-Hurwitz bounds and crossover equations, and the CI check."""
import json
import math

import numpy as np
import pytest

import tabjax as tj
from tabjax.model import _linear as linear
from tabjax.studies import margins, _margins_check as margins_check
from tabjax.model.controllers.lqr import LQRGains, riccati_gain
from tabjax.model.controllers.pid import PIDGains
from tabjax.model.controllers.smpi import SMPIGains
from tabjax.model.plant import PlantParams, elastic_stiffness, inertia

from cli_helpers import run_command


def test_search_brackets_a_known_boundary():
    calls = []

    def evaluate(values):
        calls.append(len(values))
        return np.asarray(values) < 3.7

    r = margins.search(evaluate, 1.0, 100.0, points=12, rounds=3)
    # monotone: exactly the plain grid refinement's bracket (these values are the search's before
    # the probe existed); the probe only adds failures, on the lattice 1.02^j up to 2x the failure
    assert (r.margin, r.first_fail) == (3.6908774864213836, 3.7007269007743058)
    assert r.margin < 3.7 <= r.first_fail == r.earliest_fail
    assert r.first_fail / r.margin < 100 ** (1 / 12 ** 3) * 1.0001  # the bracket shrank points^rounds-fold
    assert calls == [1, 12, 12, 12, 35] and r.probed_to == pytest.approx(2 * r.first_fail)
    assert not r.non_monotone and not any(p["passes"] for p in r.points if p["phase"] == "probe")
    assert [p["value"] for p in r.points] == sorted(v for v, _ in r.tested)
    beyond = margins.search(lambda v: np.ones(len(v), bool), 1.0, 50.0, points=4, rounds=3)
    assert beyond.margin == 50.0 and beyond.beyond_limit and not beyond.non_monotone
    nominal_fail = margins.search(lambda v: np.zeros(len(v), bool), 1.0, 50.0, points=4, rounds=3)
    assert nominal_fail.fails_at_nominal and nominal_fail.margin is None
    integer = margins.search(lambda v: np.asarray(v) <= 13, 0, 64, points=8, rounds=3, integer=True)
    assert integer.margin == 13 and integer.first_fail == 14 and not integer.non_monotone
    assert set(range(15, 29)) <= {v for v, _ in integer.tested} and integer.probed_to == 28  # every sample to 2 x 14
    # not monotone: a recovery beyond the first failure counts, up to the limit
    bumpy = margins.search(lambda v: (np.asarray(v) < 2) | (np.asarray(v) > 10), 1.0, 100.0, points=12, rounds=2)
    assert bumpy.margin == 100.0 and bumpy.beyond_limit and bumpy.non_monotone and 2 <= bumpy.earliest_fail <= 10
    gap = margins.search(lambda v: (np.asarray(v) <= 13) | np.isin(v, [17, 18]), 0, 64, points=8, rounds=3, integer=True)
    assert (gap.margin, gap.first_fail, gap.earliest_fail, gap.non_monotone) == (18, 19, 14, True)


# The AFSMC's lower mass ratio at T = 2e-5 s (results/margins): the step's final error crosses
# its bound twice near the margin, so pass/fail along the ratio is pass, fail on [0.625, 0.655),
# pass on [0.593, 0.625), fail below. With the first failure as the margin a grid with a point in
# the gap reports about 0.68, one that steps over it lands in the island below.
def _island(values):
    m = 1.0 / np.asarray(values)  # the search runs on the reciprocal of a lower margin
    ok = (m >= 0.655) | ((m >= 0.593) & (m < 0.625))
    return ok, [{"experiment": "tracking_step", "metric": "final_error_deg", "value": 0.04 if k else 0.06,
                 "bound": 0.05} for k in ok]


GRIDS = [(12, 2), (10, 2), (12, 3), (10, 3), (8, 2), (16, 2)]


def _lower(res):
    return {"afsmc": {"mass_ratio_lower": {**margins.along_axis(res, lambda x: 1.0 / x)._asdict(), "direction": -1}}}


def test_non_monotone_margin_is_stable_across_grids():
    runs = {g: margins.search(_island, 1.0, 1000.0, *g) for g in GRIDS}
    for (points, rounds), r in runs.items():
        m = 1.0 / r.margin
        assert 0.593 <= m < 0.625 and 1.0 / r.first_fail < 0.593, (points, rounds, m)  # the island's
        ok, _ = _island([p["value"] for p in r.points])
        assert [p["passes"] for p in r.points] == list(ok)  # every tested point, in order along the axis
        assert all(not p["passes"] for p in r.points if p["value"] > r.margin)  # all fail beyond it
        assert r.probed_to >= min(1000.0, 2 * r.first_fail) * (1 - 1e-12)  # 2x beyond the bracket
        # flagged where the search tested the failing gap (a grid that skipped it saw no failure there)
        assert r.non_monotone == any(0.625 <= 1.0 / p["value"] < 0.655 for p in r.points)
    assert runs[(12, 2)].non_monotone and runs[(12, 3)].non_monotone
    assert 1.0 / runs[(12, 2)].earliest_fail == pytest.approx(0.6494, abs=1e-4)  # the first failure stays listed
    decided = {p["decided_by"]["value"] for p in runs[(12, 2)].points if p["phase"] != "nominal"}
    assert decided == {0.04, 0.06}  # what decided each point comes from the evaluation
    # --check does not flip from one grid to the next; without the probe it does (the bracket alone
    # lands on either side of the gap, or in the island)
    for base in runs:
        baseline = margins.baseline_from({"empirical": _lower(runs[base])}, 0.1)
        if runs[base].non_monotone:  # a lower margin: the last pass above the first failure
            stable = baseline["points"]["afsmc"]["mass_ratio_lower"]["stable_to"]
            assert stable >= 0.655 and stable > 1.0 / runs[base].earliest_fail and _island([1.0 / stable])[0][0]
        for g in runs:
            assert margins.check({"empirical": _lower(runs[g])}, baseline) == [], (base, g)
    plain = {g: margins.search(_island, 1.0, 1000.0, *g, probe_span=1.0) for g in GRIDS}  # no probe
    assert any(margins.check({"empirical": _lower(plain[g])}, margins.baseline_from({"empirical": _lower(plain[b])}, 0.1))
               for b in plain for g in plain)
    # the report lists the flagged axis' points from the last pass before the first failure on
    lines = margins.non_monotone_markdown({"empirical": _lower(runs[(12, 2)])})
    text = "\n".join(lines)
    assert "`afsmc` smallest true/nominal mass ratio" in text and "First failure at 0.6494" in text
    assert "| 0.68129 | pass | final_error_deg 0.04 <= 0.05 (tracking_step) | bracket |" in text
    assert "| 0.64938 | FAIL | final_error_deg 0.06 > 0.05 (tracking_step) | bracket |" in text
    assert margins.non_monotone_markdown({"empirical": _lower(runs[(12, 2)]._replace(non_monotone=False))}) == []


def _period(values):
    # like the AFSMC's control period (results/margins, in units of T = 2e-5 s): a narrow failing
    # gap at 3.4-3.6 that some grids find, passes to 5.3, fails to 8.3, a passing island to 8.8
    x = np.asarray(values)
    return (x < 3.4) | ((x >= 3.6) & (x < 5.3)) | ((x >= 8.3) & (x < 8.8))


def test_non_monotone_upper_margin_is_stable_when_grids_find_different_first_failures():
    runs = {g: margins.search(_period, 1.0, 500.0, *g) for g in GRIDS}
    assert len({round(r.earliest_fail, 1) for r in runs.values()}) > 2  # the grids disagree on it
    upper = lambda r: {"empirical": {"afsmc": {"control_period_s": r._asdict()}}}
    for g, r in runs.items():
        assert 8.3 <= r.margin < 8.8 <= r.first_fail and r.non_monotone, g
        # the baseline keeps the last pass before the first failure: --check reruns it too
        stable = margins.baseline_from(upper(r), 0.1)["points"]["afsmc"]["control_period_s"]["stable_to"]
        assert stable < r.earliest_fail and _period([stable])[0] and not _period([r.earliest_fail])[0], g
        assert all(not p["passes"] for p in r.points if p["value"] > r.margin)
        for b in runs:
            assert margins.check(upper(r), margins.baseline_from(upper(runs[b]), 0.1)) == [], (b, g)
    plain = {g: margins.search(_period, 1.0, 500.0, *g, probe_span=1.0) for g in GRIDS}
    assert any(margins.check(upper(plain[g]), margins.baseline_from(upper(plain[b]), 0.1)) for b in plain for g in plain)


def test_probe_settings():
    from tabjax.definitions import _reading as reading
    from tabjax.errors import DefinitionError

    plan = margins.resolve()
    assert (plan.probe_span, plan.probe_step) == (2.0, 0.02)
    assert margins.resolve(quick=True).probe_step == 0.1
    for bad, match in (("search.probe_span=0.5", "probe_span must be >= 1"), ("search.probe_step=0", "probe_step in"),
                       ("search.probe_step=1e-6", "candidates per probe"), ("quick.probe_step=3", "quick.probe_step")):
        with pytest.raises(DefinitionError, match=match):
            margins.resolve(overrides=reading.parse_set([bad]))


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


def _check(*sets):
    args = ["--check"]
    for s in sets:
        args += ["--set", s]
    return run_command("margins", *args)


def test_check_reruns_the_committed_points_of_a_comparator():
    # the committed baseline's points (its margin and first failure) of LQR's friction and gain
    # margins: one program, one batch of 2 x 2 x 2 rollouts
    proc = _check('controllers=["lqr"]', 'margins=["friction_scale", "gain_scale_lower"]')
    assert proc.returncode == 0, proc.stderr
    assert "margin check passed: 2 margins at their committed points" in proc.stdout and "in 1 batches" in proc.stdout


@pytest.mark.slow
def test_check_passes_on_the_shipped_controller_and_fails_on_a_weakened_one():
    only = ['controllers=["afsmc"]', 'margins=["control_period_s", "gain_scale_upper"]']
    shipped = _check(*only)
    assert shipped.returncode == 0, shipped.stderr
    assert "margin check passed" in shipped.stdout and "grew" not in shipped.stdout
    # a thinner boundary layer: the in-layer gain a + b / Delta grows from 25 to 105; the sine's
    # final error then exceeds its bound at the committed gain margin 1.68 and at every point down
    # to the floor 0.9 x 1.68, so the check fails naming the law, the margin, the point and the metric
    thin = "base.set.afsmc.gains.boundary_layer=0.02"
    weakened = _check(only[0], 'margins=["gain_scale_upper"]', thin)
    assert weakened.returncode == 1
    line = weakened.stderr.strip().splitlines()[0]
    assert line.startswith("margin check failed: afsmc gain_scale_upper: fails at the committed margin 1.681 ratio, "
                           "decided by final_error_deg "), weakened.stderr
    assert "floor 1.513 ratio" in line and "shrank by more than 10%" in line
    # on the period axis, not monotone, the same law fails at the committed margin but passes
    # within the tolerance below it (a note); it fails at the last pass before the committed first
    # failure (1.03e-4 s) and down to its floor, and the check fails (the search of --check --full
    # reports 3.5e-5 s, below the floor)
    period = _check(only[0], 'margins=["control_period_s"]', thin)
    assert period.returncode == 1 and "within the 10% tolerance" in period.stdout, period.stdout + period.stderr
    line = period.stderr.strip().splitlines()[-1]
    assert line.startswith("margin check failed: afsmc control_period_s: fails at the last pass before the first "
                           "failure (not monotone) 0.0001031 s, decided by final_error_deg "), line


def _tiny_plan():
    """SMPI's lag margin on a 0.5 s step, valid rollouts only; a grid of 2 points in one round."""
    return margins.resolve(overrides=[
        ("controllers", ["smpi"]), ("experiments", ["tracking_step"]), ("margins", list(LAG)),
        ("base.final_time_s", 0.5), ("search.points", 2), ("search.rounds", 1), ("search.probe_span", 1.0),
        ("limits.actuator_time_constant_s", 3e-3)])


def test_check_points_pass_fail_and_grow_against_the_search():
    plan = _tiny_plan()
    r = margins.empirical(plan, progress=False)["smpi"][LAG[0]]
    assert r["margin"] is not None and r["first_fail"] is not None, r
    baseline = margins.baseline_from({"empirical": {"smpi": {LAG[0]: r}}}, 0.1)
    assert baseline["points"]["smpi"][LAG[0]] == {"margin": r["margin"], "first_fail": r["first_fail"]}
    found = margins_check.check_points(plan, baseline, progress=False)
    assert (found["failures"], found["notes"], found["checked"], found["batches"]) == ([], [], 1, 1)
    # a baseline that claims the first failure as its margin: it fails there and at every point
    # down to the floor (the failing side of the bracket), so the margin shrank by more than 10 %
    f = r["first_fail"]
    claimed = {**baseline, "points": {"smpi": {LAG[0]: {"margin": f, "first_fail": 1.2 * f}}}}
    out = margins_check.check_points(plan, claimed, progress=False)
    assert len(out["failures"]) == 1 and out["batches"] == 2, out
    line = out["failures"][0]
    assert line.startswith(f"smpi {LAG[0]}: fails at the committed margin {f:.4g} s, decided by status ")
    assert f"floor {0.9 * f:.4g} s" in line
    # a baseline whose first failure is the margin found: it passes there, the margin grew (a note)
    grown = {**baseline, "points": {"smpi": {LAG[0]: {"margin": r["margin"] / 2, "first_fail": r["margin"]}}}}
    out = margins_check.check_points(plan, grown, progress=False)
    assert out["failures"] == [] and len(out["notes"]) == 1 and "margin grew: regenerate the baseline" in out["notes"][0]


def test_band_reaches_the_floor_or_ceiling():
    by = margins.BY_NAME
    band = margins_check.band(by["control_period_s"], 1e-4, 0.1, 4)
    assert band[0] == pytest.approx(0.9e-4) and band[-1] < 1e-4 and len(band) == 4
    band = margins_check.band(by["force_limit_N"], 1.0, 0.1, 4)  # a lower margin: up to the ceiling
    assert band[0] == pytest.approx(1.1) and band[-1] > 1.0
    band = margins_check.band(by["delay_s"], 10 * 2e-5, 0.25, 4, 2e-5)  # every sample down to 7.5 -> 8
    assert list(band) == [8.0, 9.0]
    assert len(margins_check.band(by["delay_s"], 0.0, 0.1, 4, 2e-5)) == 0


@pytest.mark.slow
def test_quick_run_writes_the_outputs(tmp_path):
    out = tmp_path / "m"
    proc = run_command("margins", "--quick", "--out", out, "--set", 'controllers=["afsmc", "lqr"]',
                       "--set", 'margins=["gain_scale_upper", "friction_scale"]')
    assert proc.returncode == 0, proc.stderr
    data = json.loads((out / "margins.json").read_text())
    r = data["empirical"]["afsmc"]["gain_scale_upper"]
    assert r["margin"] < 2.0 < r["first_fail"] * 1.5 and r["tested"]  # the estimate's limit k < 2
    assert [p["value"] for p in r["points"]] == sorted(v for v, _ in r["tested"]) and "non_monotone" in r
    for p in r["points"]:  # what decided each point: an invalid rollout, or the bound it exceeds / comes closest to
        d = p["decided_by"]
        assert d["metric"] in ("status", "settling_time_s", "overshoot_deg", "final_error_deg"), d
        assert (d["value"] == "ok") if d["metric"] == "status" and p["passes"] else (
            d["metric"] == "status" or (d["value"] <= d["bound"]) == p["passes"]), p
    assert "lyapunov" in data["nominal"]["afsmc"] and "pid" not in data["linear"]
    assert set(data["linear"]["lqr"]) == {"5", "12.5", "20"}
    report = (out / "report.md").read_text()
    assert "Lyapunov diagnostics" in report and "Linear margins" in report
    assert (out / "margin_gain_scale_upper.png").stat().st_size > 5000


def _diagnosed(cfg, p):
    r = tj.rollout(cfg, p)
    assert int(r.status) == 0
    return ({k: float(v) for k, v in r.diagnostics.items()},
            {k: np.asarray(v) for k, v in r.trajectory._asdict().items()})


def test_lyapunov_diagnostics_against_the_recorded_trajectory():
    import dataclasses

    from tabjax.model import plant, _references as references

    cfg, p = tj.build("tracking_step", "afsmc", tj.Settings(2e-5, 2e-5), final_time_s=3.0)
    cfg = dataclasses.replace(cfg, lyapunov=True, record_every=1)  # every sample recorded
    d, tr = _diagnosed(cfg, p)
    assert d["sufficient_condition_slack_N"] == pytest.approx(2.0 - d["max_fuzzy_residual_N"] - d["max_tde_error_after_N"])
    # the fractions, recomputed from the recorded alpha, alpha_dot and the reference:
    # s = e_dot + c e, s_dot = (s_k - s_{k-1}) / T, violated: |s| > Delta and s s_dot > -eta |s|,
    # judged from the second sample on (the first has no previous s)
    T, g = p.timing.control_period_s, p.gains
    ref = references.get(cfg.reference).evaluate(p.reference, tr["t"])
    s = (np.asarray(ref.alpha_dot) - tr["alpha_dot"]) + g.c * (tr["alpha_ref"] - tr["alpha"])
    outside = np.abs(s) > g.boundary_layer
    violated = outside[1:] & (s[1:] * np.diff(s) / T > -p.metrics.reaching_rate_eta * np.abs(s[1:]))
    assert len(s) == cfg.n_steps and 0 < outside.sum() < len(s) and outside[0]
    assert d["outside_layer_fraction"] == pytest.approx(outside.sum() / cfg.n_steps, abs=0.5 / cfg.n_steps)
    # exact counts: the first sample (outside the layer, s_prev undefined) is not judged
    assert d["reaching_violation_fraction"] == pytest.approx(violated.sum() / outside[1:].sum(), abs=0.5 / outside.sum())
    # a boundary layer wider than any |s| on the way: never outside it, so neither fraction counts
    wide, _ = _diagnosed(cfg, tj.set_leaf(p, "gains.boundary_layer", 10 * np.abs(s).max()))
    assert wide["outside_layer_fraction"] == 0.0 and wide["reaching_violation_fraction"] == 0.0
    # the true model's mass, m = 0.8 m_nom: the time-delay estimate F_hat = mu_{k-1} - (M_nom a +
    # C_nom alpha_dot + G) errs by F - F_hat = (m_nom / m - 1) (M a + C alpha_dot), and the plant's
    # inertial force M a + C alpha_dot = mu_{k-1} - F - G(alpha) is read off the recorded input,
    # friction and angle; exact but for rounding (the estimate reads the true acceleration)
    lighter = tj.set_leaf(p, "plant.m", 0.8 * p.nominal.m)
    dl, tl = _diagnosed(cfg, lighter)
    inertial = np.concatenate([[0.0], tl["mu"][:-1]]) - tl["friction"] - np.asarray(plant.elastic(lighter.plant, tl["alpha"]))
    late = tl["t"] >= p.metrics.lyapunov_after_s
    expected = (1 / 0.8 - 1) * np.abs(inertial[late]).max()
    assert expected > 1e-5  # N: 1e-5 of the friction amplitude (1 N), far above rounding
    assert dl["max_tde_error_after_N"] == pytest.approx(expected, rel=1e-6)
    assert d["max_tde_error_after_N"] < 1e-12  # the true mass: nothing but rounding
    assert dl["sufficient_condition_slack_N"] < d["sufficient_condition_slack_N"]


# ----------------------------------------------------------------------------- fixed leaves

LAG = ("actuator_time_constant_s",)
FORCE_PATH_NEUTRAL = {"channel.sheath.wrap_rad": 0.0, "channel.transmission.half_width_N": 0.0}


def _lag_plan(*fixed):
    """SMPI's lag margin on a 0.5 s step (stability-only: valid rollouts), a coarse search."""
    return margins.resolve(overrides=[
        ("controllers", ["smpi"]), ("experiments", ["tracking_step"]), ("margins", list(LAG)),
        ("base.final_time_s", 0.5), ("search.points", 6), ("search.rounds", 2), ("search.probe_span", 1.0),
        *fixed])


def _direct(tau_s, delay_steps):
    """One rollout by the public API, built here: SMPI at its paper settings with the plant step
    of [channel.smpi], the force path on with a straight sheath and no play, the lag tau_s and
    delay_steps samples of delay (simulate sizes the delay line from the value)."""
    import dataclasses

    settings = dataclasses.replace(tj.PAPER_SETTINGS["smpi"], plant_step_s=1e-5)
    cfg, p = tj.build("tracking_step", "smpi", settings, final_time_s=0.5, channel=("actuator", "capstan", "play"))
    for leaf, value in {**FORCE_PATH_NEUTRAL, "channel.actuator.time_constant_s": tau_s,
                        "actuator.delay_steps": delay_steps}.items():
        p = tj.set_leaf(p, leaf, value)
    return int(tj.simulate(cfg, p).status)


@pytest.mark.slow
def test_lag_margin_given_a_fixed_delay_against_direct_rollouts():
    plain = margins.empirical(_lag_plan(), progress=False)["smpi"][LAG[0]]
    delayed = margins.empirical(_lag_plan(("base.set", {"actuator.delay_steps": 1})), progress=False)["smpi"][LAG[0]]
    assert plain["margin"] is not None and delayed["margin"] is not None and delayed["first_fail"] is not None
    assert delayed["margin"] < plain["margin"]  # one sample of delay costs lag margin
    # the reported margin, confirmed by rollouts that do not go through the search: valid at the
    # margin, invalid at the first failure beyond it and at the margin without the delay
    assert _direct(delayed["margin"], 1) == 0
    assert _direct(delayed["first_fail"], 1) != 0
    assert _direct(plain["margin"], 1) != 0 and _direct(plain["margin"], 0) == 0


def test_fixed_leaves_reach_every_margin_and_a_swept_one_is_not_searched():
    plan = _lag_plan(("margins", list(LAG) + ["delay_s", "mass_ratio_upper"]),
                     ("base.set", {"actuator.delay_steps": 2, "channel.actuator.force_limit_N": 50.0,
                                   "channel.sensing.latency_samples": 3}))
    by = margins.BY_NAME
    # a margin with no stages of its own runs those of the fixed leaves, with the lines they need
    cfg, p, rows = margins.prepare(plan, "smpi", by["mass_ratio_upper"], np.array([1.0, 2.0]))
    assert cfg.channel == ("actuator", "sensing") and (cfg.max_delay_steps, cfg.max_latency_steps) == (2, 3)
    assert float(p.channel.actuator.force_limit_N) == 50.0 and float(p.channel.actuator.time_constant_s) == 0.0
    assert set(rows["actuator.delay_steps"]) == {2}
    # a channel margin keeps the fixed channel leaves (the neutral values fill the others)
    cfg, p, rows = margins.prepare(plan, "smpi", by["actuator_time_constant_s"], np.array([1e-3, 2e-3]))
    assert cfg.channel == ("actuator", "capstan", "play", "sensing") and cfg.max_delay_steps == 2
    assert "channel.actuator.force_limit_N" not in rows and float(p.channel.actuator.force_limit_N) == 50.0
    assert list(rows["channel.sheath.wrap_rad"]) == [0.0, 0.0] and int(p.channel.sensing.latency_samples) == 3
    assert list(rows["channel.actuator.time_constant_s"]) == [1e-3, 2e-3]
    # the delay margin sweeps the fixed leaf: not searched, and the note says why
    plan = _lag_plan(("margins", ["delay_s"]), ("base.set", {"actuator.delay_steps": 2}),
                     ("sampled.smpi", {"control_period_s": 2e-5}))
    r = margins.empirical(plan, progress=False)["smpi"]["delay_s"]
    assert r["margin"] is None and "actuator.delay_steps" in r["not_applicable"]


def test_fixed_leaves_under_the_experiment_rows_apply():
    plan = margins.resolve(overrides=[("controllers", ["lqr"]), ("experiments", ["tracking_step", "tracking_sine"]),
                                      ("base.set", {"gains.linearization_angle_rad": 0.2})])
    _, _, rows = margins.prepare(plan, "lqr", margins.BY_NAME["mass_ratio_upper"], np.array([1.0]))
    assert list(rows["gains.linearization_angle_rad"]) == [0.2, 0.2]


def test_the_help_example_of_set_resolves():
    import re

    from tabjax.definitions import _reading as reading

    text = " ".join(run_command("margins", "--help").stdout.split())
    example = re.search(r"override a key of the definition, e\.g\. (\S+)", text).group(1)
    assert example.startswith("base.set.")
    plan = margins.resolve(overrides=reading.parse_set([example]))
    leaf, value = example.removeprefix("base.set.afsmc.").split("=")
    assert plan.fixed["afsmc"][leaf] == float(value)


def test_check_options_refused_in_one_line():
    for args, match in ((["--full"], "--full: only with --check"),
                        (["--check", "--full", "--quick"], "--quick: the baseline holds the full search"),
                        (["--check", "--out", "x"], "--check reruns the baseline's points and writes nothing")):
        proc = run_command("margins", *args)
        assert proc.returncode == 2 and match in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
