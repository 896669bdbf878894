"""The sheath's direction-dependent (capstan) gain.

    u_s = k u exp(-mu_s Theta(t) sigma),   sigma = tanh(alpha_dot / v_eps) sign(u)

A tendon pulled through a sheath wrapped by the total angle Theta loses tension by the capstan
factor exp(-mu_s Theta) while the tip moves the way it pulls (sigma = +1), and gains it by
exp(+mu_s Theta) while the tip moves back (sigma = -1); tanh smooths the turn at rest over
v_eps (0.05 rad/s = 2.9 deg/s by default, as the Stribeck family's smoothing: the slope of the
gain in alpha_dot acts as a damping |u| mu_s Theta / v_eps that the integrators must resolve).
k is the loop's actuator gain (``actuator.gain``), applied before this stage.

Theta(t) [rad] is a schedule: ``wrap_rad`` until ``change_start_s``, then a linear change by
``wrap_change_rad`` over ``change_duration_s`` (0: a step), then held: constant (change 0), a ramp
or a step as the endoscope is bent during the run.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from tabjax.model.channel._base import ChannelStage


class CapstanParams(NamedTuple):
    """friction_coefficient mu_s (sheath-tendon, dimensionless); wrap_rad Theta_0 [rad];
    wrap_change_rad [rad], change_start_s [s], change_duration_s [s] (the schedule);
    smoothing_rate_rad_s v_eps [rad/s]."""

    friction_coefficient: float = 0.1
    wrap_rad: float = 3.141592653589793
    wrap_change_rad: float = 0.0
    change_start_s: float = 0.0
    change_duration_s: float = 0.0
    smoothing_rate_rad_s: float = 0.05


def wrap_angle(p: CapstanParams, t):
    """Theta(t) [rad]."""
    duration = p.change_duration_s
    ramp = jnp.where(duration > 0, (t - p.change_start_s) / jnp.where(duration > 0, duration, 1.0),
                     jnp.where(t >= p.change_start_s, 1.0, 0.0))
    return p.wrap_rad + p.wrap_change_rad * jnp.clip(ramp, 0.0, 1.0)


def gain(p: CapstanParams, u, t, alpha_dot):
    """The capstan factor exp(-mu_s Theta(t) sigma) at tendon force u and tip rate alpha_dot."""
    sigma = jnp.tanh(alpha_dot / p.smoothing_rate_rad_s) * jnp.sign(u)
    return jnp.exp(-p.friction_coefficient * wrap_angle(p, t) * sigma)


def init(p: CapstanParams, u):
    """No state."""
    return ()


def output(p: CapstanParams, state, u, ctx):
    """u_s [N]."""
    return u * gain(p, u, ctx.t, ctx.alpha_dot)


def advance(p: CapstanParams, state, u, ctx):
    """No state."""
    return ()


STAGE = ChannelStage(
    name="capstan",
    kind="sheath",
    description="sheath friction: capstan gain exp(-mu_s Theta(t) sigma), direction-dependent, wrap schedule",
    params_type=CapstanParams,
    init=init,
    output=output,
    advance=advance,
    positive=("smoothing_rate_rad_s",),
    nonnegative=("friction_coefficient", "wrap_rad", "change_duration_s"),
)
