"""A logged command replayed open loop through the channel and the plant (``tabjax identify``).

The loop's own pieces do the work: the computation delay (the command of ``d`` samples ago, 0
before the first one), the force-path stages of the channel (:mod:`tabjax.sim._channel`: their
memory is set from the first command and advanced after every plant step, as in a sampled
loop), the friction family and the plant (:mod:`tabjax.model.plant`), integrated by the
configuration's integrator in steps of T / substeps with the command held over each period.

Multiple shooting: the log is cut into segments of ``segment_samples`` samples, and at the first
sample of segment j the plant's state is replaced by the given (alpha_0j, alpha_dot_0j); the
channel's memory runs on across the boundary (it is driven by the command, and carries no
drift), and a friction family with a state starts each segment from its initial state (an
approximation for LuGre and Dahl: the bristle state rebuilds within a displacement of about
F / sigma_0, 1e-4 rad at 0.1 N and the default sigma_0 = 1000 N/rad). :func:`replay` returns the predicted angle at every sample and,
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
from tabjax.sim import _channel as channel, _integrators as integrators
from tabjax.sim._integrators import Flow
from tabjax.sim._params import LoopConfig, Params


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


def _rhs_for(cfg, params, force_path, mem, u_command, t_step):
    fmodel = cfg.friction_model

    def rhs(tt, z, linearized=False):
        if force_path.stages:
            u = channel.apply(force_path, params, mem, u_command, channel.context(tt, z, tt - t_step, linearized))
        else:
            u = params.actuator.gain * u_command
        friction = fmodel.force(params.friction, z.extra, tt, z.alpha, z.alpha_dot)
        a = plant.acceleration(params.plant, z.alpha, z.alpha_dot, u, friction)
        return Flow(z.alpha_dot, a, fmodel.rate(params.friction, z.extra, tt, z.alpha, z.alpha_dot))
    return integrators.Linearized(rhs, functools.partial(rhs, linearized=True)) if force_path.stages else rhs


def _period(cfg, params, force_path, y, mem, u_command, t, h):
    """The plant and the channel's memory over one control period under a held command."""
    increment = integrators.INTEGRATORS[cfg.integrator]

    def sub(i, state):
        z, m = state
        t_step = t + i * h
        z_new = integrators.add(z, increment(_rhs_for(cfg, params, force_path, m, u_command, t_step), t_step, z, h))
        if force_path.stages:
            m = channel.advance(force_path, params, m, u_command, channel.context(t_step + h, z_new, h))
        return z_new, m

    return lax.fori_loop(0, cfg.substeps, sub, (y, mem), unroll=True)


def channel_memory(cfg, params, command, delay, alpha, alpha_dot, segment_samples: int):
    """The channel's memory at each segment's first sample (a tree with a leading axis of
    segments): the stages run alone on the delayed command over the whole log, advanced one
    period at a time (exact for a held command: the drive's exponential and ramp compose, and
    the hysteresis operators are rate-independent) with the plant's state in their context
    taken from ``alpha``, ``alpha_dot`` (n,) (the log's: only the sheath's capstan reads it)."""
    force_path = channel.path(cfg)
    if not force_path.stages:
        return ()
    T = params.timing.control_period_s
    dtype = command.dtype
    zero = jnp.zeros((), dtype)
    ctx0 = channel.StageContext(zero, alpha[0], alpha_dot[0], zero)
    memory0 = channel.init(force_path, params, delayed_command(command, 0, delay), ctx0)

    def body(mem, k):
        t_end = (k + 1).astype(dtype) * T
        ctx = channel.StageContext(t_end, alpha[k], alpha_dot[k], T)
        return channel.advance(force_path, params, mem, delayed_command(command, k, delay), ctx), mem

    _, history = lax.scan(body, memory0, jnp.arange(command.shape[0]))
    starts = jnp.arange(segment_count(command.shape[0], segment_samples)) * segment_samples
    return jax.tree_util.tree_map(lambda x: x[starts], history)


def segment(cfg: LoopConfig, params: Params, command, delay, start, memory, j, segment_samples: int):
    """Segment j of a replay: (the angle [rad] at its ``segment_samples`` samples, the state
    (alpha, alpha_dot) it reaches after them, the channel's memory then), from ``start`` (alpha
    [rad], alpha_dot [rad/s]) and the channel's ``memory`` there. ``params`` must be prepared
    (:func:`prepared`)."""
    fmodel = cfg.friction_model
    force_path = channel.path(cfg)
    T = params.timing.control_period_s
    h = T / cfg.substeps
    n = command.shape[0]
    dtype = command.dtype
    y0 = Flow(start[0], start[1], fmodel.init(params.friction))

    def body(carry, i):
        y, m = carry
        k = j * segment_samples + i
        u_command = delayed_command(command, jnp.minimum(k, n - 1), delay)
        y_next, m_next = _period(cfg, params, force_path, y, m, u_command, k.astype(dtype) * T, h)
        return (y_next, m_next), y.alpha

    (y_end, m_end), path_alpha = lax.scan(body, (y0, memory), jnp.arange(segment_samples))
    return path_alpha, jnp.stack([y_end.alpha, y_end.alpha_dot]), m_end


def prepared(cfg: LoopConfig, params: Params) -> Params:
    """``params`` with the friction family's once-per-rollout values computed."""
    check_replayable(cfg)
    return params._replace(friction=cfg.friction_model.prepare(params.friction))


def replay(cfg: LoopConfig, params: Params, command, delay, starts, segment_samples: int,
           alpha=None, alpha_dot=None) -> Replay:
    """Replay ``command`` ((n,) [N], one value per control period T = ``timing.control_period_s``)
    with computation delay ``delay`` (integer samples, may be traced), each segment of
    ``segment_samples`` samples started from ``starts`` ((segments, 2): alpha [rad], alpha_dot
    [rad/s]) and from the channel's memory there (:func:`channel_memory`, whose context is
    ``alpha``, ``alpha_dot`` (n,), by default the starts held over each segment). The segments
    run side by side (vmapped). A friction family with a state starts each segment from its
    initial state. Differentiable in every float leaf of ``params`` and in ``starts``."""
    params = prepared(cfg, params)
    n = command.shape[0]
    if alpha is None:
        alpha = jnp.repeat(starts[:, 0], segment_samples)[:n]
        alpha_dot = jnp.repeat(starts[:, 1], segment_samples)[:n]
    memory = channel_memory(cfg, params, command, delay, alpha, alpha_dot, segment_samples)
    run = functools.partial(segment, cfg, params, command, delay, segment_samples=segment_samples)
    path_alpha, ends, _ = jax.vmap(run)(starts, memory, jnp.arange(starts.shape[0]))
    return Replay(path_alpha.reshape(-1)[:n], ends[:-1])


def segment_count(n: int, segment_samples: int) -> int:
    """The number of segments of ``segment_samples`` samples (the last one may be shorter)."""
    return -(-n // segment_samples)
