"""The metrics are converged with the input channel on (docs/channel.md): halving the integration
step moves every metric by less than 1 % of itself, or by less than a stated floor for metrics
that are (near) zero.

- The proposed controller (sampled): the control period T = 2e-5 s is kept and the plant step is
  halved, 5e-6 s -> 2.5e-6 s (4 -> 8 substeps). The plant (semi-implicit Euler) sees the stage
  outputs at the start of each plant step, so the step must resolve the actuator lag: with
  tau_a = 1e-5 s, halving 2e-5 -> 1e-5 s (1 -> 2 substeps) moves max_abs_u, max_tde_error and
  tv_u by 1.4 %, 2.1 % and 1.3 % (converging at first order: 0.5 %, 0.8 %, 0.3 % at 1e-5 -> 5e-6).
- The continuous-time comparator SMPI (ROS2, graded start, PAPER_SETTINGS' kind of loop): the
  control period and the plant step are halved together, 5e-5 s -> 2.5e-5 s, and with play
  1.25e-5 s -> 6.25e-6 s: coarser, its dead band is not resolved (w = 0.02 N: tv_u moves 5.5 %
  at 5e-5 -> 2.5e-5 s, 0.6 % at 2.5e-5 -> 1.25e-5 s, 0.13 % here). From the paper's 1e-4 s with
  tau_a = 1 ms and u_max = 2 N the backlash-like and Bouc-Wen loops chatter: effort moves 1.2 %,
  tv_u 3 % and 9 %.

Channel: the actuator's lag and a force limit that binds (the command exceeds it and winds up),
the sheath's capstan gain (mu_s = 0.1, Theta = pi), and each transmission hysteresis in turn:
play (w = 0.02 N), backlash-like (a_h = 10 /N, c_h = 1, b_h = 0.5) and Bouc-Wen (the defaults).
Parameter values where every run is valid (status 0) and does not chatter while it converges: a
chattering sampled loop converges slowly in tv_u (afsmc with tau_a = 2 T: 26 %, 9 % per halving;
with w = 0.05 N, the hardware preset's, tv_u ~ 4000 N moves 11 %, 4 %, 2 % per halving from 1e-5
s).

The 20 deg step from 5 deg over 3.5 s, so that every compared metric says something: each run
settles strictly inside the horizon (afsmc near 1.96 s, smpi near 2.59 s), the error after 3 s is
taken over a window of samples and is above its floor, the final-error window (the last 2 s) lies
after the approach. Not compared, and asserted to be what makes them uninformative: the overshoot
(none of these loops overshoots the step: 0 in every run), and afsmc's tv_u through play, which
once settled holds a limit cycle in the play's dead band (tv_u ~ 3200-3400 N by 3.5 s, 6 % per
halving; 1.5 s, before it settles, moved it by less than 1 %). Measured on 2026-12-24 over the
compared metrics of the six cases (this test's runs): at most 0.39 % (afsmc max_tde_error).
"""
import dataclasses

import pytest

import tabjax as tj
from tabjax.sim._experiments import Settings

REL = 0.01
TF = 3.5
LATE_AFTER_S = 3.0   # max_error_after_3s_deg's window: [3 s, TF)
# floors, for metrics that are 0 or whose scale is not their own value:
FLOORS = {
    "iae": 0.0, "ise": 0.0, "itae": 0.0,           # 7 deg s, 56 deg^2 s, 3 deg s^2 here: relative
    "final_error_deg": 1e-3,                       # deg; mean |e| over the last 2 s, 0.18-0.5 deg here
    "max_error_after_3s_deg": 1e-3,                # deg; 0.04-0.16 deg here
    "settling_time_s": None,                       # a sample time: one coarse control period (set below)
    "effort": 1e-4,                                # N^2 s (1.3-4 N^2 s here)
    "max_abs_u": 1e-3, "tv_u": 1e-3,               # N (1e-3 of the 1 N friction amplitude; 2-100 N here)
    "max_tde_error": 1e-3,                         # N (afsmc: |F_f - F_hat| ~ 1-50 N, the channel's mismatch)
}

AFSMC = Settings(control_period_s=2e-5, plant_step_s=5e-6)
SMPI = Settings(control_period_s=5e-5, plant_step_s=5e-5, integrator="rosenbrock2", loop="continuous",
                startup_steps=72)
