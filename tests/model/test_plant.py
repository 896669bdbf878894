"""Plant model (eq. 1-2) against hand-computed values and the paper's Properties 1 and 2."""
import math

import jax
import jax.numpy as jnp

from tabjax.model import plant
from tabjax.model.plant import PlantParams

P = PlantParams()
DEG = math.pi / 180


def test_hand_computed_values():
    alpha = 20 * DEG  # 0.3490658504 rad
    # M = 0.01 * 0.15^2 / (3 * 0.3490658504^2) = 2.25e-4 / 0.3655409 = 6.155262e-4
    assert math.isclose(float(plant.inertia(P, alpha)), 6.155262e-4, rel_tol=1e-6)
    # C = -0.01 * 0.0225 * 0.5 / (3 * 0.3490658504^3) = -1.125e-4 / 0.1275978 = -8.816763e-4
    assert math.isclose(float(plant.coriolis(P, alpha, 0.5)), -8.816763e-4, rel_tol=1e-6)
    # G = 5 pi 500 (0.003)^4 0.3490658504 / (64 0.15) = 6.3617e-7 * 0.349066 / 9.6 = 2.313e-8
    g = 5 * math.pi * 500 * 0.003**4 * alpha / (64 * 0.15)
    assert math.isclose(float(plant.elastic(P, alpha)), g, rel_tol=1e-12)
    assert math.isclose(g, 2.31318e-8, rel_tol=1e-5)


def test_acceleration_inverts_inverse_dynamics():
    alpha, rate, acc, friction = 0.3, -0.7, 12.0, 0.4
    mu = plant.inverse_dynamics(P, alpha, rate, acc) + friction
    assert math.isclose(float(plant.acceleration(P, alpha, rate, mu, friction)), acc, rel_tol=1e-12)


def test_property1_inertia_positive_and_bounded_on_valid_range():
    alpha = jnp.linspace(0.5 * DEG, 180 * DEG, 10001)
    m = plant.inertia(P, alpha)
    assert bool(jnp.all(m > 0))
    lower, upper = P.m * P.L**2 / (3 * (180 * DEG) ** 2), P.m * P.L**2 / (3 * (0.5 * DEG) ** 2)
    assert float(m.min()) >= lower * (1 - 1e-12) and float(m.max()) <= upper * (1 + 1e-12)


def test_property2_half_mdot_minus_c_is_zero():
    dm_dalpha = jax.grad(lambda a: plant.inertia(P, a))
    for alpha, rate in [(0.1, 1.0), (0.35, -0.3), (1.2, 4.0), (2.5, -10.0)]:
        m_dot = dm_dalpha(alpha) * rate
        residual = 0.5 * m_dot - plant.coriolis(P, alpha, rate)
        assert abs(float(residual)) <= 1e-12 * abs(float(m_dot)), (alpha, rate, residual)
