"""The input channel: what lies between the controller's command and the tip.

The paper applies the controller's mu to the plant exactly and at once. A real tendon-sheath
tip has, in this order: a computation delay (``actuator.delay_steps``, a ring buffer in the
loop), an **actuator** (saturation, first-order lag, rate limit), the **sheath**'s
direction-dependent capstan gain, a **transmission** hysteresis from the proximal to the distal
end (play operator, backlash-like hysteresis, Bouc-Wen), and the **sensing** of the tip angle
(sample period, latency). Each stage is off unless the loop names it (``LoopConfig.channel``);
all off is the paper, bit for bit. With the actuator on, the drive's output force (after the
actuator and its gain, before the sheath: what a load cell at the motor end reads) is a
measurement too for a law that reads it, ``Measurement.drive_force``, sampled like the tip or by the **force_sensing**
stage's own period, latency, noise and quantisation (:mod:`tabjax.model.channel.force_sensing`).

A force-path stage (kinds ``actuator``, ``sheath``, ``transmission``) is a :class:`ChannelStage`:
a params pytree type plus pure functions of (params, state, input u [N], context):

    init(params, u) -> state                   # at t = 0, given the stage's first input
    output(params, state, u, ctx) -> y [N]     # the stage's output now
    advance(params, state, u, ctx) -> state    # the state at the end of an integrator step
    rate(params, state, u, ctx) -> d state/dt  # optional: a state integrated with the plant

``ctx`` is a :class:`StageContext`: the time t [s], the tip's alpha [rad] and alpha_dot [rad/s],
and ``elapsed`` [s], the time since the state was last advanced. In sampled loops the input of
every stage is held over an integrator step (the command is a zero-order hold), so ``output``
and ``advance`` may use the exact solution over ``elapsed`` (the actuator does). In continuous
loops (the comparators, integrated by ROS2) a stage that gives ``rate`` has its state
integrated with the plant and ``ctx.elapsed`` is 0; a stage without ``rate`` is a
rate-independent operator on its input's path (the hysteresis models), advanced after every
integrator step in both loops. ``positive`` / ``nonnegative`` name the params fields that must be
> 0 / >= 0 (checked outside jit, one line naming the leaf).

Adding a stage is one new module in this package that defines ``STAGE = ChannelStage(...)``;
it is found by name; outside the package, a file or module defining one is named by reference
(``my_stage.py:DEADZONE``) or installed as a ``tabjax.transmissions`` entry point
(:mod:`tabjax._registry`). The sensing stage (kind ``sensing``) has parameters only: sampling and
latency are applied by the loop to the measured state (:mod:`tabjax.model.channel.sensing`), and
so is the force-sensing stage (kind ``force_sensing``) to the drive's force.
"""
from __future__ import annotations

import jax

import tabjax._registry as registry
from tabjax.model.channel import actuator, capstan, sensing
from tabjax.model.channel._base import (  # noqa: F401  (re-exported: the channel's types)
    FORCE_KINDS, KINDS, ChannelParams, ChannelStage, StageContext, slope_one)


def check(stage: ChannelStage) -> None:
    """ValueError unless ``stage``'s functions return what the loop expects, by one traced call
    (``jax.eval_shape``) with its default parameters."""
    if stage.kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {stage.kind!r}")
    registry.named_tuple_class(stage, "params_type")
    registry.fields_of(stage.positive + stage.nonnegative, stage.params_type, "positive/nonnegative name")
    params = registry.defaults(stage, "params_type", "parameters")
    if stage.kind in ("sensing", "force_sensing"):
        return
    for field in ("init", "output", "advance"):
        if not callable(getattr(stage, field)):
            raise ValueError(f"a {stage.kind} stage gives {field} (a function), got {getattr(stage, field)!r}")

    def probe(params, u, t, alpha, alpha_dot, elapsed):
        ctx = StageContext(t, alpha, alpha_dot, elapsed)
        state = stage.init(params, u)
        out = (state, stage.output(params, state, u, ctx), stage.advance(params, state, u, ctx))
        return out + ((stage.rate(params, state, u, ctx),) if stage.rate is not None else ())

    out = jax.eval_shape(probe, params, 1.0, 0.0, 0.35, 0.0, 1e-5)
    registry.scalar("output", out[1])
    registry.same_structure("advance's state", out[2], out[0])
    if stage.rate is not None:
        registry.same_structure("rate", out[3], out[0])


STAGES = registry.Registry("channel", "tabjax.transmissions", ChannelStage,
                           registry.discover(__name__, "STAGE", ChannelStage), check, noun="stage")


def get(name) -> ChannelStage:
    """The stage ``name`` refers to (a name, ``file.py:ATTR``, ``module:ATTR`` or a ChannelStage:
    :mod:`tabjax._registry`); one-line ValueError otherwise."""
    return STAGES.get(name)


def resolve(ref) -> str:
    """The name under which the stage ``ref`` refers to is registered."""
    return STAGES.resolve(ref)


def default_params() -> ChannelParams:
    """Every slot at its shipped stage's defaults (the transmission: none chosen)."""
    return ChannelParams(actuator.ActuatorParams(), capstan.CapstanParams(), (), sensing.SensingParams())


def ordered(names) -> tuple:
    """The stage names in the channel's order (actuator, sheath, transmission, sensing);
    ValueError for an unknown name or two stages of one kind."""
    stages = [get(n) for n in names]
    kinds = [s.kind for s in stages]
    for kind in set(kinds):
        if kinds.count(kind) > 1:
            twice = [s.name for s in stages if s.kind == kind]
            raise ValueError(f"channel: at most one {kind} stage, got {', '.join(twice)}")
    return tuple(s.name for s in sorted(stages, key=lambda s: KINDS.index(s.kind)))


def with_stage_params(params: ChannelParams, names) -> ChannelParams:
    """``params`` whose slots hold params of the named stages' types (defaults where a slot
    holds another type)."""
    for name in names:
        stage = get(name)
        if not isinstance(getattr(params, stage.kind), stage.params_type):
            params = params._replace(**{stage.kind: stage.params_type()})
    return params


__all__ = ["FORCE_KINDS", "KINDS", "ChannelParams", "ChannelStage", "StageContext", "slope_one", "check", "STAGES", "get", "resolve", "default_params", "ordered", "with_stage_params"]
