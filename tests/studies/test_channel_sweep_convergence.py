"""The channel sweeps' settings are converged where their stages bite: at a corner of each grid
and at the hardware preset itself, halving the plant step (the control period is the
controller's, and with sensing the sensor's: it stays) leaves the status and changes every
metric by less than 1 % of its value, or by less than a floor on the metric's own scale where
the value is near zero (stated below), for every controller. Short horizons (2 s: the
transient, where the stages act, and the settling) in float64, to separate the discretisation
from round-off.

Where the loop chatters through a stage (its input's total variation over the 2 s above
CHATTER_TV_N, against 20-30 N for a clean step) the input metrics (effort, peak input, total
variation, the estimate's error) measure an oscillation at the sampling or integration rate, and
they do not converge: measured, effort moves 2 % (AFSMC through 0.3 N of play and 4 pi of
sheath) to 16 % (AFSMC behind a 1 ms drive; SMPI there 10 %), the peak input 6 % (LQR sensed
every other period). There only the tracking metrics are held, to 2 %, and the overshoot, the
peak of the chattering transient, to 5 % (SMPI under the preset at the Monte Carlo's 1e-4 s:
3.5 %).

Three corners are limit cycles whose trajectories themselves do not converge at these steps:
the AFSMC and SMPI behind a 1 ms drive limited to 2 N (IAE moves 5 %, SMPI's overshoot 23 %),
and the PID under the preset (ITAE 4 %). There the rollouts' verdicts are held: the same status,
and the same answer to the paper's specification (settled within 3 s, overshoot <= 0.5 deg, final
error <= 0.05 deg), which they all fail; the sweeps' numbers at such points are those of a
failing, oscillating loop, not converged values (docs/channel.md)."""
import dataclasses
import math

import pytest

import tabjax as tj
from tabjax.definitions import _sweep as sweepdef
from tabjax.sim._metrics import UNREACHED

REL = 0.01
CHATTER_TV_N = 1e3
CHATTERING_REL = 0.02
# the peak of a chattering transient: SMPI's overshoot under the preset, at the comparators' own
# step in the Monte Carlo (1e-4 s), moves 3.5 % when it is halved
CHATTERING_OVERSHOOT_REL = 0.05
INPUT_METRICS = ("effort", "max_abs_u", "tv_u", "max_tde_error")
# floors: 1e-3 deg for angles (0.3 % of the 0.3 deg settling band), 1e-3 s for times (a tenth
# of the finest control period's 10 samples), 1e-3 of the step's N for forces, and for the
# integrals their value at 1e-3 deg of error over the horizon
FLOORS = {"final_error_deg": 1e-3, "overshoot_deg": 1e-3, "max_error_after_3s_deg": 1e-3, "settling_time_s": 1e-3,
          "max_tde_error": 1e-3, "max_abs_u": 1e-3, "tv_u": 1e-2, "effort": 1e-4, "iae": 2e-3, "ise": 1e-5, "itae": 2e-3}
HORIZON_S = 2.0

CORNERS = {
    "transmission_grid": {"channel.transmission.half_width_N": 0.3, "channel.sheath.wrap_rad": 12.566370614359172},
    "actuator_grid": {"channel.actuator.time_constant_s": 1e-3, "channel.actuator.force_limit_N": 2.0},
    "sensing_grid": {"channel.sensing.period_samples": 2, "channel.sensing.latency_samples": 1},
    "hardware_monte_carlo": {},   # the preset's values
}


def _metrics(job, settings, point):
    cfg, p = tj.build("tracking_step", job.controller, settings, final_time_s=HORIZON_S, channel=job.cfg.channel)
    # the job's fixed leaves and the preset's values (the Monte Carlo's mixture at its base family,
    # the sinusoid), at this horizon
    p = job.params._replace(timing=p.timing)
    cfg = dataclasses.replace(cfg, friction=job.cfg.friction, max_delay_steps=job.cfg.max_delay_steps,
                              max_latency_steps=job.cfg.max_latency_steps)
    for leaf, value in point.items():
        p = tj.set_leaf(p, leaf, value)
    result = tj.simulate(cfg, p)
    return int(result.status), {k: float(v) for k, v in result.metrics.items()}


LIMIT_CYCLES = {("afsmc", "actuator_grid"), ("smpi", "actuator_grid"), ("pid", "hardware_monte_carlo")}


def _meets_spec(m):
    return m["settling_time_s"] <= 3.0 and m.get("overshoot_deg", 0.0) <= 0.5 and m["final_error_deg"] <= 0.05


@pytest.mark.slow
@pytest.mark.parametrize("sweep", list(CORNERS))
@pytest.mark.parametrize("controller", ["afsmc", "pid", "smpi", "lqr"])
def test_channel_sweep_corner_is_converged_in_the_plant_step(sweep, controller):
    job = next(j for j in sweepdef.resolve(sweep).jobs if j.controller == controller)
    base = tj.Settings(**{**job.settings, "dtype": "float64"})
    half = dataclasses.replace(base, plant_step_s=base.plant_step_s / 2)
    (status0, coarse), (status1, fine) = (_metrics(job, s, CORNERS[sweep]) for s in (base, half))
    assert status0 == status1
    if (controller, sweep) in LIMIT_CYCLES:
        assert _meets_spec(coarse) == _meets_spec(fine) is False
        assert fine["tv_u"] > CHATTER_TV_N  # (it is one: if it stops oscillating, check it fully)
        return
    chatters = fine["tv_u"] > CHATTER_TV_N
    for name, v in fine.items():
        if name == "chattering_power":  # by definition the input's power at the sample rate (test_convergence.py)
            continue
        if chatters and name in INPUT_METRICS:
            continue
        if status1 != 0 and name in UNREACHED:  # failed at both steps: never reached, NaN in both
            assert math.isnan(coarse[name]) and math.isnan(v), (name, coarse[name], v)
            continue
        rel = (CHATTERING_OVERSHOOT_REL if name == "overshoot_deg" else CHATTERING_REL) if chatters else REL
        assert abs(coarse[name] - v) <= max(rel * abs(v), FLOORS[name]), (name, coarse[name], v, fine["tv_u"])
