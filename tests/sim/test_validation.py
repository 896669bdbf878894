"""Bad input raises ValueError naming the field and its allowed range, before any compilation."""
import math

import pytest

import tabjax as tj
from tabjax.sim import _experiments as experiments
from tabjax.sim._experiments import Settings
from tabjax.model.plant import PlantParams
from tabjax.sim._loop import InitialState, LoopConfig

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
    from tabjax.sim._metrics import STATUS_NAMES

    cfg, p = tj.build("tracking_step", "afsmc", Settings(2e-5, 2e-5), final_time_s=0.3)
    # a finite friction offset of 1.5e308 N: the plant's acceleration F / M (M ~ 6e-3 kg) overflows
    amplitudes = np.array([0.0, 1.5e308, 0.3, -0.4])
    batch = tj.simulate_batch(cfg, p, {"friction.offset": amplitudes})
    status = np.array([STATUS_NAMES[int(s)] for s in batch.status])
    assert status.tolist() == ["ok", "nonfinite", "ok", "ok"]
    # frozen: NaN only where the failed member never reached a metric (tabjax.sim._metrics.UNREACHED)
    from tabjax.sim._metrics import UNREACHED

    for name, v in batch.metrics.items():
        v = np.asarray(v)
        assert np.all(np.isfinite(v[status == "ok"])) and (np.all(np.isnan(v[1])) if name in UNREACHED
                                                           else np.all(np.isfinite(v))), name
    keep = np.array([0, 2, 3])
    alone = tj.simulate_batch(cfg, p, {"friction.offset": amplitudes[keep]})
    with_failure = stats.summarize(status, {k: np.asarray(v) for k, v in batch.metrics.items()})
    without = stats.summarize(status[keep], {k: np.asarray(v) for k, v in alone.metrics.items()})
    assert with_failure["count"] == 4 and with_failure["valid"] == 3 and with_failure["failures"] == {"nonfinite": 1}
    for name, block in without["metrics"].items():
        for key, value in block.items():
            assert with_failure["metrics"][name][key] == pytest.approx(value, rel=1e-12, abs=1e-300), (name, key)


def test_simulate_sizes_the_delay_and_latency_lines_from_the_values():
    """The lines' lengths are structure; simulate and simulate_batch take them from the values
    (a batch: its largest), giving the rollout of a config sized by hand, bit for bit; the jitted
    rollout's config is the user's, and validating values against a short line says what to do."""
    import dataclasses

    import numpy as np

    from tabjax.sim import _runtime as runtime
    from tabjax.sim._validation import validate_params

    cfg, p = tj.build("tracking_step", "afsmc", Settings(2e-5, 2e-5), channel=["actuator", "sensing"],
                      final_time_s=0.05)
    assert (cfg.max_delay_steps, cfg.max_latency_steps) == (0, 0)
    q = tj.set_leaf(tj.set_leaf(p, "actuator.delay_steps", 3), "channel.sensing.latency_samples", 2)
    got = tj.simulate(cfg, q)
    by_hand = dataclasses.replace(cfg, max_delay_steps=3, max_latency_steps=2)
    assert tj.build("tracking_step", "afsmc", Settings(2e-5, 2e-5), channel=["actuator", "sensing"],
                    final_time_s=0.05, max_delay_steps=3, max_latency_steps=2)[0] == by_hand
    with runtime.float64_scope(cfg.dtype):
        want = tj.rollout(by_hand, q)
    assert int(got.status) == int(want.status)  # (AFSMC at T = 2e-5 s does not survive 3 samples of delay)
    for name, value in want.metrics.items():
        assert np.array_equal(np.asarray(got.metrics[name]), np.asarray(value), equal_nan=True), name

    batch = tj.simulate_batch(cfg, p, {"actuator.delay_steps": np.arange(5)})
    # (one program for the single rollouts: a line of 4 is never shortened)
    cfg4 = tj.build("tracking_step", "afsmc", Settings(2e-5, 2e-5), channel=["actuator", "sensing"],
                    final_time_s=0.05, max_delay_steps=4)[0]
    for d in (0, 4):
        single = tj.simulate(cfg4, tj.set_leaf(p, "actuator.delay_steps", d))
        for name, value in single.metrics.items():
            # (the ideal friction estimate is exact to round-off, ~1e-15 N: compared on the 1 N scale)
            np.testing.assert_allclose(np.asarray(batch.metrics[name])[d], np.asarray(value), rtol=1e-12,
                                       atol=1e-10 if name == "max_tde_error" else 0, err_msg=f"{name} at d = {d}")
    itae = np.asarray(batch.metrics["itae"])
    assert len(set(itae.tolist())) == 5   # each delay is its own loop (none clipped to another)

    with pytest.raises(ValueError, match=r"actuator\.delay_steps: must be <= LoopConfig\.max_delay_steps = 0 .*got 5: "
                                         r"tabjax\.simulate sizes the line .*build\(\.\.\., max_delay_steps=5\)"):
        validate_params(tj.set_leaf(p, "actuator.delay_steps", 5), cfg)
    with pytest.raises(ValueError, match=r"channel\.sensing\.latency_samples: must be <= LoopConfig\.max_latency_steps "
                                         r"\(the length of the latency line\) = 0, got 4: .*max_latency_steps=4\)"):
        validate_params(tj.set_leaf(p, "channel.sensing.latency_samples", 4), cfg)
    with runtime.float64_scope(cfg.dtype):   # the jitted rollout keeps the user's config, and says so
        with pytest.raises(ValueError, match=r"^actuator\.delay_steps: 3 exceeds LoopConfig\.max_delay_steps = 0 .*"
                                             r"for rollout, build\(\.\.\., max_delay_steps=3\)$"):
            tj.rollout(cfg, q)
        with pytest.raises(ValueError, match=r"^channel\.sensing\.latency_samples: 2 exceeds LoopConfig\.max_latency_steps "
                                             r"= 0 .*max_latency_steps=2\)$"):
            tj.rollout(dataclasses.replace(cfg, max_delay_steps=3), q)
    with pytest.raises(ValueError, match=r"actuator\.delay_steps: must be a whole number of samples"):
        tj.simulate(cfg, tj.set_leaf(p, "actuator.delay_steps", 1.5))
    with pytest.raises(ValueError, match=r"max_delay_steps: must be an integer >= 0, got -1"):
        tj.build("tracking_step", "afsmc", max_delay_steps=-1)
