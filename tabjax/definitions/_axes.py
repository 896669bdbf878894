"""Axes and samplers, shared by every definition file kind: an ``[[axis]]`` table names one
or more leaves (or, with tables as values, a bundle of leaves) and one sampler, and resolves to
one column of values per rollout, drawn from the definition's seed.

Grid samplers: ``values``, ``linspace = [low, high, n]``, ``logspace = [low, high, n]`` (the
endpoints are values, not exponents). Random samplers (with ``count``): ``uniform``,
``loguniform``, ``normal``, ``lognormal`` (median, sigma of the log), ``lhs`` (one stratum per
draw), ``choice`` and ``keys`` (PRNG keys). ``relative = true`` multiplies the base value.
"""
from __future__ import annotations

import copy
import dataclasses
import math
from typing import Optional

import jax
import numpy as np

from tabjax.definitions import _reading as reading
from tabjax.definitions._schema import (
    CATEGORICAL, MAX_POINTS, check_keys, check_leaf, check_scalar, choice, family_params, finite, integer,
    internal_path, keys_of, shown, to_internal,
)
from tabjax.errors import DefinitionError
from tabjax.sim import _experiments as experiments
from tabjax.sim._loop import LoopConfig, Params, get_leaf

GRID_SAMPLERS = ("values", "linspace", "logspace")
RANDOM_SAMPLERS = ("uniform", "loguniform", "normal", "lognormal", "lhs", "choice", "keys")
SAMPLERS = GRID_SAMPLERS + RANDOM_SAMPLERS


@dataclasses.dataclass(frozen=True)
class AxisTable:
    """The keys of an ``[[axis]]`` table: ``leaf`` (a path or a list of paths set to the same
    value), ``name`` (the column; default the leaf), ``relative`` (values multiply the base
    value), exactly one sampler, ``labels`` (for values that are tables), ``count`` (random
    samplers), ``controllers`` (a sweep's axis: the controllers it applies to)."""

    leaf: Optional[str | list] = None
    name: Optional[str] = None
    relative: bool = False
    values: Optional[list] = None
    linspace: Optional[list] = None
    logspace: Optional[list] = None
    uniform: Optional[list] = None
    loguniform: Optional[list] = None
    normal: Optional[list] = None
    lognormal: Optional[list] = None
    lhs: Optional[list] = None
    choice: Optional[list] = None
    keys: bool = False
    labels: Optional[list] = None
    count: Optional[int] = None
    controllers: Optional[list] = None


AXIS_KEYS = {**keys_of(AxisTable, exclude=("leaf",)), "leaf": (str, list)}
AXIS_KEYS = {k: AXIS_KEYS[k] for k in (f.name for f in dataclasses.fields(AxisTable))}


@dataclasses.dataclass
class Axis:
    """One swept coordinate: ``leaves`` set to the same value, ``column`` names it in outputs."""

    column: str
    leaves: tuple
    sampler: str
    args: list
    count: Optional[int]
    relative: bool
    categorical: Optional[tuple]   # allowed values (labels for bundles); None for numbers
    bundle: bool = False           # values are tables of leaf -> value
    controllers: Optional[tuple] = None  # a sweep's axis for these controllers only (None: all)

    @property
    def random(self) -> bool:
        """True for random samplers."""
        return self.sampler in RANDOM_SAMPLERS



def number_list(where, value, n, kinds=(int, float)):
    if not isinstance(value, list) or len(value) != n or not all(isinstance(v, kinds) and not isinstance(v, bool) for v in value):
        raise DefinitionError(f"{where}: must be a list of {n} numbers, got {value!r}")
    if not all(finite(v) for v in value):
        raise DefinitionError(f"{where}: values must be finite numbers, got [{', '.join(map(shown, value))}]")
    return [float(v) for v in value]



