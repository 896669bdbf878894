"""Friction profiles, the disturbance pulse and the references against their formulas."""
import math

import jax
import jax.numpy as jnp
import numpy as np

import tabjax as tj
from tabjax.model import frictions, references

DEG = math.pi / 180


def test_eq37_piecewise_friction():
    model = frictions.get("piecewise_sinusoid")
    p = model.params_type()
    force = jax.vmap(lambda t: model.force(p, (), t, 0.3, 0.0))
    t = np.array([0.0, 3.0, 6.27, 6.28, 9.0, 12.55, 12.56, 15.0, 20.0])
    expected = np.where(t < 6.28, np.sin(t), np.where(t < 12.56, np.sin(t + np.pi / 2) - 1, np.sin(t - np.pi / 2) + 1))
    np.testing.assert_allclose(np.asarray(force(jnp.asarray(t))), expected, atol=1e-14)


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
