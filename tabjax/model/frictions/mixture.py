"""A friction family chosen per rollout by data: F_f = scale * F_family.

The params hold one component of every other friction model (found like all models: a new
module joins the mixture by itself) and ``family``, the index of the active one in
``FAMILIES``. All components are evaluated and the active one is selected, so one compiled
program serves rollouts of different families side by side (Monte Carlo over families, the
paper's experiments as one sweep). Only the active component's state moves.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

import tabjax._registry as registry
from tabjax.model.frictions import FrictionModel
from tabjax.model._arrays import select_by_index

COMPONENTS = registry.discover(__package__, "MODEL", FrictionModel, skip=(__name__.rpartition(".")[2],))  # all but itself
FAMILIES = tuple(COMPONENTS)

MixtureParams = NamedTuple("MixtureParams", [("family", int), ("scale", float)]
                           + [(name, model.params_type) for name, model in COMPONENTS.items()])
MixtureParams.__new__.__defaults__ = (FAMILIES.index("sinusoid"), 1.0) + tuple(
    model.params_type() for model in COMPONENTS.values())
MixtureParams.__doc__ = (f"family: index into {FAMILIES}; scale: multiplies the active force "
                         "[dimensionless]; one params field per family.")


def family_index(name: str) -> int:
    """Index of a family name in FAMILIES; ValueError listing them otherwise."""
    if name not in FAMILIES:
        raise ValueError(f"friction.family: unknown family {name!r}; known: {', '.join(FAMILIES)}")
    return FAMILIES.index(name)


def prepare(p):
    """Prepare every component."""
    return p._replace(**{name: model.prepare(getattr(p, name)) for name, model in COMPONENTS.items()})


def init(p):
    """A tuple of every component's state."""
    return tuple(model.init(getattr(p, name)) for name, model in COMPONENTS.items())


def rate(p, state, t, alpha, alpha_dot):
    """Every component's state rate, zero for the components that are not the rollout's family:
    their states stay at their initial values, so a family that is not active (its parameters
    are carried all the same) cannot drive the rollout's state non-finite."""
    def only_if_active(index, rates):
        return jax.tree_util.tree_map(lambda r: jnp.where(p.family == index, r, jnp.zeros_like(r)), rates)

    return tuple(only_if_active(i, model.rate(getattr(p, name), s, t, alpha, alpha_dot))
                 for i, ((name, model), s) in enumerate(zip(COMPONENTS.items(), state)))


def force(p, state, t, alpha, alpha_dot):
    """scale * the active component's F_f [N], selected (select_by_index: a chain of
    jnp.where), never multiplied by a 0/1 weight: an inactive component's force that is
    infinite or NaN would make 0 * inf = NaN of the sum."""
    forces = [model.force(getattr(p, name), s, t, alpha, alpha_dot) for (name, model), s in zip(COMPONENTS.items(), state)]
    return p.scale * select_by_index(p.family, forces)


@functools.lru_cache(maxsize=None)
def restricted(family: str) -> FrictionModel:
    """The mixture for rollouts that all have one family: the same parameters (and the same
    force, bit for bit: the selected component's times the scale), but only that component is
    prepared, carried and evaluated. A sweep runs the rows of each family on such a program
    instead of evaluating every family at every step (LoopConfig.friction_family)."""
    model = COMPONENTS[family_name(family)]

    def only(p):
        return getattr(p, family)

    return FrictionModel(
        name="mixture",
        description=f"the mixture restricted to {family}",
        params_type=MixtureParams,
        init=lambda p: (model.init(only(p)),),
        force=lambda p, state, t, alpha, alpha_dot: p.scale * model.force(only(p), state[0], t, alpha, alpha_dot),
        rate=lambda p, state, t, alpha, alpha_dot: (model.rate(only(p), state[0], t, alpha, alpha_dot),),
        prepare=lambda p: p._replace(**{family: model.prepare(only(p))}),
    )


def family_name(name: str) -> str:
    """``name`` if it is a family of the mixture; ValueError listing them otherwise."""
    family_index(name)
    return name


MODEL = FrictionModel(
    name="mixture",
    description="any of the other families, chosen per rollout by the leaf friction.family",
    params_type=MixtureParams,
    init=init,
    force=force,
    rate=rate,
    prepare=prepare,
)