# controller -> (settings, tau_a [s], u_max [N]): the lag at half a control period (afsmc; a
# longer one makes the sampled sliding loop chatter) or 0.1 ms (smpi); the limits bind (afsmc
# asks up to 4.6 N on this step, 5.6 N through the capstan, and winds up to 11-49 N while
# clipped; smpi's command reaches 2.2-2.6 N)
LOOPS = {"afsmc": (AFSMC, 1e-5, 5.0), "smpi": (SMPI, 1e-4, 1.6)}
SMPI_PLAY_PERIOD_S = 1.25e-5  # the play needs the finer period in the continuous loop (above)
TRANSMISSIONS = {"play": {"channel.transmission.half_width_N": 0.02}, "backlash_like": {}, "bouc_wen": {}}
# not compared: (controller, transmission) -> metric -> why (each asserted below)
UNINFORMATIVE = {("afsmc", "play"): {"tv_u": "the settled loop's limit cycle in the play's dead band"}}
NO_OVERSHOOT = "overshoot_deg"   # none of these loops overshoots the step: 0 in every run (asserted)


def _halved(controller, settings):
    if settings.loop == "continuous":
        return dataclasses.replace(settings, control_period_s=settings.control_period_s / 2,
                                   plant_step_s=settings.plant_step_s / 2)
    return dataclasses.replace(settings, plant_step_s=settings.plant_step_s / 2)


def _run(controller, settings, transmission, tau, limit):
    cfg, p = tj.build("tracking_step", controller, settings, final_time_s=TF,
                      channel=("actuator", "capstan", transmission))
    leaves = {"channel.actuator.time_constant_s": tau, "channel.actuator.force_limit_N": limit,
              **TRANSMISSIONS[transmission]}
    for leaf, value in leaves.items():
        p = tj.set_leaf(p, leaf, value)
    r = tj.simulate(cfg, p)
    assert int(r.status) == 0, (controller, transmission, settings)
    return {k: float(v) for k, v in r.metrics.items()}


CASES = [pytest.param(c, t, marks=[pytest.mark.slow] if t == "bouc_wen" else [], id=f"{c}-{t}")
         for c in LOOPS for t in TRANSMISSIONS]


@pytest.mark.slow
@pytest.mark.parametrize("controller,transmission", CASES)
def test_halving_the_step_with_the_channel_on_changes_no_metric(controller, transmission):
    settings, tau, limit = LOOPS[controller]
    if controller == "smpi" and transmission == "play":
        settings = dataclasses.replace(settings, control_period_s=SMPI_PLAY_PERIOD_S, plant_step_s=SMPI_PLAY_PERIOD_S)
    half = _halved(controller, settings)
    if settings.loop == "sampled":
        assert half.control_period_s == settings.control_period_s and half.plant_step_s < settings.plant_step_s
    coarse = _run(controller, settings, transmission, tau, limit)
    fine = _run(controller, half, transmission, tau, limit)
    assert set(coarse) == set(fine)
    assert coarse["max_abs_u"] > limit and fine["max_abs_u"] > limit  # the saturation binds
    # each compared metric is informative here
    for run in (coarse, fine):
        assert 0.0 < run["settling_time_s"] < TF - 10 * settings.control_period_s, run["settling_time_s"]
        assert run["max_error_after_3s_deg"] > FLOORS["max_error_after_3s_deg"]   # a window after 3 s, above its floor
        assert run["final_error_deg"] > FLOORS["final_error_deg"]
        assert run[NO_OVERSHOOT] == 0.0                                         # not compared: no overshoot
    assert TF - LATE_AFTER_S >= 100 * settings.control_period_s                  # the late window holds samples
    skipped = UNINFORMATIVE.get((controller, transmission), {})
    if "tv_u" in skipped:  # the limit cycle: large, and not converging (what makes it uninformative)
        assert min(coarse["tv_u"], fine["tv_u"]) > 1000.0 and abs(coarse["tv_u"] - fine["tv_u"]) > REL * fine["tv_u"]
    compared = 0
    for name, value in fine.items():
        if name == "chattering_power":  # by definition the input's power at the sample rate (test_convergence.py)
            continue
        if name == NO_OVERSHOOT or name in skipped:
            continue
        floor = settings.control_period_s if name == "settling_time_s" else FLOORS[name]  # KeyError: state one
        tol = max(REL * abs(value), floor)
        assert abs(coarse[name] - value) <= tol, (name, coarse[name], value, tol)
        compared += 1
    assert compared >= 9 - len(skipped)
