"""A logged command replayed open loop through the channel and the plant (``tabjax identify``).

The loop's own pieces do the work: the computation delay (the command of ``d`` samples ago, 0
before the first one), the force-path stages of the channel (:mod:`tabjax.sim.channel`: their
memory is set from the first command and advanced after every plant step, as in a sampled
loop), the friction family and the plant (:mod:`tabjax.model.plant`), integrated by the
configuration's integrator in steps of T / substeps with the command held over each period.

Multiple shooting: the log is cut into segments of ``segment_samples`` samples, and at the first
sample of segment j the plant's state is replaced by the given (alpha_0j, alpha_dot_0j); the
channel's memory and any friction state run on across the boundary (they are driven by the
command, and carry no drift). :func:`replay` returns the predicted angle at every sample and,
for each segment but the last, the state its prediction reaches at the next segment's first
sample: the continuity terms compare it with that segment's own start.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from tabjax.model import plant
from tabjax.sim import channel, integrators
from tabjax.sim.integrators import Flow
from tabjax.sim.params import LoopConfig, Params


class Replay(NamedTuple):
    """alpha: (n,) predicted angle [rad] at each sample; reached: (segments - 1, 2) the state
    (alpha [rad], alpha_dot [rad/s]) each segment's prediction reaches at the next one's start."""

    alpha: jax.Array
    reached: jax.Array


def check_replayable(cfg: LoopConfig) -> None:
    """ValueError for what a replay cannot take: a sensing stage (the log is what was sensed)."""
    if channel.has_sensing(cfg):
        raise ValueError("channel: a replay compares the logged angle itself; drop the sensing stage")


def delayed_command(command, k, delay):
    """The command the plant receives at sample k: command[k - delay], 0 before the first one."""
    lag = jnp.asarray(delay).astype(jnp.int32)
    return jnp.where(k >= lag, command[jnp.maximum(k - lag, 0)], jnp.zeros_like(command[0]))


def replay(cfg: LoopConfig, params: Params, command, delay, starts, segment_samples: int) -> Replay:
    """Replay ``command`` ((n,) [N], one value per control period T = ``timing.control_period_s``)
    with computation delay ``delay`` (integer samples, may be traced), restarting the plant at
    every ``segment_samples`` samples from ``starts`` ((segments, 2): alpha [rad], alpha_dot
    [rad/s]). Differentiable in every float leaf of ``params`` and in ``starts``."""
    check_replayable(cfg)
    params = params._replace(friction=cfg.friction_model.prepare(params.friction))
    fmodel = cfg.friction_model
    force_path = channel.path(cfg)
    increment = integrators.INTEGRATORS[cfg.integrator]
    T = params.timing.control_period_s
    h = T / cfg.substeps
    n = command.shape[0]
    dtype = command.dtype
    zero = jnp.zeros((), dtype)
    y0 = Flow(starts[0, 0], starts[0, 1], fmodel.init(params.friction))
    ctx0 = channel.context(zero, y0, zero)
    memory0 = channel.init(force_path, params, delayed_command(command, 0, delay), ctx0)

    def rhs_for(mem, u_command, t_step):
        def rhs(tt, z, linearized=False):
            if force_path.stages:
                u = channel.apply(force_path, params, mem, u_command, channel.context(tt, z, tt - t_step, linearized))
            else:
                u = params.actuator.gain * u_command
            friction = fmodel.force(params.friction, z.extra, tt, z.alpha, z.alpha_dot)
            a = plant.acceleration(params.plant, z.alpha, z.alpha_dot, u, friction)
            return Flow(z.alpha_dot, a, fmodel.rate(params.friction, z.extra, tt, z.alpha, z.alpha_dot))
        return integrators.Linearized(rhs, functools.partial(rhs, linearized=True)) if force_path.stages else rhs

    def one_period(y, mem, u_command, t):
        def sub(i, state):
            z, m = state
            t_step = t + i * h
            z_new = integrators.add(z, increment(rhs_for(m, u_command, t_step), t_step, z, h))
            if force_path.stages:
                m = channel.advance(force_path, params, m, u_command,
                                    channel.context(t_step + h, z_new, h))
            return z_new, m
        if cfg.substeps == 1:
            return sub(0, (y, mem))
        return lax.fori_loop(0, cfg.substeps, sub, (y, mem))

    def body(carry, k):
        y, mem = carry
        restart = (k % segment_samples) == 0
        s = starts[k // segment_samples]
        before = jnp.stack([y.alpha, y.alpha_dot])
        y = y._replace(alpha=jnp.where(restart, s[0], y.alpha), alpha_dot=jnp.where(restart, s[1], y.alpha_dot))
        u_command = delayed_command(command, k, delay)
        t = k.astype(dtype) * T
        y_next, mem_next = one_period(y, mem, u_command, t)
        return (y_next, mem_next), (y.alpha, before)

    _, (alpha, before) = lax.scan(body, (y0, memory0), jnp.arange(n))
    boundaries = jnp.arange(1, starts.shape[0]) * segment_samples
    return Replay(alpha, before[boundaries])


def segment_count(n: int, segment_samples: int) -> int:
    """The number of segments of ``segment_samples`` samples (the last one may be shorter)."""
    return -(-n // segment_samples)
