"""Leaf paths of definition files: categorical leaves (set by name), degree aliases and the
units a path's suffix names, checking that a path is a numeric leaf, and fixed leaves applied."""
from __future__ import annotations

import numpy as np

from tabjax.definitions._validators import choice, finite, shown
from tabjax.errors import DefinitionError
from tabjax.model import _references as references, _sensors as sensors
from tabjax.model.frictions import mixture as friction_mixture
from tabjax._util.units import DEG
from tabjax.sim import _experiments as experiments
from tabjax.sim._loop import Params, get_leaf, set_leaf


# categorical leaves: set by name, stored as the index of the name
CATEGORICAL = {
    "friction.family": friction_mixture.FAMILIES,
    "reference.kind": references.KINDS,
    "sensor.accel_measurement": sensors.ACCEL_MODES,
    "experiment": tuple(experiments.EXPERIMENTS),
}


# ----------------------------------------------------------------------------- units of leaves

def internal_path(leaf: str, params=None) -> str:
    """Degree aliases: ``*_deg`` -> ``*_rad`` and ``*_deg_s`` -> ``*_rad_s`` (values converted),
    only where the path as written is not a leaf of ``params`` itself (the fuzzy sets' own leaves
    are in degrees: ``gains.fuzzy.alpha_sigma_deg`` is that leaf, not an alias)."""
    if params is not None and _exists(params, leaf):
        return leaf
    if leaf.endswith("_deg_s"):
        return leaf[: -len("_deg_s")] + "_rad_s"
    if leaf.endswith("_deg"):
        return leaf[: -len("_deg")] + "_rad"
    return leaf


# units of leaves whose names do not end in one (the rest follow their suffix, LEAF_SUFFIX_UNITS)
LEAF_UNITS = {
    "plant.m": "kg", "plant.E": "Pa", "plant.D": "m", "plant.L": "m", "nominal.m": "kg", "nominal.E": "Pa",
    "nominal.D": "m", "nominal.L": "m", "friction.amplitude": "N", "friction.offset": "N",
    "disturbance.magnitude": "N", "friction.scale": "1", "channel.sheath.friction_coefficient": "1",
    "actuator.gain": "1", "actuator.delay_steps": "control periods",
}
LEAF_SUFFIX_UNITS = (("_deg_s", "deg/s"), ("_rad_s", "rad/s"), ("_N_s", "N/s"), ("_1_s", "1/s"), ("_deg", "deg"),
                     ("_rad", "rad"), ("_N", "N"), ("_s", "s"), ("_ratio", "1"), ("_samples", "samples"),
                     ("_steps", "steps"))


def leaf_unit(leaf: str) -> str | None:
    """The unit of a leaf path as reported in outputs ("1" for a ratio; None when unknown, e.g.
    a categorical leaf, a PRNG key or a user component's leaf without a unit suffix)."""
    if leaf in LEAF_UNITS:
        return LEAF_UNITS[leaf]
    for suffix, unit in LEAF_SUFFIX_UNITS:
        if leaf.endswith(suffix):
            return unit
    return None


def _exists(params, leaf: str) -> bool:
    try:
        get_leaf(params, leaf)
    except ValueError:
        return False
    return True


def to_internal(leaf: str, values: np.ndarray, params=None) -> np.ndarray:
    """Values of ``leaf`` in internal units (degrees -> radians for the degree aliases)."""
    return values * DEG if internal_path(leaf, params) != leaf else values


def check_leaf(where: str, params: Params, leaf: str, scalar: bool = False):
    """The value of ``leaf`` in ``params`` (None for a categorical leaf); DefinitionError unless
    it names a leaf (with ``scalar``, one that holds one number, not a list of them)."""
    if leaf == "experiment":
        return None
    if not leaf.isprintable():
        raise DefinitionError(f"{where}: {leaf!r} is not a parameter path")
    try:
        node = get_leaf(params, internal_path(leaf, params))
    except ValueError as exc:
        raise DefinitionError(f"{where}: {exc}") from None
    if leaf in CATEGORICAL:
        return None
    if hasattr(node, "_fields"):
        raise DefinitionError(f"{where}: {leaf!r} is a group of parameters ({', '.join(node._fields)}), not a leaf")
    if scalar and isinstance(node, (tuple, list)) and not leaf.endswith("key"):  # (a PRNG key is one leaf)
        raise DefinitionError(f"{where}: {leaf!r} holds a list of {len(node)} values, not one number; "
                              "set the whole list in [base.set]")
    return node


def check_scalar(where: str, leaf: str, value) -> None:
    """DefinitionError unless ``value`` is a valid value of ``leaf`` (a name of a categorical
    leaf, a finite number otherwise)."""
    if leaf in CATEGORICAL:
        choice(where, value, CATEGORICAL[leaf])
    elif not finite(value):
        raise DefinitionError(f"{where}: must be a finite number, got {shown(value)}")


def flatten(table: dict, prefix: str = "") -> dict:
    """{"gains": {"a": 1}} and {"gains.a": 1} both -> {"gains.a": 1} (--set writes nested keys)."""
    out = {}
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, path + "."))
        else:
            out[path] = value
    return out


def apply_fixed(where: str, params: Params, fixed: dict) -> Params:
    """``params`` with the leaves of ``fixed`` ({leaf: number, list of numbers or category}) set:
    a number for a leaf that holds one, a list of as many numbers for a leaf that holds a list."""
    for leaf, value in fixed.items():
        key = f"{where}.{leaf}" if leaf.isprintable() else f"{where}: {leaf!r}"
        if leaf == "experiment":
            raise DefinitionError(f"{key}: the experiment is [base] experiment (or an axis), not a fixed leaf")
        if leaf in CATEGORICAL:
            choice(key, value, CATEGORICAL[leaf])
            value = CATEGORICAL[leaf].index(value)
        node = check_leaf(where, params, leaf)
        if isinstance(node, (tuple, list)):
            if not isinstance(value, list) or len(value) != len(node) or not all(map(finite, value)):
                raise DefinitionError(f"{key}: must be a list of {len(node)} finite numbers, got {shown(value)}")
        elif not finite(value):
            raise DefinitionError(f"{key}: must be a finite number, got {shown(value)}")
        values = np.asarray(value, float)
        params = set_leaf(params, internal_path(leaf, params), to_internal(leaf, values, params) if values.ndim == 0
                          else tuple(to_internal(leaf, values, params)))
    return params