def parse_axis(where: str, ax: dict, base: Params, combine: str, count: Optional[int],
               controllers: Optional[tuple] = None) -> Axis:
    """The Axis of table ``ax``, its leaves checked on ``base``; ``controllers``: the validated
    names of its ``controllers`` key (a sweep's; the other kinds refuse the key)."""
    if not isinstance(ax, dict):
        raise DefinitionError(f"{where}: must be a table")
    check_keys(where, ax, AXIS_KEYS)
    if "controllers" in ax and controllers is None:
        raise DefinitionError(f"{where}.controllers: only a sweep's axes take 'controllers' (here the axis "
                              "applies to the one controller)")
    samplers = [k for k in SAMPLERS if k in ax]
    if len(samplers) != 1:
        raise DefinitionError(f"{where}: give exactly one sampler of {', '.join(SAMPLERS)}; got {samplers or 'none'}")
    sampler = samplers[0]
    spec = ax[sampler]
    bundle = sampler in ("values", "choice") and isinstance(spec, list) and bool(spec) and all(isinstance(v, dict) for v in spec)
    if bundle:  # each value sets several leaves
        leaves, args, categorical = _bundle_leaves(where, ax, sampler, spec, base)
    else:
        leaves, categorical = _axis_leaves(where, ax, sampler, base)
        args = None
    relative = bool(ax.get("relative", False))
    column = ax.get("name") or (leaves[0] + ("_ratio" if relative else ""))
    args = _sampler_args(where, sampler, spec, bundle, categorical, leaves, args)
    n = _draw_count(where, sampler, ax.get("count"), combine, count)
    return Axis(column, tuple(leaves), sampler, args, n, relative, categorical, bundle, controllers)


def _bundle_leaves(where: str, ax: dict, sampler: str, spec: list, base: Params):
    """An axis whose values are tables: (the leaves they set, the tables, their labels)."""
    if "leaf" in ax:
        raise DefinitionError(f"{where}: an axis whose values are tables sets the leaves they name; drop 'leaf'")
    if "name" not in ax:
        raise DefinitionError(f"{where}: an axis whose values are tables needs a 'name' for its column")
    for i, table in enumerate(spec):
        if not table:
            raise DefinitionError(f"{where}.{sampler}[{i}]: empty table")
        for leaf, value in table.items():
            if leaf == "experiment":
                raise DefinitionError(f"{where}.{sampler}[{i}]: 'experiment' is an axis of its own "
                                      "(leaf = 'experiment'), not a leaf of a table")
            check_leaf(f"{where}.{sampler}[{i}]", base, leaf, scalar=True)
            check_scalar(f"{where}.{sampler}[{i}].{leaf}", leaf, value)
    leaves = tuple(dict.fromkeys(leaf for table in spec for leaf in table))
    labels = ax.get("labels", [", ".join(f"{k}={v}" for k, v in t.items()) for t in spec])
    if not isinstance(labels, list) or len(labels) != len(spec) or not all(isinstance(x, str) for x in labels):
        raise DefinitionError(f"{where}.labels: must be a list of {len(spec)} strings")
    if "labels" in ax and len(set(labels)) < len(labels):
        raise DefinitionError(f"{where}.labels: must differ (each names one table), got {labels!r}")
    return leaves, list(spec), tuple(labels)


def _axis_leaves(where: str, ax: dict, sampler: str, base: Params):
    """An axis over ``leaf`` (one path or a list): (the leaves, their categories or None)."""
    if "leaf" not in ax:
        raise DefinitionError(f"{where}: missing key 'leaf' (a parameter path such as 'friction.amplitude')")
    leaves = ax["leaf"] if isinstance(ax["leaf"], list) else [ax["leaf"]]
    if not leaves or not all(isinstance(x, str) for x in leaves):
        raise DefinitionError(f"{where}.leaf: must be a leaf path or a list of them")
    for leaf in leaves:
        check_leaf(f"{where}.leaf", base, leaf, scalar=True)
    if "labels" in ax:
        raise DefinitionError(f"{where}.labels: only for axes whose values are tables")
    categorical = CATEGORICAL.get(leaves[0])
    if len(leaves) > 1 and any(CATEGORICAL.get(x) != categorical for x in leaves):
        raise DefinitionError(f"{where}.leaf: a categorical leaf cannot share an axis with others")
    if sampler == "keys" and not all(leaf.endswith("key") for leaf in leaves):
        raise DefinitionError(f"{where}.keys: only for PRNG key leaves (such as 'sensor.key'), got {leaves}")
    if leaves and any(leaf.endswith("key") for leaf in leaves) and sampler != "keys":
        raise DefinitionError(f"{where}: a PRNG key leaf takes 'keys = true'")
    if categorical is not None and sampler not in ("values", "choice"):
        raise DefinitionError(f"{where}: categorical leaf {leaves[0]!r} takes 'values' or 'choice' from {', '.join(categorical)}")
    return leaves, categorical


