"""Bouc-Wen hysteresis on the transmitted force:

    mu_p = alpha_bw u_s + (1 - alpha_bw) z,
    dz/dt = A du_s/dt - beta |du_s/dt| |z|^(n-1) z - gamma du_s/dt |z|^n,   n >= 1

Rate-independent, so it is applied to the input's path: on an input moving from u0 to u in
direction d, dz/du = A - d beta |z|^(n-1) z - gamma |z|^n, integrated by ``PATH_STEPS`` fixed RK4
steps in u (exact as they are refined; the tests compare against a fine reference). With
beta + gamma > 0 and z(0) = 0, |z| <= (A / (beta + gamma))^(1/n) [N] for every input.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from tabjax.model.channel import ChannelStage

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


def path_solution(p: BoucWenParams, z0, u0, u):
    """z after the input moved from u0 to u (RK4 in u, PATH_STEPS steps)."""
    du = (u - u0) / PATH_STEPS
    direction = jnp.sign(u - u0)
    z = z0
    for _ in range(PATH_STEPS):
        k1 = slope(p, z, direction)
        k2 = slope(p, z + 0.5 * du * k1, direction)
        k3 = slope(p, z + 0.5 * du * k2, direction)
        k4 = slope(p, z + du * k3, direction)
        z = z + du * (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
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
