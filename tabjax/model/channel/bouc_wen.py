"""Bouc-Wen hysteresis on the transmitted force:

    mu_p = alpha_bw u_s + (1 - alpha_bw) z,
    dz/dt = A du_s/dt - beta |du_s/dt| |z|^(n-1) z - gamma du_s/dt |z|^n,   n >= 1

Rate-independent, so it is applied to the input's path: on an input moving from u0 to u in
direction d, dz/du = A - d beta |z|^(n-1) z - gamma |z|^n, integrated by ``PATH_STEPS`` fixed steps
in u (RK4 where they resolve the relaxation, a damped implicit step for a large jump: see
:func:`path_solution`; the tests compare against a fine reference). With beta + gamma > 0 and
z(0) = 0, |z| <= (A / (beta + gamma))^(1/n) [N] for every input.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from tabjax.model.channel._base import ChannelStage

PATH_STEPS = 8


class BoucWenParams(NamedTuple):
    """alpha_bw in [0, 1] (the linear share); A (dimensionless); beta, gamma [N^-n]; n >= 1."""

    alpha_bw: float = 0.8
    A: float = 1.0
    beta: float = 2.5
    gamma: float = 2.5
    n: float = 1.0


class BoucWenState(NamedTuple):
    """z [N] and the input u_s [N] it was reached at."""

    z: float
    u: float


def _power(x, exponent):
    """x^exponent for x >= 0 with 0^0 = 1, and no NaN in its derivatives at x = 0."""
    positive = x > 0
    safe = jnp.where(positive, x, 1.0)
    return jnp.where(positive, jnp.exp(exponent * jnp.log(safe)), jnp.where(exponent == 0, 1.0, 0.0))


def slope(p: BoucWenParams, z, direction):
    """dz/du_s on an input moving in ``direction`` (+1 or -1)."""
    magnitude = jnp.abs(z)
    return p.A - direction * p.beta * _power(magnitude, p.n - 1.0) * z - p.gamma * _power(magnitude, p.n)


def bound(p: BoucWenParams):
    """(A / (beta + gamma))^(1/n) [N], the largest |z| (inf when beta + gamma = 0)."""
    total = p.beta + p.gamma
    bounded = total > 0
    return jnp.where(bounded, jnp.exp(jnp.log(p.A / jnp.where(bounded, total, 1.0)) / p.n), jnp.inf)


def path_solution(p: BoucWenParams, z0, u0, u):
    """z after the input moved from u0 to u: PATH_STEPS steps in s = |u - u0| of
    dz/ds = d slope(z, d), d = sign(u - u0). A step is RK4 where it resolves the relaxation
    (h lambda <= 1, lambda = n A / z_max the largest rate of the relaxation within the bound) and a
    damped linearly implicit Euler step where it does not (a large jump of the input); each is
    kept between z and the attractor d z_max, where the exact solution lies: no overshoot, no
    change of sign, |z| <= z_max for any jump."""
    direction = jnp.sign(u - u0)
    h = jnp.abs(u - u0) / PATH_STEPS
    z_max = bound(p)
    bounded = jnp.isfinite(z_max)
    z_safe = jnp.where(bounded, z_max, 1.0)
    rate = jnp.where(bounded, p.n * (p.beta + p.gamma) * _power(z_safe, p.n - 1.0), 0.0)
    stiff = h * rate > 1.0
    h_rk = jnp.where(stiff, 0.0, h)   # the branch not taken sees no large step (finite values, gradients)
    target = direction * z_safe
    f = lambda z: direction * slope(p, z, direction)
    z = z0
    for _ in range(PATH_STEPS):
        k1 = f(z)
        k2 = f(z + 0.5 * h_rk * k1)
        k3 = f(z + 0.5 * h_rk * k2)
        k4 = f(z + h_rk * k3)
        explicit = z + h_rk * (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
        jacobian = -p.n * _power(jnp.abs(z), p.n - 1.0) * (direction * p.beta + p.gamma * jnp.sign(z)) * direction
        implicit = z + h * k1 / (1.0 + h * jnp.abs(jacobian))
        new = jnp.where(stiff, implicit, explicit)
        z = jnp.where(bounded, jnp.clip(new, jnp.minimum(z, target), jnp.maximum(z, target)), new)
    return z


def init(p: BoucWenParams, u) -> BoucWenState:
    """z(0) = 0."""
    return BoucWenState(jnp.zeros_like(u), u)


def output(p: BoucWenParams, state: BoucWenState, u, ctx):
    """mu_p [N]."""
    return p.alpha_bw * u + (1.0 - p.alpha_bw) * path_solution(p, state.z, state.u, u)


def advance(p: BoucWenParams, state: BoucWenState, u, ctx) -> BoucWenState:
    """The memory after the input moved to u."""
    return BoucWenState(path_solution(p, state.z, state.u, u), u)


STAGE = ChannelStage(
    name="bouc_wen",
    kind="transmission",
    description="Bouc-Wen hysteresis, integrated along the input's path",
    params_type=BoucWenParams,
    init=init,
    output=output,
    advance=advance,
    positive=("A",),
    nonnegative=("alpha_bw", "beta", "gamma"),
)