def _sampler_args(where: str, sampler: str, spec, bundle: bool, categorical, leaves, args):
    """The sampler's arguments, checked: the values, [low, high, n] of a spaced grid, or the two
    numbers of a random sampler."""
    if sampler in ("values", "choice"):
        if not isinstance(spec, list) or not spec:
            raise DefinitionError(f"{where}.{sampler}: must be a non-empty list")
        if not bundle:
            for i, v in enumerate(spec):
                if categorical is not None:
                    choice(f"{where}.{sampler}[{i}]", v, categorical)
                else:
                    check_scalar(f"{where}.{sampler}[{i}]", leaves[0], v)
            args = list(spec)
    elif sampler == "keys":
        if spec is not True:
            raise DefinitionError(f"{where}.keys: must be true")
        args = []
    elif sampler in ("linspace", "logspace"):
        if not isinstance(spec, list) or len(spec) != 3:
            raise DefinitionError(f"{where}.{sampler}: must be [low, high, n], got {spec!r}")
        lo, hi = number_list(f"{where}.{sampler}", spec[:2], 2)
        if not isinstance(spec[2], int) or isinstance(spec[2], bool) or spec[2] < 1:
            raise DefinitionError(f"{where}.{sampler}: n must be an integer >= 1, got {shown(spec[2])}")
        integer(f"{where}.{sampler}: n", spec[2], 1, MAX_POINTS, "points of one axis")
        if lo > hi:
            raise DefinitionError(f"{where}.{sampler}: low {lo:g} > high {hi:g}; must be low <= high")
        if sampler == "logspace" and lo <= 0:
            raise DefinitionError(f"{where}.logspace: endpoints must be > 0 (they are values, not exponents), got {lo:g}")
        args = [lo, hi, spec[2]]
    else:
        a, b = number_list(f"{where}.{sampler}", spec, 2)
        if sampler in ("uniform", "loguniform", "lhs") and a > b:
            raise DefinitionError(f"{where}.{sampler}: low {a:g} > high {b:g}; must be low <= high")
        if sampler in ("uniform", "lhs") and not math.isfinite(b - a):
            raise DefinitionError(f"{where}.{sampler}: high - low = {b:g} - {a:g} overflows; the range must be finite")
        if sampler == "loguniform" and a <= 0:
            raise DefinitionError(f"{where}.loguniform: bounds must be > 0, got {a:g}")
        if sampler in ("normal", "lognormal") and b < 0:
            raise DefinitionError(f"{where}.{sampler}: the spread must be >= 0, got {b:g}")
        if sampler == "lognormal" and a <= 0:
            raise DefinitionError(f"{where}.lognormal: the median must be > 0, got {a:g}")
        args = [a, b]
    return args


def _draw_count(where: str, sampler: str, n, combine: str, count):
    """The draws of a random sampler (the axis's, or the file's ``count`` under zip); None for
    the others, which take none."""
    if sampler in RANDOM_SAMPLERS:
        if combine == "product":
            if n is None:
                raise DefinitionError(f"{where}: a random sampler under combine = 'product' needs 'count'")
        else:
            n = count if n is None else n
            if n is None:
                raise DefinitionError(f"{where}: a random sampler needs 'count' (here or at the top level)")
        integer(f"{where}.count", n, 1, MAX_POINTS, "draws of one random axis")
    elif n is not None:
        raise DefinitionError(f"{where}.count: only random samplers ({', '.join(RANDOM_SAMPLERS)}) take a count")
    return n



def axis_length(ax: Axis) -> int:
    if ax.sampler == "values":
        return len(ax.args)
    if ax.random:
        return ax.count
    if ax.sampler in ("linspace", "logspace"):
        return ax.args[2]
    return ax.count


def sample(ax: Axis, rng: np.random.Generator, n: int):
    """Draw n values of an axis (reporting values); values that overflow are infinite (and the
    parameter checks refuse them), without a warning."""
    with np.errstate(over="ignore", invalid="ignore"):
        return _sample(ax, rng, n)


# The samplers' exponentials and powers are the C library's scalar functions, not NumPy's: on a
# CPU with AVX-512 NumPy computes them with vector code of its own that rounds some values
# differently, and a sweep's values must not depend on the machine (tests/definitions/test_sweep_definitions.py).
def _or_infinite(fn, *args) -> float:
    try:
        return fn(*args)
    except OverflowError:  # where NumPy's result is infinite
        return math.inf


def _exp(x) -> np.ndarray:
    return np.array([_or_infinite(math.exp, v) for v in np.asarray(x, float).tolist()], float)


