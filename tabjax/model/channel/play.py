"""Transmission backlash as the play operator of half-width w [N]:

    mu_p = max(u_s - w, min(u_s + w, mu_p^-)),   mu_p(0) = u_s(0)

The distal force follows the proximal one only once the slack of 2 w is taken up; inside the
band it stays where it was. Rate-independent: the operator is applied to the input's path,
exactly for an input that is monotone over each integrator step. Its derivative is 1 with
respect to u_s while the band is being pushed (|u_s - mu_p^-| > w, the output moves) and 0
with respect to u_s inside the band (the memory carries it); at the band's edges it is one-sided.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from tabjax.model.channel._base import ChannelStage, slope_one


class PlayParams(NamedTuple):
    """half_width_N: w [N], half the dead band of the backlash."""

    half_width_N: float = 0.1


class PlayState(NamedTuple):
    """mu_p: the last output [N]."""

    mu_p: float


def play(u, previous, half_width):
    """The play operator's output for input u after ``previous``."""
    return jnp.maximum(u - half_width, jnp.minimum(u + half_width, previous))


def init(p: PlayParams, u) -> PlayState:
    """mu_p(0) = u_s(0)."""
    return PlayState(u)


def output(p: PlayParams, state: PlayState, u, ctx):
    """mu_p [N] (for an implicit integrator's Jacobian, with slope 1 inside the band too)."""
    value = play(u, state.mu_p, p.half_width_N)
    return slope_one(value, u) if ctx.linearized else value


def advance(p: PlayParams, state: PlayState, u, ctx) -> PlayState:
    """The memory after the input moved to u."""
    return PlayState(output(p, state, u, ctx))


STAGE = ChannelStage(
    name="play",
    kind="transmission",
    description="backlash: the play operator of half-width w",
    params_type=PlayParams,
    init=init,
    output=output,
    advance=advance,
    nonnegative=("half_width_N",),
)
