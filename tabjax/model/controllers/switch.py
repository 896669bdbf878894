"""One of several control laws, chosen per rollout by data: the controller named "pid|smpi|lqr".

A sweep runs each of its controllers as its own job. The paper's comparators are continuous
laws of a few operations each, integrated with the plant by the same ROS2 loop, so most of each
job's program (plant, friction, Jacobian, LU, metrics) is the same. Compiling them as one
program whose law is a leaf (``gains.law``) saves the compile of the others
(:mod:`tabjax.studies.sweep` groups such jobs). Every law is evaluated and the active one
selected with ``where``, so a rollout computes the same values as under its own law's program.

The state is one shared slot: the active law's state leaves, padded with zeros to the longest
law's, so the integrated system is no larger than under the law with the most state (a law with
less gets a zero-rate dummy that leaves its solution unchanged). Only continuous laws: a sampled
law such as AFSMC is much costlier than the others and would make every rollout pay for it.

This module defines no CONTROLLER; ``controllers.get("pid|smpi|lqr")`` builds one with
:func:`build`.
"""
from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

import tabjax._registry as registry
from tabjax.model.controllers._base import Controller, sampled_from_continuous
from tabjax.model._arrays import select_by_index

SEPARATOR = "|"


class SwitchState(NamedTuple):
    """slot: the active law's state leaves, zero-padded to the longest law's (a tuple of scalars)."""

    slot: tuple


@functools.lru_cache(maxsize=None)
def build(name: str) -> Controller:
    """The switch over the laws named in ``name`` (``"pid|smpi|lqr"``), in that order; ``gains.law``
    is the index of the active one. ValueError naming the laws that cannot take part."""
    names = tuple(name.split(SEPARATOR))
    laws = [registry.of_kind("controller").get(n) for n in names]  # by kind: the package imports this module
    if len(set(names)) != len(names) or len(names) < 2:
        raise ValueError(f"controller: {name!r}: a switch needs two or more different laws")
    sampled = [law.name for law in laws if not law.continuous or law.estimates_friction or law.diagnostics]
    if sampled:
        raise ValueError(f"controller: {name!r}: only continuous-time laws without a friction estimate or "
                         f"diagnostics can share a switch; not {', '.join(sampled)}")

    gains_type = NamedTuple(f"SwitchGains_{'_'.join(names)}", [("law", int)] + [(n, law.gains_type) for n, law in zip(names, laws)])
    gains_type.__new__.__defaults__ = (0,) + tuple(law.gains_type() for law in laws)
    gains_type.__doc__ = f"law: index into {names}; one gains field per law."

    def structures(per_law, nominal):
        # each law's state structure (its init's zeros are not used: XLA drops them)
        return [jax.tree_util.tree_structure(law.init(p, nominal)) for law, p in zip(laws, per_law)]

    def split(slot, treedefs):
        return [jax.tree_util.tree_unflatten(treedef, list(slot[:treedef.num_leaves])) for treedef in treedefs]

    def select_padded(law_index, trees, like):
        leaves = [jax.tree_util.tree_leaves(tree) for tree in trees]
        size = max(len(ls) for ls in leaves)
        leaves = [ls + [jnp.zeros_like(like)] * (size - len(ls)) for ls in leaves]
        return SwitchState(tuple(select_by_index(law_index, [ls[j] for ls in leaves]) for j in range(size)))

    def prepare(gains, nominal):
        return (gains.law,) + tuple(law.prepare(getattr(gains, n), nominal) for n, law in zip(names, laws))

    def init(prepared, nominal):
        law_index, per_law = prepared[0], prepared[1:]
        return select_padded(law_index, [law.init(p, nominal) for law, p in zip(laws, per_law)], jnp.zeros(()))

    def output(prepared, nominal, state, meas, ref):
        law_index, per_law = prepared[0], prepared[1:]
        per_state = split(state.slot, structures(per_law, nominal))
        return select_by_index(law_index, [law.output(p, nominal, s, meas, ref) for law, p, s in zip(laws, per_law, per_state)])

    def rate(prepared, nominal, state, meas, ref):
        law_index, per_law = prepared[0], prepared[1:]
        per_state = split(state.slot, structures(per_law, nominal))
        return select_padded(law_index, [law.rate(p, nominal, s, meas, ref) for law, p, s in zip(laws, per_law, per_state)],
                             meas.t)

    return Controller(
        name=name,
        description=f"one of {', '.join(names)} per rollout (gains.law)",
        gains_type=gains_type,
        prepare=prepare,
        init=init,
        step=sampled_from_continuous(output, rate),
        output=output,
        rate=rate,
    )


def gains(name: str, law: str, law_gains: Any = None):
    """The switch's gains that run ``law`` with ``law_gains`` (its defaults if None)."""
    ctrl = build(name)
    names = name.split(SEPARATOR)
    if law not in names:
        raise ValueError(f"controller: {law!r} is not one of the laws of {name!r}")
    defaults = ctrl.gains_type()
    return defaults._replace(law=names.index(law), **({law: law_gains} if law_gains is not None else {}))
