"""The input channel inside the loop: the force-path stages (:mod:`tabjax.model.channel`) run in
order on the (delayed) command, with ``actuator.gain`` applied before the sheath, and the
plant receives the last stage's output in place of mu.

A stage's state is *memory* advanced after every integrator step (in sampled loops, where the
command is held over the step, and for rate-independent stages in every loop), or, in
continuous loops, a state the plant's integrator carries (stages that give ``rate``). With no
force-path stage the plant receives ``gain * command``, the same arithmetic as without a
channel.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tabjax.model import channel as channel_models
from tabjax.model.channel import StageContext
from tabjax.model import controllers


class Path(NamedTuple):
    """The force-path stages of a loop: (kind, stage) in order, and which of them are integrated
    with the plant (continuous loops, stages with ``rate``)."""

    stages: tuple
    integrated: tuple


def path(cfg) -> Path:
    """The force-path stages of ``cfg`` (LoopConfig)."""
    stages = tuple((s.kind, s) for s in (channel_models.get(n) for n in cfg.channel)
                   if s.kind in channel_models.FORCE_KINDS)
    integrated = tuple(cfg.loop == "continuous" and s.rate is not None for _, s in stages)
    return Path(stages, integrated)


def has_sensing(cfg) -> bool:
    """True when ``cfg`` samples the tip through the sensing stage."""
    return any(channel_models.get(n).kind == "sensing" for n in cfg.channel)


def measures_drive(cfg) -> bool:
    """True when ``cfg``'s loop measures the drive's force (``Measurement.drive_force``): a
    sampled loop with the actuator stage whose controller reads it (``requires`` the actuator);
    for every other law the loop is the one it was without the measurement, operation for
    operation."""
    return (cfg.loop == "sampled" and "actuator" in controllers.get(cfg.controller).requires
            and any(kind == "actuator" for kind, _ in path(cfg).stages))


def has_force_sensing(cfg) -> bool:
    """True when ``cfg`` names the force-sensing stage (the drive's force with its own period,
    latency, noise and quantisation)."""
    return any(channel_models.get(n).kind == "force_sensing" for n in cfg.channel)


def drive_force(p: Path, params, states: tuple, command, ctx):
    """The drive's output force [N]: the actuator stage's output (the first stage) times the
    actuator gain, the force that enters the sheath."""
    kind, stage = p.stages[0]
    return params.actuator.gain * stage.output(_stage_params(params, kind), states[0], command, ctx)


def context(t, flow, elapsed, linearized: bool = False) -> StageContext:
    """The context of a stage at time t [s] on the plant state ``flow``."""
    return StageContext(t, flow.alpha, flow.alpha_dot, elapsed, linearized)


def _stage_params(params, kind):
    return getattr(params.channel, kind)


def apply(p: Path, params, states: tuple, command, ctx):
    """The force the plant receives [N]: ``gain * command`` through the stages (gain after the
    actuator, before the sheath)."""
    return chain(p, params, states, command, ctx)[0]


def _walk(p: Path, params, command, stage_input):
    """Run the stages in order on ``command``: ``stage_input(i, kind, stage, u)`` sees each
    stage's input u (the actuator gain applied after the actuator) and returns its output."""
    gain = params.actuator.gain
    u, gained = command, False
    for i, (kind, stage) in enumerate(p.stages):
        if kind != "actuator" and not gained:
            u, gained = gain * u, True
        u = stage_input(i, kind, stage, u)
    return u if gained else gain * u


def chain(p: Path, params, states: tuple, command, ctx):
    """(force [N], the inputs of each stage) with the actuator gain where it belongs."""
    inputs = []

    def through(i, kind, stage, u):
        inputs.append(u)
        return stage.output(_stage_params(params, kind), states[i], u, ctx)

    return _walk(p, params, command, through), tuple(inputs)


def init(p: Path, params, command, ctx) -> tuple:
    """Each stage's state at t = 0 for the first command (each stage given its first input)."""
    states = []
    at_rest = ctx._replace(elapsed=jnp.zeros_like(ctx.elapsed))

    def start(i, kind, stage, u):
        states.append(stage.init(_stage_params(params, kind), u))
        return stage.output(_stage_params(params, kind), states[-1], u, at_rest)

    _walk(p, params, command, start)
    return tuple(states)


def advance(p: Path, params, states: tuple, command, ctx) -> tuple:
    """The states at the end of an integrator step (``ctx`` at its end, elapsed = its length);
    states integrated with the plant are left to the integrator."""
    _, inputs = chain(p, params, states, command, ctx)
    return tuple(state if integrated else stage.advance(_stage_params(params, kind), state, u, ctx)
                 for (kind, stage), state, u, integrated in zip(p.stages, states, inputs, p.integrated))


def rates(p: Path, params, states: tuple, inputs: tuple, ctx) -> tuple:
    """d state / dt of the integrated stages given each stage's input (:func:`chain`'s second
    output); () for the others, whose state is not integrated."""
    return tuple(stage.rate(_stage_params(params, kind), state, u, ctx) if integrated else ()
                 for (kind, stage), state, u, integrated in zip(p.stages, states, inputs, p.integrated))


def split(p: Path, states: tuple) -> tuple[tuple, tuple]:
    """(integrated states, memory states), each with () in the other's places."""
    integrated = tuple(s if i else () for s, i in zip(states, p.integrated))
    memory = tuple(() if i else s for s, i in zip(states, p.integrated))
    return integrated, memory


def join(p: Path, integrated: tuple, memory: tuple) -> tuple:
    """The states from :func:`split`'s two parts."""
    return tuple(a if i else b for a, b, i in zip(integrated, memory, p.integrated))


def lines_for(cfg, params):
    """``cfg`` with delay and latency lines long enough for the values in ``params`` (concrete
    arrays: a batch's largest delay_steps and latency_samples); never shorter than they were."""
    traced = lambda x: isinstance(x, jax.core.Tracer)  # values unseen (under jit): cfg as given
    updates = {}
    if traced(params.actuator.delay_steps):
        return cfg
    delay = np.max(np.asarray(params.actuator.delay_steps, float), initial=0.0)
    if delay > cfg.max_delay_steps:
        updates["max_delay_steps"] = int(delay)
    latencies = []
    if has_sensing(cfg) and hasattr(params.channel.sensing, "latency_samples"):
        latencies.append(params.channel.sensing.latency_samples)
    if has_force_sensing(cfg) and hasattr(params.channel.force_sensing, "latency_samples"):
        latencies.append(params.channel.force_sensing.latency_samples)
    for value in latencies:
        if traced(value):
            continue
        latency = np.max(np.asarray(value, float), initial=0.0)
        if latency > updates.get("max_latency_steps", cfg.max_latency_steps):
            updates["max_latency_steps"] = int(latency)
    return dataclasses.replace(cfg, **updates) if updates else cfg
