"""Fixed-step integrators for y' = f(t, y) on a :class:`Flow` pytree.

Each integrator returns the increment y(t + h) - y(t) (a Flow of increments), so that the
caller can add it with compensated summation: in float32 the angle's per-step increment
(~1e-8 rad near convergence) is below half an ulp of alpha (~0.35 rad) and would be lost.

A Flow holds the mechanical coordinates (alpha [rad], alpha_dot [rad/s]) and any other
continuous state (friction state, controller state in continuous loops) in ``extra``.

- ``semi_implicit_euler``: velocity first, then position with the new velocity (symplectic);
  other states by forward Euler. Cheapest; for non-stiff loops.
- ``rk4``: classical fourth order.
- ``linearly_implicit_euler``: one Newton step of backward Euler with the exact Jacobian
  (Rosenbrock-Euler, first order, L-stable).
- ``rosenbrock2``: the two-stage ROS2 Rosenbrock method (second order, L-stable). For stiff loops
  such as the paper's comparators, whose fast poles (M / Kd ~ 3e-6 s for the PID at 20 deg)
  would force tiny steps on an explicit method.

Jacobians come from forward-mode autodiff of f; the small linear systems are solved by an
unrolled elimination that stays vectorised under vmap.
"""
from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from tabjax.model._arrays import materialize


class Flow(NamedTuple):
    """alpha [rad], alpha_dot [rad/s], extra: any pytree of further continuous states."""

    alpha: Any
    alpha_dot: Any
    extra: Any = ()


def _axpy(h, dy, y):
    return jax.tree_util.tree_map(lambda yi, di: yi + h * di, y, dy)


def _scale(h, dy):
    return jax.tree_util.tree_map(lambda di: h * di, dy)


def add(y: Flow, dy: Flow, alpha_compensation=None):
    """y + dy. With ``alpha_compensation`` (the running Kahan term of alpha) returns
    (y + dy, new compensation) with alpha summed by compensated (Kahan) summation."""
    if alpha_compensation is None:
        return jax.tree_util.tree_map(jnp.add, y, dy)
    corrected = dy.alpha + alpha_compensation
    alpha = y.alpha + corrected
    rest = jax.tree_util.tree_map(jnp.add, y, dy)
    return rest._replace(alpha=alpha), corrected - (alpha - y.alpha)


def semi_implicit_euler(f: Callable, t, y: Flow, h) -> Flow:
    """Increment of: alpha_dot += h a(t, y); alpha += h alpha_dot(new); extra += h extra'."""
    dy = f(t, y)
    d_rate = h * dy.alpha_dot
    return Flow(h * (y.alpha_dot + d_rate), d_rate, _scale(h, dy.extra))


def rk4(f: Callable, t, y: Flow, h) -> Flow:
    """Increment of classical Runge-Kutta 4."""
    k1 = f(t, y)
    k2 = f(t + h / 2, _axpy(h / 2, k1, y))
    k3 = f(t + h / 2, _axpy(h / 2, k2, y))
    k4 = f(t + h, _axpy(h, k3, y))
    return jax.tree_util.tree_map(lambda a, b, c, d: h * (a + 2 * b + 2 * c + d) / 6, k1, k2, k3, k4)


def lu_factor_small(a):
    """PA = LU of a small dense a (an (n, n) array or n lists of n scalars) by Gaussian
    elimination with partial pivoting, unrolled into scalar operations: pivoting is a chain of
    pairwise row swaps by comparison and select, so under vmap every operation is elementwise
    over the batch (per-member LAPACK calls, or gathers, are slow for millions of 5 x 5 systems).
    Returns (rows of L\\U, the swap flag of each compared pair of rows in order, 1 / the pivots),
    the factors :func:`lu_solve_small` takes."""
    n = len(a) if isinstance(a, (list, tuple)) else a.shape[-1]
    m = [[a[i][j] for j in range(n)] for i in range(n)]
    swaps, inverse_pivots = [], []
    for k in range(n):
        for i in range(k + 1, n):  # after these swaps row k holds the largest |m[.][k]| of rows k..n-1
            swap = jnp.abs(m[i][k]) > jnp.abs(m[k][k])
            m[k], m[i] = ([jnp.where(swap, x, y) for x, y in zip(m[i], m[k])],
                          [jnp.where(swap, y, x) for x, y in zip(m[i], m[k])])
            swaps.append(swap)
        inverse_pivots.append(1.0 / m[k][k])
        for i in range(k + 1, n):
            factor = m[i][k] * inverse_pivots[k]
            m[i] = m[i][:k] + [factor] + [x - factor * y for x, y in zip(m[i][k + 1:], m[k][k + 1:])]
    return m, swaps, inverse_pivots


def _lu_solve_list(factors, b):
    """x (a list of n scalars) with a x = b (n scalars) from ``lu_factor_small(a)``."""
    m, swaps, inverse_pivots = factors
    n = len(m)
    x = [b[i] for i in range(n)]
    pairs = [(k, i) for k in range(n) for i in range(k + 1, n)]  # the order lu_factor_small compared them
    for (k, i), swap in zip(pairs, swaps):
        x[k], x[i] = jnp.where(swap, x[i], x[k]), jnp.where(swap, x[k], x[i])
    for i in range(n):  # L has a unit diagonal
        for j in range(i):
            x[i] = x[i] - m[i][j] * x[j]
    for i in reversed(range(n)):
        for j in range(i + 1, n):
            x[i] = x[i] - m[i][j] * x[j]
        x[i] = x[i] * inverse_pivots[i]
    return x


