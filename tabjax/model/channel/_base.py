"""The types of the input channel that its stages are built of (:mod:`tabjax.model.channel`
describes them): the kinds of stage, a stage, where it is evaluated, the parameters of each kind."""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax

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
    return u + jax.lax.stop_gradient(value - u)
