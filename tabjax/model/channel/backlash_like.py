"""Backlash-like hysteresis (Su, Stepanenko, Svoboda, Leung, IEEE TAC 45(12), 2000):

    d mu_p / dt = a_h |du_s/dt| (c_h u_s - mu_p) + b_h du_s/dt,   c_h > b_h > 0, a_h > 0

Rate-independent, so it is applied to the input's path: for an input that moves monotonically
from u0 to u (direction d = sign(u - u0)) the solution is closed-form,

    mu_p(u) = c_h u + (mu_p0 - c_h u0) exp(-a_h |u - u0|) + d (b_h - c_h) / a_h (1 - exp(-a_h |u - u0|)),

exact for an input monotone over each integrator step. On a long monotone input mu_p approaches
c_h u - d (c_h - b_h) / a_h: the loop's width in mu_p is 2 (c_h - b_h) / a_h. mu_p(0) = c_h u_s(0).
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from tabjax.model.channel._base import ChannelStage


class BacklashLikeParams(NamedTuple):
    """a_h [1/N], c_h (slope, dimensionless), b_h (dimensionless), c_h > b_h > 0."""

    a_h: float = 10.0
    c_h: float = 1.0
    b_h: float = 0.5


class BacklashLikeState(NamedTuple):
    """mu_p [N] and the input u_s [N] it was reached at."""

    mu_p: float
    u: float


def monotone_solution(p: BacklashLikeParams, mu_p0, u0, u):
    """mu_p after a monotone input path from u0 to u, starting at mu_p0."""
    direction = jnp.sign(u - u0)
    decay = jnp.exp(-p.a_h * jnp.abs(u - u0))
    return p.c_h * u + (mu_p0 - p.c_h * u0) * decay + direction * (p.b_h - p.c_h) / p.a_h * (1.0 - decay)


def init(p: BacklashLikeParams, u) -> BacklashLikeState:
    """On the centre line: mu_p(0) = c_h u_s(0)."""
    return BacklashLikeState(p.c_h * u, u)


def output(p: BacklashLikeParams, state: BacklashLikeState, u, ctx):
    """mu_p [N]."""
    return monotone_solution(p, state.mu_p, state.u, u)


def advance(p: BacklashLikeParams, state: BacklashLikeState, u, ctx) -> BacklashLikeState:
    """The memory after the input moved to u."""
    return BacklashLikeState(output(p, state, u, ctx), u)


STAGE = ChannelStage(
    name="backlash_like",
    kind="transmission",
    description="backlash-like hysteresis (Su et al. 2000), closed form on monotone input",
    params_type=BacklashLikeParams,
    init=init,
    output=output,
    advance=advance,
    positive=("a_h", "c_h", "b_h"),
)