def lu_solve_small(factors, b):
    """Solve a x = b (b of shape (n,)) from ``lu_factor_small(a)``: the same swaps, then forward
    and back substitution."""
    return jnp.stack(_lu_solve_list(factors, [b[i] for i in range(len(factors[0]))]))


def solve_small(a, b):
    """Solve a x = b (b of shape (n,) or (n, m)) for a small dense a (see :func:`lu_factor_small`)."""
    factors = lu_factor_small(a)
    if b.ndim == 1:
        return lu_solve_small(factors, b)
    return jnp.stack([lu_solve_small(factors, b[:, j]) for j in range(b.shape[1])], axis=1)


class Linearized(NamedTuple):
    """A right-hand side ``f`` with the function ``linearized`` whose Jacobian the implicit
    integrators use in place of f's (a W-method): the same values, and slopes that keep a stiff
    coupling in the matrix where f's piecewise parts (a saturation, a backlash band) have slope 0
    at the step's start but not within the step. Called, it is f."""

    f: Callable
    linearized: Callable

    def __call__(self, t, y):
        return self.f(t, y)


def value_and_jacobians(f, t, y):
    """(leaves of y, their tree, f(t, y), df/dy, df/dt) as lists of scalars (J[i][j] = df_i / dy_j),
    from one linearisation in (y, t) and one tangent evaluation per column, each materialized.
    Lists, not arrays: an (n, n) Jacobian from a vmapped tangent and a ravelled state is
    assembled by a concatenation, which XLA's CPU backend emits as one kernel that re-evaluates
    the fused tangent computation for every entry; a list of materialized scalars computes each
    entry once (docs/performance.md; the bench, results/bench/bench.json, measures it)."""
    leaves, treedef = jax.tree_util.tree_flatten(y)
    if any(jnp.ndim(x) for x in leaves):
        raise ValueError("implicit integrators: every state leaf must be a scalar per rollout")
    n = len(leaves)
    f = getattr(f, "linearized", f)
    g = lambda tt, *ys: jax.tree_util.tree_leaves(f(tt, jax.tree_util.tree_unflatten(treedef, list(ys))))
    value, tangent = jax.linearize(g, t, *leaves)
    zero = [jnp.zeros_like(x) for x in leaves]
    columns = [tangent(jnp.zeros_like(t), *(zero[:j] + [jnp.ones_like(leaves[j])] + zero[j + 1:])) for j in range(n)]
    f_t = tangent(jnp.ones_like(t), *zero)
    jac = [[columns[j][i] for j in range(n)] for i in range(n)]
    return leaves, treedef, materialize(value), materialize(jac), materialize(f_t)


def _implicit_matrix(jac, scale):
    """I - scale J as lists."""
    n = len(jac)
    return [[(1.0 if i == j else 0.0) - scale * jac[i][j] for j in range(n)] for i in range(n)]


def linearly_implicit_euler(f: Callable, t, y: Flow, h) -> Flow:
    """Increment (I - h J)^{-1} h f(t, y), J = df/dy at (t, y) by forward-mode autodiff (first order)."""
    _, treedef, fy, jac, _ = value_and_jacobians(f, t, y)
    step = _lu_solve_list(lu_factor_small(_implicit_matrix(jac, h)), [h * v for v in fy])
    return jax.tree_util.tree_unflatten(treedef, step)


ROS2_GAMMA = 1.0 + 1.0 / math.sqrt(2.0)


def rosenbrock2(f: Callable, t, y: Flow, h) -> Flow:
    """ROS2 (Verwer, Spee, Blom, Hundsdorfer 1999): second order, L-stable, two stages sharing
    one matrix (I - gamma h J); df/dt enters as for the autonomised system (t as a state).

        (I - g h J) k1 = f(t, y) + g h f_t
        (I - g h J) k2 = f(t + h, y + h k1) - 2 k1 - g h f_t
        y+ = y + 3/2 h k1 + 1/2 h k2        (the increment is returned)
    """
    leaves, treedef, fy, jac, ft = value_and_jacobians(f, t, y)
    g = ROS2_GAMMA
    # one factorisation, two substitutions: about half the operations of forming the inverse
    factors = lu_factor_small(_implicit_matrix(jac, g * h))
    k1 = _lu_solve_list(factors, [v + g * h * d for v, d in zip(fy, ft)])
    stage = jax.tree_util.tree_unflatten(treedef, [x + h * k for x, k in zip(leaves, k1)])
    f2 = materialize(jax.tree_util.tree_leaves(f(t + h, stage)))
    k2 = _lu_solve_list(factors, [v - 2.0 * k - g * h * d for v, k, d in zip(f2, k1, ft)])
    return jax.tree_util.tree_unflatten(treedef, [1.5 * h * a + 0.5 * h * b for a, b in zip(k1, k2)])


INTEGRATORS = {
    "semi_implicit_euler": semi_implicit_euler,
    "rk4": rk4,
    "linearly_implicit_euler": linearly_implicit_euler,
    "rosenbrock2": rosenbrock2,
}
