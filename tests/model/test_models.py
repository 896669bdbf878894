"""Friction profiles, the disturbance pulse and the references against their formulas."""
import math

import jax
import jax.numpy as jnp
import numpy as np

import tabjax as tj
from tabjax.model import frictions, _references as references

DEG = math.pi / 180


def test_eq37_piecewise_friction():
    model = frictions.get("piecewise_sinusoid")
    p = model.params_type()
    force = jax.vmap(lambda t: model.force(p, (), t, 0.3, 0.0))
    t = np.array([0.0, 3.0, 6.27, 6.28, 9.0, 12.55, 12.56, 15.0, 20.0])
    expected = np.where(t < 6.28, np.sin(t), np.where(t < 12.56, np.sin(t + np.pi / 2) - 1, np.sin(t - np.pi / 2) + 1))
    np.testing.assert_allclose(np.asarray(force(jnp.asarray(t))), expected, atol=1e-14)


def test_piecewise_friction_with_a_segment_table_per_rollout():
    """Four segments whose every value differs per rollout, batched with the time: each row's
    force is its own segment's sinusoid."""
    model = frictions.get("piecewise_sinusoid")
    rng = np.random.default_rng(5)
    rows = 64
    switches = np.sort(rng.uniform(0.0, 10.0, (rows, 3)), axis=1)
    amp, freq, phase, offset = (rng.uniform(-2.0, 2.0, (rows, 4)) for _ in range(4))
    t = rng.uniform(-1.0, 11.0, rows)
    columns = lambda a: tuple(jnp.asarray(a[:, i]) for i in range(a.shape[1]))
    p = model.params_type(switch_times_s=columns(switches), amplitude=columns(amp), frequency_rad_s=columns(freq),
                          phase_rad=columns(phase), offset=columns(offset))
    got = jax.jit(jax.vmap(lambda p, t: model.force(p, (), t, 0.3, 0.0)))(p, jnp.asarray(t))
    segment = (t[:, None] >= switches).sum(axis=1)
    r = np.arange(rows)
    expected = amp[r, segment] * np.sin(freq[r, segment] * t + phase[r, segment]) + offset[r, segment]
    assert set(segment) == {0, 1, 2, 3}
    np.testing.assert_allclose(np.asarray(got), expected, rtol=0, atol=1e-14 * np.abs(expected).max())


def test_sinusoid_friction():
    model = frictions.get("sinusoid")
    p = model.params_type(amplitude=2.0, frequency_rad_s=3.0, phase_rad=0.5, offset=-0.25)
    assert math.isclose(float(model.force(p, (), 1.2, 0.3, 0.0)), 2 * math.sin(3.6 + 0.5) - 0.25, rel_tol=1e-14)


def test_disturbance_pulse_adds_one_newton_on_10_to_11_s():
    cfg, p = tj.build("disturbance", "pid", record_every=10)
    tr = tj.simulate(cfg, p).trajectory
    t, force = np.asarray(tr.t), np.asarray(tr.friction)
    expected = np.sin(t) + np.where((t >= 10) & (t < 11), 1.0, 0.0)
    np.testing.assert_allclose(force, expected, atol=1e-12)


def _derivatives(model, p, t):
    value = lambda tt: model.evaluate(p, tt).alpha
    first = jax.grad(value)
    second = jax.grad(first)
    return first(t), second(t)


def test_reference_derivatives():
    for name, p in [("sine", references.SineParams()), ("triangle", references.TriangleParams()),
                    ("step", references.StepParams())]:
        model = references.get(name)
        for t in [0.3, 1.7, 4.2, 7.9, 13.1]:
            sample = model.evaluate(p, t)
            d1, d2 = _derivatives(model, p, t)
            assert math.isclose(float(sample.alpha_dot), float(d1), rel_tol=1e-12, abs_tol=1e-15), name
            assert math.isclose(float(sample.alpha_ddot), float(d2), rel_tol=1e-12, abs_tol=1e-12), name


def test_triangle_shape():
    model, p = references.get("triangle"), references.TriangleParams()
    at = lambda t: float(model.evaluate(p, t).alpha) / DEG
    assert math.isclose(at(0.0), 10.0, abs_tol=1e-12)   # starts at its minimum
    assert math.isclose(at(5.0), 25.0, abs_tol=1e-9)    # peak after half a period
    assert math.isclose(at(2.5), 17.5, abs_tol=1e-9)
    assert math.isclose(at(10.0), 10.0, abs_tol=1e-9)
    assert math.isclose(float(model.evaluate(p, 1.0).alpha_dot) / DEG, 3.0, rel_tol=1e-12)  # 15 deg in 5 s