def _geomspace(lo: float, hi: float, n: int) -> np.ndarray:
    """np.geomspace(lo, hi, n) for 0 < lo, hi, computed as NumPy does (powers of 10 of evenly
    spaced exponents, the ends exact) but with the C library's log10 and pow."""
    out = np.array([_or_infinite(math.pow, 10.0, e) for e in np.linspace(math.log10(lo), math.log10(hi), n).tolist()], float)
    if n > 0:
        out[0] = lo
    if n > 1:
        out[-1] = hi
    return out


def _sample(ax: Axis, rng: np.random.Generator, n: int):
    s, a = ax.sampler, ax.args
    if ax.bundle:
        picks = np.arange(len(a)) if s == "values" else rng.integers(0, len(a), n)
        return _objects(ax.categorical)[picks]
    if s == "values":
        return _objects(a) if ax.categorical else np.array(a, float)
    if s == "choice":
        return (_objects(a) if ax.categorical else np.array(a, float))[rng.integers(0, len(a), n)]
    if s == "keys":  # PRNG key data, one per rollout; the column shows it as one integer
        words = rng.integers(0, 2**32, size=(n, 2), dtype=np.uint64)
        return words[:, 0] * np.uint64(2**32) + words[:, 1]
    if s == "linspace":
        return np.linspace(a[0], a[1], a[2])
    if s == "logspace":
        return _geomspace(a[0], a[1], a[2])
    if s == "uniform":
        return rng.uniform(a[0], a[1], n)
    if s == "loguniform":
        return _exp(rng.uniform(math.log(a[0]), math.log(a[1]), n))
    if s == "normal":
        return rng.normal(a[0], a[1], n)
    if s == "lognormal":
        return a[0] * _exp(rng.normal(0.0, a[1], n))
    if s == "lhs":  # one stratum per draw, strata in random order (a Latin hypercube across axes)
        strata = (rng.permutation(n) + rng.uniform(0.0, 1.0, n)) / n
        return a[0] + (a[1] - a[0]) * strata
    raise AssertionError(s)


def _objects(names) -> np.ndarray:
    """A 1-D object array of names."""
    out = np.empty(len(names), dtype=object)
    out[:] = list(names)
    return out


def _indices(values, names) -> np.ndarray:
    """The index in ``names`` (the first, for a repeated name) of each value, vectorised over rows."""
    if len(names) > 64:
        position = {}
        for i, name in enumerate(names):
            position.setdefault(name, i)
        return np.fromiter((position[v] for v in values), np.int64, len(values))
    values, rows = np.asarray(values, dtype=object), np.zeros(len(values), np.int64)
    for i in reversed(range(len(names))):  # the first of repeated names wins
        rows[values == names[i]] = i
    return rows


def applies(ax: Axis, controller: str) -> bool:
    """Whether a sweep's axis varies ``controller``'s rows (its ``controllers`` key, else all)."""
    return ax.controllers is None or controller in ax.controllers


def combine(where: str, axes: list[Axis], combine: str, rng, controller: Optional[str] = None) -> dict:
    """Coordinate columns of every rollout of a part (for ``controller``: without the axes that
    do not apply to it, every axis still drawn so that the draws are the same for each)."""
    if not axes:
        return {}
    kept = [controller is None or applies(ax, controller) for ax in axes]
    if combine == "zip":
        lengths = {ax.column: axis_length(ax) for ax in axes}
        if len(set(lengths.values())) > 1:
            raise DefinitionError(f"{where}: zipped axes must have equal lengths, got {lengths}")
        n = next(iter(lengths.values()))
        drawn = {ax.column: sample(ax, rng, n) for ax in axes}
        return {ax.column: drawn[ax.column] for ax, keep in zip(axes, kept) if keep}
    columns = [sample(ax, rng, axis_length(ax)) for ax in axes]
    axes, columns = [a for a, k in zip(axes, kept) if k], [c for c, k in zip(columns, kept) if k]
    if not axes:
        return {}
    index = np.indices([len(c) for c in columns]).reshape(len(columns), -1)
    return {ax.column: col[idx] for ax, col, idx in zip(axes, columns, index)}


def quick_kept(n: int, points: int) -> np.ndarray:
    """Indices of the values a --quick run keeps of a ``values`` axis of n values (at most
    ``points``, spread over the list)."""
    return np.unique(np.linspace(0, n - 1, points).round().astype(int)) if n > points else np.arange(n)


