"""Friction models: the unknown force F_f [N] that enters the plant as ``mu - F_f``.

A friction model is a :class:`FrictionModel`: a params pytree type plus pure functions,

    prepare(params) -> params                              # once per rollout (default: identity)
    init(params) -> state                                  # () for static friction
    force(params, state, t, alpha, alpha_dot) -> F_f [N]
    rate(params, state, t, alpha, alpha_dot) -> d state / dt

with t [s], alpha [rad], alpha_dot [rad/s]. ``positive`` names the params fields that must be
> 0 (validation refuses 0 or less, one line naming the field): the ones the force or the rate
divides by. Dynamic models (LuGre, Dahl) keep their internal
state in the rollout carry and integrate it with the plant. Adding a model is one new module in
this package that defines ``MODEL = FrictionModel(...)``; it is found by name automatically. Outside
the package, a file or module defining one is named by reference (``my_friction.py:COULOMB``) or
installed as a ``tabjax.frictions`` entry point (:mod:`tabjax._registry`).
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax

import tabjax._registry as registry


class FrictionModel(NamedTuple):
    """A friction family: see the module docstring for the signature of each function."""

    name: str
    description: str
    params_type: type
    init: Callable[[Any], Any]
    force: Callable[..., Any]
    rate: Callable[..., Any]
    prepare: Callable[[Any], Any] = lambda params: params
    positive: tuple = ()   # params fields that must be > 0 (divisors: 0 would turn a finite state into NaN)


def no_state(params):
    """init for static (memoryless) friction: an empty state."""
    return ()


def no_rate(params, state, t, alpha, alpha_dot):
    """rate for static friction: the empty state does not evolve."""
    return ()


def check(model: FrictionModel) -> None:
    """ValueError unless ``model``'s functions return what the loop expects, by one traced call
    (``jax.eval_shape``) with its default parameters."""
    registry.functions(model, ("init", "force", "rate", "prepare"))
    registry.named_tuple_class(model, "params_type")
    registry.fields_of(model.positive, model.params_type, "positive names")
    params = registry.defaults(model, "params_type", "parameters")

    def probe(params, t, alpha, alpha_dot):
        prepared = model.prepare(params)
        state = model.init(prepared)
        return prepared, state, model.force(prepared, state, t, alpha, alpha_dot), model.rate(prepared, state, t, alpha, alpha_dot)

    prepared, state, force, rate = jax.eval_shape(probe, params, 0.0, 0.35, 0.0)
    registry.scalar("force", force)
    registry.same_structure("rate", rate, state)


MODELS = registry.Registry("friction", "tabjax.frictions", FrictionModel,
                           registry.discover(__name__, "MODEL", FrictionModel), check, noun="model")


def get(name) -> FrictionModel:
    """The friction model ``name`` refers to (a name, ``file.py:ATTR``, ``module:ATTR`` or a
    FrictionModel: :mod:`tabjax._registry`); one-line ValueError otherwise."""
    return MODELS.get(name)


def resolve(ref) -> str:
    """The name under which the friction model ``ref`` refers to is registered."""
    return MODELS.resolve(ref)


__all__ = ["FrictionModel", "no_state", "no_rate", "check", "MODELS", "get", "resolve"]
