"""Controllers as small init/step pairs over pytrees (the way optax writes its transformations).

A :class:`Controller` bundles pure functions of (gains, nominal model, state, measurement,
reference sample):

    prepare(gains, nominal) -> prepared            # once per rollout, e.g. LQR's Riccati gain
    init(prepared, nominal) -> state               # a NamedTuple of arrays
    step(prepared, nominal, state, meas, ref, period_s) -> (state, mu [N], friction_estimate [N])

``step`` is the sampled-data law: it runs every control period and its mu is held (zero-order
hold). Continuous-time laws (the paper's comparators) also give

    output(prepared, nominal, state, meas, ref) -> mu [N]
    rate(prepared, nominal, state, meas, ref) -> d state / dt

so that the rollout can integrate them together with the plant (``loop="continuous"``); their
``step`` is derived from these by :func:`sampled_from_continuous`. A sliding-mode law may give

    diagnostics(prepared, nominal, state, meas, ref) -> {sliding_surface, boundary_layer,
        fuzzy_term, alpha_dot_a, alpha_ddot_a, robust_gain}

for the Lyapunov diagnostics of the rollout (LoopConfig.lyapunov). Adding a controller is one new
module in this package that defines ``CONTROLLER = Controller(...)``, or, outside the package, a
file or module that defines one, named by reference (``my_laws.py:PD_TDE``, ``mypkg.laws:STA``)
or installed as a ``tabjax.controllers`` entry point (:mod:`tabjax._registry`).
"""
from __future__ import annotations

import jax

import tabjax._registry as registry
from tabjax.model import channel
from tabjax.model.controllers import switch
from tabjax.model.controllers._base import (  # noqa: F401  (re-exported: the laws' types)
    Controller, Measurement, identity_prepare, sampled_from_continuous, tracking_errors)
from tabjax.model.plant import PlantParams
from tabjax.model._references import ReferenceSample


DIAGNOSTIC_KEYS = ("sliding_surface", "boundary_layer", "fuzzy_term", "alpha_dot_a", "alpha_ddot_a", "robust_gain")


def check(ctrl: Controller) -> None:
    """ValueError unless ``ctrl``'s functions return what the loop expects, by one traced call
    (``jax.eval_shape``, nothing computed) with its default gains and the paper's nominal model."""

    registry.functions(ctrl, ("prepare", "init", "step"))
    if (ctrl.output is None) != (ctrl.rate is None):
        raise ValueError("a continuous-time law gives both output and rate (or neither)")
    registry.named_tuple_class(ctrl, "gains_type")
    follows = ctrl.follows
    if not (isinstance(follows, tuple) and all(isinstance(p, tuple) and len(p) == 2 and all(isinstance(x, str) for x in p)
                                               and p[0].startswith("gains.") for p in follows)):
        raise ValueError(f"follows must be a tuple of ('gains.LEAF', 'PARAMS.LEAF') pairs, got {follows!r}")

    if not (isinstance(ctrl.requires, tuple) and all(k in channel.KINDS for k in ctrl.requires)):
        raise ValueError(f"requires must be a tuple of channel stage kinds ({', '.join(channel.KINDS)}), "
                         f"got {ctrl.requires!r}")
    if ctrl.settings is not None and not isinstance(ctrl.settings, dict):
        raise ValueError(f"settings must be a dict of tabjax.Settings fields or None, got {type(ctrl.settings).__name__}")
    gains = registry.defaults(ctrl, "gains_type", "gains")

    def probe(gains, nominal, alpha, zero, period_s):
        prepared = ctrl.prepare(gains, nominal)
        state = ctrl.init(prepared, nominal)
        meas = Measurement(zero, alpha, zero, zero)
        ref = ReferenceSample(alpha, zero, zero)
        out = ctrl.step(prepared, nominal, state, meas, ref, period_s)
        continuous = (ctrl.output(prepared, nominal, state, meas, ref),
                      ctrl.rate(prepared, nominal, state, meas, ref)) if ctrl.continuous else None
        diag = ctrl.diagnostics(prepared, nominal, state, meas, ref) if ctrl.diagnostics is not None else None
        return state, out, continuous, diag

    state, out, continuous, diag = jax.eval_shape(probe, gains, PlantParams(), 0.35, 0.0, 1e-5)
    if not isinstance(out, tuple) or len(out) != 3:
        raise ValueError(f"step must return (state, mu, friction_estimate), got {registry.describe_tree(out)}")
    registry.same_structure("step's new state", out[0], state)
    registry.scalar("step's mu", out[1])
    registry.scalar("step's friction_estimate", out[2])
    if continuous is not None:
        registry.scalar("output", continuous[0])
        registry.same_structure("rate", continuous[1], state)
    if diag is not None:
        if not isinstance(diag, dict) or set(diag) != set(DIAGNOSTIC_KEYS):
            raise ValueError(f"diagnostics must return a dict with the keys {', '.join(DIAGNOSTIC_KEYS)}")


PAPER_ORDER = ("afsmc", "pid", "smpi", "lqr")
CONTROLLERS = registry.Registry("controller", "tabjax.controllers", Controller,
                                registry.discover(__name__, "CONTROLLER", Controller), check)


def get(name: str | Controller) -> Controller:
    """The controller ``name`` refers to.

    Args:
        name: a registered name, a reference ``file.py:ATTR`` or ``module:ATTR``
            (tabjax/_registry.py), a Controller object, or the switch between laws
            ``"pid|smpi|lqr"`` (:mod:`tabjax.model.controllers.switch`).

    Raises:
        ValueError: one line (with the closest known name, where there is one).
    """
    if isinstance(name, str) and "|" in name:  # a switch between laws, built on first use

        return switch.build(name)
    return CONTROLLERS.get(name)


def resolve(ref) -> str:
    """The name under which the controller ``ref`` refers to is registered (see :func:`get`)."""
    if isinstance(ref, str) and "|" in ref:
        switch_ctrl = get(ref)
        return switch_ctrl.name
    return CONTROLLERS.resolve(ref)


__all__ = ["Controller", "Measurement", "identity_prepare", "sampled_from_continuous", "tracking_errors", "DIAGNOSTIC_KEYS", "check", "PAPER_ORDER", "CONTROLLERS", "get", "resolve"]
