"""Bad input raises ValueError naming the field and its allowed range, before any compilation."""
import math

import pytest

import tabjax as tj
from tabjax.sim import experiments
from tabjax.sim.experiments import Settings
from tabjax.model.plant import PlantParams
from tabjax.sim.loop import InitialState, LoopConfig

DEG = math.pi / 180


@pytest.mark.parametrize("field", ["m", "E", "D", "L"])
@pytest.mark.parametrize("which", ["plant", "nominal"])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_nonpositive_physical_parameters(field, which, value):
    params = PlantParams()._replace(**{field: value})
    with pytest.raises(ValueError, match=rf"{which}\.{field}: must be > 0"):
        tj.build("tracking_step", "afsmc", **{which: params})


def test_initial_angle_at_or_below_alpha_min():
    with pytest.raises(ValueError, match=r"initial\.alpha_rad: must be > 0\.00872665"):
        tj.build("tracking_step", "afsmc", initial=InitialState(alpha_rad=0.5 * DEG))
    with pytest.raises(ValueError, match=r"initial\.alpha_rad"):
        tj.build("tracking_step", "afsmc", initial=InitialState(alpha_rad=-0.1))


@pytest.mark.parametrize("period", [0.0, -1e-5])
def test_nonpositive_period(period):
    with pytest.raises(ValueError, match=r"control_period_s: must be > 0"):
        tj.build("tracking_step", "afsmc", Settings(period, 1e-5))


def test_plant_step_must_divide_the_period():
    with pytest.raises(ValueError, match=r"plant_step_s: must divide control_period_s"):
        tj.build("tracking_step", "afsmc", Settings(1e-4, 3e-5))
    cfg, _ = tj.build("tracking_step", "afsmc", Settings(1e-4, 2.5e-5), final_time_s=0.01)
    assert cfg.substeps == 4


@pytest.mark.parametrize("tf", [0.0, -2.0])
def test_nonpositive_final_time(tf):
    with pytest.raises(ValueError, match=r"final_time_s: must be > 0"):
        tj.build("tracking_step", "afsmc", final_time_s=tf)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_values(bad):
    with pytest.raises(ValueError, match=r"plant\.m: must be finite"):
        tj.build("tracking_step", "afsmc", plant=PlantParams(m=bad))
    with pytest.raises(ValueError, match=r"gains\.a: must be finite"):
        gains = experiments.default_gains("afsmc")._replace(a=bad)
        tj.build("tracking_step", "afsmc", gains=gains)
    with pytest.raises(ValueError, match=r"control_period_s: must be finite"):
        tj.build("tracking_step", "afsmc", Settings(bad, 1e-5))


def test_simulate_validates_modified_params():
    cfg, p = tj.build("tracking_step", "afsmc", final_time_s=0.01)
    with pytest.raises(ValueError, match=r"nominal\.L: must be > 0"):
        tj.simulate(cfg, tj.set_leaf(p, "nominal.L", -0.1))
    with pytest.raises(ValueError, match=r"plant\.D"):
        tj.simulate_batch(cfg, p, {"plant.D": [0.003, 0.0]})


def test_bad_structure_choices():
    with pytest.raises(ValueError, match=r"controller: unknown controller 'foo'; known: "):
        LoopConfig(controller="foo", n_steps=10)
    with pytest.raises(ValueError, match=r"integrator: must be one of"):
        LoopConfig(controller="afsmc", n_steps=10, integrator="euler")
    with pytest.raises(ValueError, match=r"loop: controller 'afsmc' has no continuous-time form"):
        LoopConfig(controller="afsmc", n_steps=10, loop="continuous")
    with pytest.raises(ValueError, match=r"unknown experiment"):
        tj.build("nope", "afsmc")
    with pytest.raises(ValueError, match=r"gains.a.zz: no field 'zz'"):
        tj.set_leaf(tj.build("tracking_step", "afsmc", final_time_s=0.01)[1], "gains.a.zz", 1.0)


@pytest.mark.parametrize("family,field", [("stribeck", "stribeck_velocity_rad_s"), ("stribeck", "smoothing_velocity_rad_s"),
                                          ("lugre", "stribeck_velocity_rad_s"), ("lugre", "coulomb_N"),
                                          ("dahl", "coulomb_N")])
def test_values_that_turn_a_finite_state_into_nan_are_refused(family, field):
    from tabjax.model import frictions

    params_type = frictions.get(family).params_type
    cfg, p = tj.build("tracking_step", "afsmc", Settings(2e-5, 2e-5), final_time_s=0.1)
    with pytest.raises(ValueError, match=rf"friction\.{field}: must be > 0, got 0"):
        tj.simulate(cfg, p._replace(friction=params_type(**{field: 0.0})))
    # inside the mixture, under the family's name
    from tabjax.model.frictions import mixture

    bad = mixture.MixtureParams(**{family: params_type(**{field: 0.0})})
    with pytest.raises(ValueError, match=rf"friction\.{family}\.{field}: must be > 0"):
        experiments.validate_params(p._replace(friction=bad))


def test_a_member_driven_nonfinite_leaves_the_others_statistics_unchanged():
    import numpy as np

    from tabjax.report import stats
    from tabjax.sim.metrics import STATUS_NAMES

    cfg, p = tj.build("tracking_step", "afsmc", Settings(2e-5, 2e-5), final_time_s=0.3)
    # a finite friction offset of 1.5e308 N: the plant's acceleration F / M (M ~ 6e-3 kg) overflows
    amplitudes = np.array([0.0, 1.5e308, 0.3, -0.4])
    batch = tj.simulate_batch(cfg, p, {"friction.offset": amplitudes})
    status = np.array([STATUS_NAMES[int(s)] for s in batch.status])
    assert status.tolist() == ["ok", "nonfinite", "ok", "ok"]
    assert all(np.all(np.isfinite(np.asarray(v))) for v in batch.metrics.values())  # frozen, never NaN
    keep = np.array([0, 2, 3])
    alone = tj.simulate_batch(cfg, p, {"friction.offset": amplitudes[keep]})
    with_failure = stats.summarize(status, {k: np.asarray(v) for k, v in batch.metrics.items()})
    without = stats.summarize(status[keep], {k: np.asarray(v) for k, v in alone.metrics.items()})
    assert with_failure["count"] == 4 and with_failure["ok"] == 3 and with_failure["failures"] == {"nonfinite": 1}
    for name, block in without["metrics"].items():
        for key, value in block.items():
            assert with_failure["metrics"][name][key] == pytest.approx(value, rel=1e-12, abs=1e-300), (name, key)


def test_an_actuator_delay_must_fit_the_delay_line():
    import dataclasses

    cfg, p = tj.build("tracking_step", "afsmc", Settings(2e-5, 2e-5), final_time_s=0.05)
    with pytest.raises(ValueError, match=r"actuator\.delay_steps: must be <= LoopConfig\.max_delay_steps = 0"):
        tj.simulate(cfg, tj.set_leaf(p, "actuator.delay_steps", 5))      # silently ignored before
    longer = dataclasses.replace(cfg, max_delay_steps=2)
    with pytest.raises(ValueError, match=r"max_delay_steps = 2 .*got 7"):
        tj.simulate_batch(longer, p, {"actuator.delay_steps": [1, 7]})   # silently clipped to 2 before
    with pytest.raises(ValueError, match=r"actuator\.delay_steps: must be a whole number of samples"):
        tj.simulate(longer, tj.set_leaf(p, "actuator.delay_steps", 1.5))
    tj.simulate(longer, tj.set_leaf(p, "actuator.delay_steps", 2))
