"""Integrators: convergence orders on an oscillator, stability on a stiff problem, small solves."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tabjax.model import _arrays as arrays
from tabjax.sim import _integrators as integrators
from tabjax.sim._integrators import Flow


def oscillator(t, y):
    return Flow(y.alpha_dot, -y.alpha, ())


def integrate(name, f, y0, h, n):
    step = integrators.INTEGRATORS[name]

    def body(y, i):
        return integrators.add(y, step(f, i * h, y, h)), None

    return jax.lax.scan(body, y0, jnp.arange(n))[0]


@pytest.mark.parametrize("name,order", [("semi_implicit_euler", 1), ("rk4", 4), ("linearly_implicit_euler", 1),
                                        ("rosenbrock2", 2)])
def test_convergence_order_on_harmonic_oscillator(name, order):
    y0 = Flow(jnp.asarray(1.0), jnp.asarray(0.0), ())
    errors = []
    for n in (200, 400, 800):
        y = integrate(name, oscillator, y0, 2.0 / n, n)
        errors.append(abs(float(y.alpha) - math.cos(2.0)))
    observed = math.log2(errors[1] / errors[2])
    assert abs(observed - order) < 0.25, (name, errors, observed)


@pytest.mark.parametrize("name,tol", [("linearly_implicit_euler", 2e-2), ("rosenbrock2", 1e-4)])
def test_l_stable_methods_handle_stiff_relaxation(name, tol):
    # y' = -1e6 (y - cos t) with h = 0.01: explicit methods blow up, L-stable ones track cos t
    # (linearly implicit Euler freezes t within a step: first-order lag h sin t ~ 8e-3)
    def f(t, y):
        return Flow(-1e6 * (y.alpha - jnp.cos(t)), jnp.zeros_like(y.alpha_dot), ())

    y = integrate(name, f, Flow(jnp.asarray(0.0), jnp.asarray(0.0), ()), 0.01, 100)
    assert abs(float(y.alpha) - math.cos(1.0)) < tol


def test_solve_small_matches_numpy_with_pivoting():
    rng = np.random.default_rng(1)
    for n in (2, 3, 4, 5):
        for _ in range(20):
            a = rng.normal(size=(n, n))
            a[0, 0] = 0.0  # forces a row exchange
            b = rng.normal(size=n)
            np.testing.assert_allclose(np.asarray(integrators.solve_small(jnp.asarray(a), jnp.asarray(b))),
                                       np.linalg.solve(a, b), rtol=1e-9, atol=1e-9)
    a = rng.normal(size=(3, 3))
    np.testing.assert_allclose(np.asarray(integrators.solve_small(jnp.asarray(a), jnp.eye(3))), np.linalg.inv(a), rtol=1e-9)


def test_lu_factors_are_reused_for_two_right_hand_sides_under_vmap():
    # ROS2 factors once and substitutes twice; batched systems whose pivots differ per member
    rng = np.random.default_rng(2)
    a = rng.normal(size=(64, 5, 5))
    a[::2, 1, 1] = 0.0  # a zero pivot in the second column for half the batch
    b1, b2 = rng.normal(size=(2, 64, 5))
    factors = jax.vmap(integrators.lu_factor_small)(jnp.asarray(a))
    for b in (b1, b2):
        x = jax.vmap(integrators.lu_solve_small)(factors, jnp.asarray(b))
        np.testing.assert_allclose(np.asarray(x), np.linalg.solve(a, b[..., None])[..., 0], rtol=1e-9, atol=1e-9)


def test_kahan_addition_keeps_tiny_increments_in_float32():
    y = Flow(jnp.float32(0.35), jnp.float32(0.0), ())
    comp = jnp.float32(0.0)
    plain = y
    dy = Flow(jnp.float32(1e-8), jnp.float32(0.0), ())
    for _ in range(1000):
        y, comp = integrators.add(y, dy, comp)
        plain = integrators.add(plain, dy)
    assert float(plain.alpha) == float(np.float32(0.35))  # every increment lost
    assert abs((float(y.alpha) + float(comp)) - (0.35 + 1e-5)) < 1e-7


def test_computed_once_functions_keep_their_values_and_derivatives():
    # value, first and second derivative (forward over forward and reverse over forward), under vmap
    x = jnp.linspace(-2.0, 2.0, 9)
    cases = [(arrays.sin_once, np.sin, np.cos, lambda v: -np.sin(v)),
             (arrays.cos_once, np.cos, lambda v: -np.sin(v), lambda v: -np.cos(v)),
             (arrays.exp_once, np.exp, np.exp, np.exp),
             (arrays.tanh_once, np.tanh, lambda v: 1 - np.tanh(v) ** 2,
              lambda v: -2 * np.tanh(v) * (1 - np.tanh(v) ** 2))]
    for fn, value, first, second in cases:
        xs = np.asarray(x)
        np.testing.assert_allclose(np.asarray(jax.vmap(fn)(x)), value(xs), rtol=1e-14)
        d1 = jax.vmap(jax.grad(fn))(x)
        np.testing.assert_allclose(np.asarray(d1), first(xs), rtol=1e-12, atol=1e-14)
        d2 = jax.vmap(jax.jacfwd(jax.grad(fn)))(x)
        np.testing.assert_allclose(np.asarray(d2), second(xs), rtol=1e-12, atol=1e-14)
        fd = (np.asarray(jax.vmap(fn)(x + 1e-6)) - np.asarray(jax.vmap(fn)(x - 1e-6))) / 2e-6
        np.testing.assert_allclose(np.asarray(d1), fd, rtol=1e-7, atol=1e-8)


def test_implicit_jacobian_lists_equal_jacfwd():
    # the list-of-scalars Jacobian of a small nonlinear flow against jax.jacfwd of the flattened map
    def f(t, y):
        return integrators.Flow(y.alpha_dot, -jnp.sin(y.alpha) * y.extra[0] - 0.3 * y.alpha_dot + jnp.cos(3 * t),
                                (y.alpha * y.alpha_dot - y.extra[0] ** 2 + t,))

    y = integrators.Flow(jnp.asarray(0.4), jnp.asarray(-1.2), (jnp.asarray(0.7),))
    leaves, treedef, value, jac, f_t = integrators.value_and_jacobians(f, jnp.asarray(0.25), y)
    flat = lambda w: jnp.stack(jax.tree_util.tree_leaves(f(w[3], jax.tree_util.tree_unflatten(treedef, list(w[:3])))))
    w = jnp.asarray([0.4, -1.2, 0.7, 0.25])
    full = np.asarray(jax.jacfwd(flat)(w))
    np.testing.assert_allclose(np.asarray(jnp.stack([jnp.stack(row) for row in jac])), full[:, :3], rtol=1e-14)
    np.testing.assert_allclose(np.asarray(jnp.stack(f_t)), full[:, 3], rtol=1e-14)
    np.testing.assert_allclose(np.asarray(jnp.stack(value)), np.asarray(flat(w)), rtol=1e-14)
