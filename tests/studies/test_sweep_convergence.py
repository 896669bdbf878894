"""The sweep settings are converged where the friction grid is hardest: at its largest
amplitude and its middle and highest frequencies, and at 3 N at its lowest frequency (LQR
leaves the model above ~3.7 N there), halving the control period and the plant step changes
every metric by less than 1 % (or 1e-3 absolute), for every controller.
(float64, to separate the discretisation from round-off.)"""
import dataclasses

import pytest

import tabjax as tj
from tabjax.definitions import _sweep as sweepdef

REL, ABS = 0.01, 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("amplitude,frequency", [(3.0, 0.1), (4.0, 10.0), (4.0, 100.0)])
@pytest.mark.parametrize("controller", ["afsmc", "pid", "smpi", "lqr"])
def test_friction_grid_corner_is_converged(controller, amplitude, frequency):
    job = next(j for j in sweepdef.resolve("friction_grid").jobs if j.controller == controller)
    base = tj.Settings(**{**job.settings, "dtype": "float64"})
    half = dataclasses.replace(base, control_period_s=base.control_period_s / 2, plant_step_s=base.plant_step_s / 2)
    values = []
    for settings in (base, half):
        cfg, p = tj.build("tracking_step", controller, settings)
        p = tj.set_leaf(tj.set_leaf(p, "friction.amplitude", amplitude), "friction.frequency_rad_s", frequency)
        result = tj.simulate(cfg, p)
        assert int(result.status) == 0
        values.append({k: float(v) for k, v in result.metrics.items()})
    for name, v in values[1].items():
        if name == "chattering_power":  # by definition the input's power at the sample rate (test_convergence.py)
            continue
        assert abs(values[0][name] - v) <= max(REL * abs(v), ABS), (name, values[0][name], v)
