"""Each friction family against an independent formula or limit."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tabjax.model import frictions
from tabjax.model.frictions import mixture


def test_stribeck_formula():
    model = frictions.get("stribeck")
    p = model.params_type()
    for v in [-2.0, -0.1, -0.01, 0.0, 0.003, 0.05, 0.4, 3.0]:
        g = p.coulomb_N + (p.static_N - p.coulomb_N) * math.exp(-((v / p.stribeck_velocity_rad_s) ** 2))
        expected = g * math.tanh(v / p.smoothing_velocity_rad_s) + p.viscous_N_s_rad * v
        assert math.isclose(float(model.force(p, (), 0.0, 0.3, v)), expected, rel_tol=1e-12, abs_tol=1e-15)


def _relax(model, p, v, t_end=2.0, dt=1e-5):
    """Integrate the friction state at constant velocity v (independent RK4 in NumPy-free JAX)."""
    state = model.init(p)

    def body(s, _):
        k1 = model.rate(p, s, 0.0, 0.3, v)
        k2 = model.rate(p, jax.tree_util.tree_map(lambda a, b: a + dt / 2 * b, s, k1), 0.0, 0.3, v)
        k3 = model.rate(p, jax.tree_util.tree_map(lambda a, b: a + dt / 2 * b, s, k2), 0.0, 0.3, v)
        k4 = model.rate(p, jax.tree_util.tree_map(lambda a, b: a + dt * b, s, k3), 0.0, 0.3, v)
        return jax.tree_util.tree_map(lambda a, b, c, d, e: a + dt / 6 * (b + 2 * c + 2 * d + e), s, k1, k2, k3, k4), None

    state, _ = jax.lax.scan(body, state, None, length=int(t_end / dt))
    return state


@pytest.mark.parametrize("v", [-1.0, -0.05, 0.02, 0.1, 0.7])
def test_lugre_steady_state_is_the_stribeck_curve(v):
    model = frictions.get("lugre")
    p = model.params_type()
    state = _relax(model, p, v)
    g = p.coulomb_N + (p.static_N - p.coulomb_N) * math.exp(-((v / p.stribeck_velocity_rad_s) ** 2))
    expected = g * math.copysign(1.0, v) + p.sigma2_N_s_rad * v
    assert math.isclose(float(model.force(p, state, 0.0, 0.3, v)), expected, rel_tol=1e-6)


@pytest.mark.parametrize("v", [-0.5, 0.05, 0.3])
def test_dahl_saturates_at_the_coulomb_level(v):
    model = frictions.get("dahl")
    p = model.params_type()
    state = _relax(model, p, v, t_end=1.0)
    assert math.isclose(float(model.force(p, state, 0.0, 0.3, v)), p.coulomb_N * math.copysign(1.0, v), rel_tol=1e-6)
    # exact solution at constant v > 0 from F(0) = 0: F = F_c (1 - exp(-sigma0 v t / F_c))
    if v > 0:
        t = 2e-3
        early = _relax(model, p, v, t_end=t)
        exact = p.coulomb_N * (1 - math.exp(-p.sigma0_N_rad * v * t / p.coulomb_N))
        assert math.isclose(float(early.force), exact, rel_tol=1e-6)


def test_random_smooth_is_bounded_smooth_and_keyed():
    model = frictions.get("random_smooth")
    t = jnp.linspace(0.0, 20.0, 20001)
    profiles = []
    for key in [(0, 1), (0, 2), (7, 3)]:
        p = model.prepare(model.params_type(amplitude=2.0, bandwidth_rad_s=5.0, offset=0.5, key=key))
        f = np.asarray(jax.vmap(lambda tt: model.force(p, (), tt, 0.3, 0.0))(t))
        assert np.all(np.abs(f - 0.5) <= 2.0 + 1e-12)
        slope = np.abs(np.diff(f)) / float(t[1] - t[0])
        assert slope.max() <= 2.0 * 5.0 * (1 + 1e-6)
        profiles.append(f)
    assert not np.allclose(profiles[0], profiles[1]) and not np.allclose(profiles[1], profiles[2])
    again = model.prepare(model.params_type(amplitude=2.0, bandwidth_rad_s=5.0, offset=0.5, key=(0, 1)))
    assert math.isclose(float(model.force(again, (), 3.3, 0.3, 0.0)), float(profiles[0][3300]), rel_tol=1e-12)


def test_fourier_series_matches_direct_harmonics_and_its_bound():
    model = frictions.get("fourier")
    rng = np.random.default_rng(3)
    cos_n, sin_n = rng.normal(size=8), rng.normal(size=8)
    p = model.params_type(fundamental_rad_s=2.5, offset=-0.3, cos_N=tuple(cos_n), sin_N=tuple(sin_n))
    t = np.linspace(0.0, 10.0, 4001)
    f = np.asarray(jax.vmap(lambda tt: model.force(p, (), tt, 0.3, 0.0))(jnp.asarray(t)))
    k = np.arange(1, 9)[:, None]
    direct = -0.3 + cos_n @ np.cos(k * 2.5 * t) + sin_n @ np.sin(k * 2.5 * t)
    np.testing.assert_allclose(f, direct, rtol=0, atol=1e-12)  # the recurrence against sin/cos of k w0 t
    assert np.all(np.abs(f + 0.3) <= np.abs(cos_n).sum() + np.abs(sin_n).sum() + 1e-12)
    default = model.params_type()  # the paper's F_f = sin t
    assert math.isclose(float(model.force(default, (), 1.234, 0.3, 0.0)), math.sin(1.234), rel_tol=1e-14)


@pytest.mark.parametrize("family", mixture.FAMILIES)
def test_mixture_selects_each_family_exactly(family):
    model = frictions.get("mixture")
    component = frictions.get(family)
    p = model.prepare(model.params_type(family=mixture.family_index(family), scale=1.0))
    state = model.init(p)
    own_p = component.prepare(component.params_type())
    own_state = component.init(own_p)
    for t, v in [(0.3, 0.2), (7.0, -0.4), (13.0, 0.05)]:
        assert float(model.force(p, state, t, 0.3, v)) == float(component.force(own_p, own_state, t, 0.3, v))
    scaled = p._replace(scale=2.5)
    assert math.isclose(float(model.force(scaled, state, 7.0, 0.3, -0.4)),
                        2.5 * float(component.force(own_p, own_state, 7.0, 0.3, -0.4)), rel_tol=1e-15)


def test_only_the_active_familys_state_moves_in_the_mixture():
    # an inactive component whose rate is NaN (LuGre with g(v) = 0: 0/0, which validation refuses
    # for a real rollout) leaves the rollout's state finite: its rate is zero, the active one's is its own
    model = frictions.get("mixture")
    broken = mixture.MixtureParams().lugre._replace(coulomb_N=0.0, static_N=0.0)
    for family in ("dahl", "lugre"):
        p = model.prepare(model.params_type(family=mixture.family_index(family), lugre=broken,
                                            dahl=mixture.MixtureParams().dahl))
        state = model.init(p)
        rates = model.rate(p, state, 0.5, 0.3, 0.2)
        for name, component, rate in zip(mixture.FAMILIES, mixture.COMPONENTS.values(), rates):
            own = component.rate(getattr(p, name), state[mixture.FAMILIES.index(name)], 0.5, 0.3, 0.2)
            for got, want in zip(jax.tree_util.tree_leaves(rate), jax.tree_util.tree_leaves(own)):
                if name == family:
                    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
                else:
                    assert float(got) == 0.0, (family, name)
        lugre_rate = float(jax.tree_util.tree_leaves(rates[mixture.FAMILIES.index("lugre")])[0])
        assert np.isnan(lugre_rate) == (family == "lugre")   # the broken component is NaN only where active


def _rollouts(friction, family_params, controller="afsmc", final_time_s=0.1, control_period_s=1e-4):
    """(cfg, params) of the 20 deg step under ``friction`` alone and under the mixture with that
    family active (its parameters ``family_params``, every other family's at ``others``)."""
    import dataclasses

    import tabjax

    settings = dataclasses.replace(tabjax.PAPER_SETTINGS[controller], dtype="float64",
                                   control_period_s=control_period_s, plant_step_s=control_period_s)
    cfg, params = tabjax.build("tracking_step", controller, settings, final_time_s=final_time_s)
    return dataclasses.replace(cfg, friction=friction), params._replace(friction=family_params)


def _assert_same_metrics(got, want):
    """Equal to the rounding of float64 on each metric's scale: its own value, and for forces
    (the TDE error is rounding, 1e-15 N, where the estimate cancels the friction) 1 N."""
    from tabjax.sim._metrics import METRIC_UNITS

    assert set(got) == set(want)
    for name in want:
        a, b = float(got[name]), float(want[name])
        if math.isnan(b):
            assert math.isnan(a), name
            continue
        scale = max(abs(b), 1.0 if METRIC_UNITS.get(name) == "N" else 0.0)
        assert abs(a - b) <= 1e-12 * scale, (name, a, b)


# inactive families whose state leaves any range at once under an explicit step (sigma0 |v| h / g
# >> 2: Euler multiplies the bristle deflection by ~ -1e4 every step once the arm moves), and a
# LuGre whose force and rate are 0/0 = NaN at every step (g = 0, refused by validation: the
# jitted rollout does not validate): neither may touch the active family's rollout
STIFF = dict(lugre=mixture.MixtureParams().lugre._replace(sigma0_N_rad=1e9),
             dahl=mixture.MixtureParams().dahl._replace(sigma0_N_rad=1e9))
BROKEN = dict(lugre=mixture.MixtureParams().lugre._replace(coulomb_N=0.0, static_N=0.0))


@pytest.mark.parametrize("others", [STIFF, BROKEN], ids=["stiff", "nan"])
@pytest.mark.parametrize("family", ["sinusoid", "stribeck"])
def test_an_inactive_family_cannot_fail_the_mixtures_rollout(family, others):
    from tabjax.sim import _loop as loop, _runtime as runtime

    own_cfg, own_params = _rollouts(family, frictions.get(family).params_type())
    mix_cfg, mix_params = _rollouts("mixture", mixture.MixtureParams(family=mixture.family_index(family),
                                                                     **{family: own_params.friction}, **others))
    if others is STIFF:
        from tabjax.sim._validation import validate_params

        validate_params(mix_params, mix_cfg)   # valid parameters: a Monte Carlo may draw them
    with runtime.float64_scope("float64"):
        own, mixed = loop.rollout(own_cfg, own_params), loop.rollout(mix_cfg, mix_params)
    assert int(own.status) == int(mixed.status) == loop.STATUS_CODES["ok"]
    _assert_same_metrics(mixed.metrics, own.metrics)


@pytest.mark.parametrize("family", mixture.FAMILIES)
def test_each_family_under_the_mixture_is_its_own_rollout(family):
    # on a normal loop (the paper's 1e-5 s step): the mixture's rollout of the active family is
    # the family's own program's, whatever the other families' parameters
    from tabjax.sim import _loop as loop, _runtime as runtime

    component = frictions.get(family)
    defaults = component.params_type()
    own_cfg, own_params = _rollouts(family, defaults, control_period_s=1e-5)
    mix_cfg, mix_params = _rollouts("mixture", mixture.MixtureParams(family=mixture.family_index(family),
                                                                     **{family: defaults}),
                                    control_period_s=1e-5)
    with runtime.float64_scope("float64"):
        own, mixed = loop.rollout(own_cfg, own_params), loop.rollout(mix_cfg, mix_params)
    assert int(own.status) == int(mixed.status) == loop.STATUS_CODES["ok"]
    _assert_same_metrics(mixed.metrics, own.metrics)