def quick_length(sampler: str, n: int, quick: dict) -> int:
    """Points of an axis of n points (a grid's values or points, a random axis's count) once
    --quick has shrunk it (:func:`quick_axis`)."""
    if sampler == "values":
        return len(quick_kept(n, quick["max_points"]))
    if sampler in GRID_SAMPLERS:
        return min(n, quick["max_points"])
    return min(n, quick["count"])


def quick_axis(ax: Axis, quick: dict) -> Axis:
    ax = copy.deepcopy(ax)
    if ax.sampler == "values":
        keep = quick_kept(len(ax.args), quick["max_points"])
        ax.args = [ax.args[i] for i in keep]
        if ax.bundle:
            ax.categorical = tuple(ax.categorical[i] for i in keep)
    elif ax.sampler in ("linspace", "logspace"):
        ax.args = [ax.args[0], ax.args[1], quick_length(ax.sampler, ax.args[2], quick)]
    elif ax.random:
        ax.count = quick_length(ax.sampler, ax.count, quick)
    return ax



def experiment_leaves(name: str, friction: str = "mixture") -> dict:
    """Leaf assignments that turn a mixture base into experiment ``name``: the whole reference
    mixture (the experiment's family active, the others at their defaults), its friction in the
    base's family ``friction`` (the mixture, or the common family of the swept experiments:
    experiments.common_friction) and the disturbance magnitude (0 when the experiment has none)."""
    exp = experiments.get(name)
    return {
        "reference": family_params("mixture", exp),
        "friction": experiments.friction_params_in(exp, friction),
        "disturbance.magnitude": float(exp.disturbance_params.magnitude) if exp.disturbance else 0.0,
    }


def swept_experiments(d: dict) -> list:
    """The experiments an 'experiment' axis can take (every one if its values are not a list)."""
    names = []
    for _, ax in reading.axis_tables(d):
        if isinstance(ax, dict) and "experiment" in reading.axis_ids(ax):
            values = ax.get("values", ax.get("choice"))
            if not isinstance(values, list) or not all(isinstance(v, str) and v in experiments.EXPERIMENTS
                                                       for v in values):
                return list(experiments.EXPERIMENTS)
            names += values
    return names



def assignments(axes: list[Axis], coords: dict, params: Params, cfg: LoopConfig) -> list:
    """(internal leaf path, per-rollout internal values) for every swept leaf."""
    out = []
    for ax in axes:
        if ax.column not in coords:  # a sweep's axis for other controllers: this one's base value
            continue
        values = coords[ax.column]
        for leaf in ax.leaves:
            if leaf == "experiment":  # built once per experiment, then indexed (rows may be millions)
                names = list(dict.fromkeys(values))
                position = {name: i for i, name in enumerate(names)}
                rows = np.fromiter((position[v] for v in values), int, len(values))
                per_name = [experiment_leaves(v, cfg.friction) for v in names]
                for key in per_name[0]:
                    stacked = jax.tree_util.tree_map(lambda *xs: np.asarray(xs)[rows], *[row[key] for row in per_name])
                    out.append((key, stacked))
                if cfg.controller == "lqr":
                    angles = [experiments.reference_centre_rad(experiments.get(v).reference,
                                                               experiments.get(v).reference_params) for v in names]
                    out.append(("gains.linearization_angle_rad", np.asarray(angles, float)[rows]))
            elif ax.bundle:  # one value per table, then indexed by each row's table
                rows = _indices(values, ax.categorical)
                if leaf in CATEGORICAL:
                    default = CATEGORICAL[leaf][int(np.asarray(get_leaf(params, leaf)))]
                    per_table = [CATEGORICAL[leaf].index(t.get(leaf, default)) for t in ax.args]
                    out.append((leaf, np.array(per_table, np.int64)[rows]))
                else:
                    internal = internal_path(leaf, params)
                    default = float(np.asarray(get_leaf(params, internal)))
                    per_table = [float(to_internal(leaf, np.asarray(t[leaf], float), params)) if leaf in t else default
                                 for t in ax.args]
                    out.append((internal, np.array(per_table, float)[rows]))
            elif ax.sampler == "keys":
                words = np.asarray(values, np.uint64)
                out.append((leaf, np.stack([words >> np.uint64(32), words & np.uint64(2**32 - 1)], axis=1).astype(np.uint32)))
            elif ax.categorical is not None:
                out.append((leaf, _indices(values, ax.categorical)))
            else:
                internal = internal_path(leaf, params)
                v = to_internal(leaf, np.asarray(values, float), params)
                if ax.relative:
                    v = v * np.asarray(get_leaf(params, internal), float)
                out.append((internal, v))
    return out
