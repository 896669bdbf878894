"""The proximal actuator (motor and drive): saturation, first-order lag and rate limit.

    tau_a u_dot = sat(mu_c) - u,   sat(x) = clip(x, -u_max, u_max),   |u_dot| <= r_max

u [N] is the force the drive delivers to the tendon. ``time_constant_s`` tau_a = 0 makes the
actuator a pure saturation (u = sat(mu_c)); ``force_limit_N`` u_max = 0 and ``rate_limit_N_s``
r_max = 0 mean no limit. A finite rate limit acts through the lag (it bounds tau_a's rate), so it
needs tau_a > 0.

Sampled loops hold mu_c over each integrator step, so :func:`output` is the exact solution:
a ramp at r_max while the lag would ask for more, then the exponential approach to sat(mu_c).
Continuous loops integrate the same law (:func:`rate`) with the plant. u(0) = 0: the drive is at
rest before the first command.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from tabjax.model.channel._base import ChannelStage, slope_one


class ActuatorParams(NamedTuple):
    """time_constant_s tau_a [s] (0: no lag); force_limit_N u_max [N] (0: none);
    rate_limit_N_s r_max [N/s] (0: none)."""

    time_constant_s: float = 0.0
    force_limit_N: float = 0.0
    rate_limit_N_s: float = 0.0


class ActuatorState(NamedTuple):
    """u: the delivered force [N]."""

    u: float


def saturate(p: ActuatorParams, command):
    """clip(command, -u_max, u_max), or the command where u_max = 0."""
    limit = p.force_limit_N
    return jnp.where(limit > 0, jnp.clip(command, -limit, limit), command)


def _safe(x, on):
    return jnp.where(on, x, jnp.ones_like(x))


def lagged(p: ActuatorParams, u0, target, elapsed):
    """u after ``elapsed`` [s] from u0 under a held target: the exact solution of
    u_dot = clip((target - u) / tau, -r, r)."""
    tau, r = p.time_constant_s, p.rate_limit_N_s
    has_lag, limited = tau > 0, r > 0
    tau_s = _safe(tau, has_lag)
    r_s = _safe(r, limited)
    gap = target - u0
    direction = jnp.sign(gap)
    # while |gap| > r tau the rate limit binds: a ramp at r, for t1 = |gap| / r - tau
    t1 = jnp.where(limited, jnp.maximum(jnp.abs(gap) / r_s - tau_s, 0.0), 0.0)
    ramp = u0 + direction * r_s * jnp.minimum(elapsed, t1)
    start = jnp.where(limited & (t1 > 0), target - direction * r_s * tau_s, u0)
    decay = target + (start - target) * jnp.exp(-jnp.maximum(elapsed - t1, 0.0) / tau_s)
    u = jnp.where(elapsed < t1, ramp, decay)
    return jnp.where(has_lag, u, target)


def init(p: ActuatorParams, u) -> ActuatorState:
    """At rest: u = 0 (with no lag the output is sat(mu_c) whatever the state)."""
    return ActuatorState(jnp.zeros_like(u))


def output(p: ActuatorParams, state: ActuatorState, command, ctx):
    """u [N] after ctx.elapsed under the held command (for an implicit integrator's Jacobian, the
    saturation with slope 1 beyond the limit too)."""
    target = saturate(p, command)
    return lagged(p, state.u, slope_one(target, command) if ctx.linearized else target, ctx.elapsed)


def advance(p: ActuatorParams, state: ActuatorState, command, ctx) -> ActuatorState:
    """The state after ctx.elapsed."""
    return ActuatorState(output(p, state, command, ctx))


def rate(p: ActuatorParams, state: ActuatorState, command, ctx) -> ActuatorState:
    """u_dot [N/s] = clip((sat(mu_c) - u) / tau, -r, r); 0 without a lag (u is then sat(mu_c))."""
    tau, r = p.time_constant_s, p.rate_limit_N_s
    has_lag = tau > 0
    target = saturate(p, command)
    u_dot = ((slope_one(target, command) if ctx.linearized else target) - state.u) / _safe(tau, has_lag)
    u_dot = jnp.where(r > 0, jnp.clip(u_dot, -r, r), u_dot)
    return ActuatorState(jnp.where(has_lag, u_dot, 0.0))


STAGE = ChannelStage(
    name="actuator",
    kind="actuator",
    description="proximal drive: saturation, first-order lag, rate limit",
    params_type=ActuatorParams,
    init=init,
    output=output,
    advance=advance,
    rate=rate,
    nonnegative=("time_constant_s", "force_limit_N", "rate_limit_N_s"),
)
