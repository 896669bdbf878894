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
this package that defines ``MODEL = FrictionModel(...)``; it is found by name automatically.
"""
from __future__ import annotations

import importlib
import pkgutil
from typing import Any, Callable, NamedTuple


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


def _discover() -> dict[str, FrictionModel]:
    models = {}
    for info in pkgutil.iter_modules(__path__):
        module = importlib.import_module(f"{__name__}.{info.name}")
        model = getattr(module, "MODEL", None)
        if isinstance(model, FrictionModel):
            models[model.name] = model
    return dict(sorted(models.items()))


MODELS: dict[str, FrictionModel] = _discover()


def get(name: str) -> FrictionModel:
    """The friction model called ``name``; ValueError listing the known ones otherwise."""
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"friction: unknown model {name!r}; known: {', '.join(MODELS)}") from None
