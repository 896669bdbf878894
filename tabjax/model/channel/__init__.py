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
(:mod:`tabjax.model.components`). The sensing stage (kind ``sensing``) has parameters only: sampling and
latency are applied by the loop to the measured state (:mod:`tabjax.model.channel.sensing`), and
so is the force-sensing stage (kind ``force_sensing``) to the drive's force.
"""
from __future__ import annotations

import importlib
import pkgutil
from typing import Any, Callable, NamedTuple, Optional

from tabjax.model import components

KINDS = ("actuator", "sheath", "transmission", "sensing", "force_sensing")
FORCE_KINDS = ("actuator", "sheath", "transmission")


class StageContext(NamedTuple):
    """Where a stage is evaluated: t [s], alpha [rad], alpha_dot [rad/s], and ``elapsed`` [s],
    the time since the stage's state was last advanced (0 in continuous loops). ``linearized``
    (a Python bool) is True where an implicit integrator takes its Jacobian: a piecewise stage
    may then return its value with the slope of its active branch replaced by the one beyond
    its kink (:func:`slope_one`), so that a stiff loop through it stays in the matrix."""

    t: Any
    alpha: Any
    alpha_dot: Any
    elapsed: Any
    linearized: bool = False


class ChannelStage(NamedTuple):
    """A stage of the input channel; see the module docstring for each function's signature."""

    name: str
    kind: str
    description: str
    params_type: type
    init: Optional[Callable[..., Any]] = None
    output: Optional[Callable[..., Any]] = None
    advance: Optional[Callable[..., Any]] = None
    rate: Optional[Callable[..., Any]] = None
    positive: tuple = ()
    nonnegative: tuple = ()


class ChannelParams(NamedTuple):
    """The parameters of each kind of stage: ``actuator``, ``sheath``, ``transmission`` and
    ``sensing`` each hold the params of the stage of that kind the loop runs, or those of the
    shipped default (the transmission slot: () until one is chosen); ``force_sensing``: the
    force-sensing stage's params, None until it is named. Unused slots are ignored."""

    actuator: Any = None
    sheath: Any = None
    transmission: Any = ()
    sensing: Any = None
    force_sensing: Any = None


def slope_one(value, u):
    """``value`` with the derivative of ``u`` (slope 1 in the input): for the Jacobian of an
    implicit integrator through a stage whose slope is 0 on a branch (saturated, inside the band)."""
    import jax

    return u + jax.lax.stop_gradient(value - u)


def _discover() -> dict[str, ChannelStage]:
    found = {}
    for info in pkgutil.iter_modules(__path__):
        module = importlib.import_module(f"{__name__}.{info.name}")
        stage = getattr(module, "STAGE", None)
        if isinstance(stage, ChannelStage):
            found[stage.name] = stage
    return dict(sorted(found.items()))


def check(stage: ChannelStage) -> None:
    """ValueError unless ``stage``'s functions return what the loop expects, by one traced call
    (``jax.eval_shape``) with its default parameters."""
    import jax

    from tabjax.model import components

    if stage.kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {stage.kind!r}")
    if not isinstance(stage.params_type, type) or not hasattr(stage.params_type, "_fields"):
        raise ValueError(f"params_type must be a NamedTuple class, got {stage.params_type!r}")
    missing = [f for f in stage.positive + stage.nonnegative if f not in stage.params_type._fields]
    if missing:
        raise ValueError(f"positive/nonnegative name {', '.join(missing)}, not fields of {stage.params_type.__name__}")
    try:
        params = stage.params_type()
    except TypeError as exc:
        raise ValueError(f"params_type() must build the default parameters (every field with a default): {exc}") from None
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
    components.scalar("output", out[1])
    components.same_structure("advance's state", out[2], out[0])
    if stage.rate is not None:
        components.same_structure("rate", out[3], out[0])


STAGES = components.Registry("channel", "tabjax.transmissions", ChannelStage, _discover(), check, noun="stage")


def get(name) -> ChannelStage:
    """The stage ``name`` refers to (a name, ``file.py:ATTR``, ``module:ATTR`` or a ChannelStage:
    :mod:`tabjax.model.components`); one-line ValueError otherwise."""
    return STAGES.get(name)


def resolve(ref) -> str:
    """The name under which the stage ``ref`` refers to is registered."""
    return STAGES.resolve(ref)


def default_params() -> ChannelParams:
    """Every slot at its shipped stage's defaults (the transmission: none chosen)."""
    from tabjax.model.channel import actuator, capstan, sensing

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
