"""Sweep definitions: TOML files (stdlib ``tomllib``) resolved into concrete rollout batches.

The file format is documented in README.md ("Sweep definition files"). This module parses and
validates a definition (one-line errors naming the file, the key and the allowed values), applies
``--quick`` and ``--set`` overrides, draws every coordinate from the seed, and returns a
:class:`Plan`: one :class:`Job` per (part, controller), each a static LoopConfig, a base Params
and the per-rollout values of the swept leaves.
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import hashlib
import json
import math
import tomllib
from pathlib import Path
from typing import Any, Optional

import jax
import numpy as np

from tabjax.model import controllers, references, sensors
from tabjax.sim import experiments
from tabjax.cli import UsageError
from tabjax.model.frictions import mixture as friction_mixture
from tabjax.sim.loop import LoopConfig, Params, get_leaf, set_leaf
from tabjax.sim.validation import validate_params

SWEEPS_DIR = Path(__file__).resolve().parents[2] / "sweeps"
DEG = math.pi / 180.0

TOP_KEYS = {"description": str, "controllers": list, "seed": int, "combine": str, "count": int, "groups": list,
            "base": dict, "axis": list, "part": list, "figures": dict, "quick": dict}
BASE_KEYS = {"experiment": str, "final_time_s": (int, float), "dtype": str, "accel_measurement": str,
             "reference": str, "friction": str, "sensor_noise": bool, "disturbance": bool, "settings": dict,
             "set": dict}
SETTINGS_KEYS = {"control_period_s": (int, float), "plant_step_s": (int, float), "integrator": str, "loop": str,
                 "startup_steps": int, "startup_growth": float}
AXIS_KEYS = {"leaf": (str, list), "name": str, "relative": bool, "values": list, "linspace": list, "logspace": list,
             "uniform": list, "loguniform": list, "normal": list, "lognormal": list, "lhs": list, "choice": list,
             "keys": bool, "labels": list, "count": int}
PART_KEYS = {"name": str, "axis": list, "combine": str, "count": int}
FIGURES_KEYS = {"heatmaps": list, "metrics": list}
QUICK_KEYS = {"final_time_s": (int, float), "count": int, "max_points": int}
GRID_SAMPLERS = ("values", "linspace", "logspace")
RANDOM_SAMPLERS = ("uniform", "loguniform", "normal", "lognormal", "lhs", "choice", "keys")
SAMPLERS = GRID_SAMPLERS + RANDOM_SAMPLERS
CATEGORICAL = {
    "friction.family": friction_mixture.FAMILIES,
    "reference.kind": references.KINDS,
    "sensor.accel_measurement": sensors.ACCEL_MODES,
    "experiment": tuple(experiments.EXPERIMENTS),
}
QUICK_DEFAULTS = {"final_time_s": 4.0, "count": 16, "max_points": 4}


class DefinitionError(UsageError):
    """A bad sweep definition or override: the message is one line naming file and key."""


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

    @property
    def random(self) -> bool:
        """True for random samplers."""
        return self.sampler in RANDOM_SAMPLERS


@dataclasses.dataclass
class Job:
    """One compiled program: a controller on a part of the sweep, over ``size`` rollouts."""

    index: int
    part: str
    controller: str
    cfg: LoopConfig
    params: Params
    settings: dict
    coords: dict          # column -> np.ndarray (reporting values: strings for categorical axes)
    assignments: list     # (leaf path, np.ndarray of internal values)
    size: int
    axes: list            # the part's Axis objects


@dataclasses.dataclass
class Plan:
    """A resolved sweep."""

    name: str
    source: str
    definition: dict
    digest: str
    seed: int
    jobs: list
    groups: list
    figures: dict
    quick: bool

    @property
    def total(self) -> int:
        """Number of rollouts."""
        return sum(job.size for job in self.jobs)


NOT_SWEEPS = ("margins",)  # sweeps/ also holds margins.toml, tuning problems tune_*.toml and
NOT_SWEEP_PREFIXES = ("tune_", "worst_")  # uncertainty sets worst_*.toml


def shipped() -> dict[str, Path]:
    """Shipped sweep names -> files."""
    return {path.stem: path for path in sorted(SWEEPS_DIR.glob("*.toml"))
            if path.stem not in NOT_SWEEPS and not path.stem.startswith(NOT_SWEEP_PREFIXES)}


def shipped_prefixed(prefix: str) -> dict[str, Path]:
    """Shipped definitions sweeps/PREFIX*.toml (tuning problems, uncertainty sets) -> files, by
    name without the prefix."""
    return {p.stem.removeprefix(prefix): p for p in sorted(SWEEPS_DIR.glob(f"{prefix}*.toml"))}


def locate_prefixed(name_or_path: str, prefix: str, kind: str) -> tuple[str, Path]:
    """(name, file) of a shipped sweeps/PREFIX*.toml definition or of a TOML path."""
    return _locate(name_or_path, shipped_prefixed(prefix), kind, prefix)


def _locate(name_or_path: str, table: dict, kind: str, prefix: str = "") -> tuple[str, Path]:
    """(name, file) for a name in ``table`` or the path of a TOML file (its stem without prefix)."""
    if name_or_path in table:
        return name_or_path, table[name_or_path]
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise DefinitionError(f"{name_or_path}: no such {kind} file")
        return path.stem.removeprefix(prefix), path
    hint = difflib.get_close_matches(name_or_path, list(table), n=1)
    extra = f" (did you mean {hint[0]!r}?)" if hint else ""
    raise DefinitionError(f"unknown {kind} {name_or_path!r}{extra}; shipped: {', '.join(table) or 'none'}; "
                          "or give a .toml path")


def listing(table: dict) -> str:
    """--list: one line per shipped definition, its name and description."""
    width = max(map(len, table)) if table else 0
    return "\n".join(f"{name:<{width}}  {describe(path)}" for name, path in table.items())


def describe(path: Path) -> str:
    """The one-line description of a sweep file (or why it cannot be read)."""
    try:
        return tomllib.loads(path.read_text()).get("description", "")
    except (OSError, tomllib.TOMLDecodeError) as exc:
        return f"(unreadable: {exc})"


def locate(name_or_path: str) -> tuple[str, Path]:
    """(sweep name, file) for a shipped name or the path of a TOML file."""
    return _locate(name_or_path, shipped(), "sweep")


def _check_keys(where: str, table: dict, allowed: dict) -> None:
    for key, value in table.items():
        if key not in allowed:
            hint = difflib.get_close_matches(key, list(allowed), n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise DefinitionError(f"{where}: unknown key {key!r}{extra}; allowed: {', '.join(allowed)}")
        kinds = allowed[key]
        kinds = kinds if isinstance(kinds, tuple) else (kinds,)
        if isinstance(value, bool) and bool not in kinds:
            raise DefinitionError(f"{where}.{key}: must be {' or '.join(k.__name__ for k in kinds)}, got a boolean")
        if not isinstance(value, kinds):
            raise DefinitionError(f"{where}.{key}: must be {' or '.join(k.__name__ for k in kinds)}, "
                                  f"got {type(value).__name__} {value!r}")


def _choice(where: str, value, allowed) -> None:
    if value not in allowed:
        hint = difflib.get_close_matches(str(value), [str(a) for a in allowed], n=1)
        extra = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise DefinitionError(f"{where}: must be one of {', '.join(map(str, allowed))}; got {value!r}{extra}")


def parse_set(items: list[str]) -> list[tuple[str, Any]]:
    """``key=value`` strings -> (key, value); values are read as TOML values, else as strings."""
    out = []
    for item in items or []:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key or not raw.strip():
            raise DefinitionError(f"--set: expected key=value, got {item!r}")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()
        out.append((key, value))
    return out


def _axis_tables(definition: dict):
    """Every axis table with its location: (where, table)."""
    for i, ax in enumerate(definition.get("axis", [])):
        yield f"axis[{i}]", ax
    for j, part in enumerate(definition.get("part", [])):
        if isinstance(part, dict):
            for i, ax in enumerate(part.get("axis", [])):
                yield f"part[{j}].axis[{i}]", ax


def _axis_id(ax: dict) -> list[str]:
    leaves = ax.get("leaf")
    names = [ax["name"]] if isinstance(ax.get("name"), str) else []
    if isinstance(leaves, str):
        names.append(leaves)
    elif isinstance(leaves, list):
        names += [x for x in leaves if isinstance(x, str)]
    return names


def apply_set(definition: dict, overrides: list[tuple[str, Any]], source: str) -> dict:
    """A copy of the definition with --set overrides. Keys are dotted paths into the file
    (``seed``, ``base.final_time_s``, ``base.settings.afsmc.control_period_s``); an axis is
    addressed by its leaf or name: ``axis.friction.amplitude.linspace``."""
    d = copy.deepcopy(definition)
    for key, value in overrides:
        parts = key.split(".")
        if parts[0] == "axis":
            rest = ".".join(parts[1:])
            target = None
            for _, ax in _axis_tables(d):
                for ident in _axis_id(ax):
                    if rest.startswith(ident + "."):
                        target, field = ax, rest[len(ident) + 1:]
            if target is None:
                raise DefinitionError(f"--set {key}: no axis with that leaf or name in {source}")
            target[field] = value
            continue
        node = d
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise DefinitionError(f"--set {key}: {p!r} is not a table in {source}")
        node[parts[-1]] = value
    return d


def _number_list(where, value, n, kinds=(int, float)):
    if not isinstance(value, list) or len(value) != n or not all(isinstance(v, kinds) and not isinstance(v, bool) for v in value):
        raise DefinitionError(f"{where}: must be a list of {n} numbers, got {value!r}")
    if not all(math.isfinite(v) for v in value):
        raise DefinitionError(f"{where}: values must be finite, got {value!r}")
    return [float(v) for v in value]


def _check_leaf(where: str, base: Params, leaf: str) -> None:
    if leaf in CATEGORICAL:
        return
    try:
        node = get_leaf(base, _internal_path(leaf))
    except ValueError as exc:
        raise DefinitionError(f"{where}: {exc}") from None
    if hasattr(node, "_fields"):
        raise DefinitionError(f"{where}: {leaf!r} is a group of parameters ({', '.join(node._fields)}), not a leaf")


def _check_scalar(where: str, leaf: str, value) -> None:
    if leaf in CATEGORICAL:
        _choice(where, value, CATEGORICAL[leaf])
    elif not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise DefinitionError(f"{where}: must be a finite number, got {value!r}")


def _parse_axis(where: str, ax: dict, base: Params, combine: str, count: Optional[int]) -> Axis:
    if not isinstance(ax, dict):
        raise DefinitionError(f"{where}: must be a table")
    _check_keys(where, ax, AXIS_KEYS)
    samplers = [k for k in SAMPLERS if k in ax]
    if len(samplers) != 1:
        raise DefinitionError(f"{where}: give exactly one sampler of {', '.join(SAMPLERS)}; got {samplers or 'none'}")
    sampler = samplers[0]
    spec = ax[sampler]
    bundle = sampler in ("values", "choice") and isinstance(spec, list) and bool(spec) and all(isinstance(v, dict) for v in spec)
    if bundle:  # each value sets several leaves
        if "leaf" in ax:
            raise DefinitionError(f"{where}: an axis whose values are tables sets the leaves they name; drop 'leaf'")
        if "name" not in ax:
            raise DefinitionError(f"{where}: an axis whose values are tables needs a 'name' for its column")
        for i, table in enumerate(spec):
            if not table:
                raise DefinitionError(f"{where}.{sampler}[{i}]: empty table")
            for leaf, value in table.items():
                _check_leaf(f"{where}.{sampler}[{i}]", base, leaf)
                _check_scalar(f"{where}.{sampler}[{i}].{leaf}", leaf, value)
        leaves = tuple(dict.fromkeys(leaf for table in spec for leaf in table))
        labels = ax.get("labels", [", ".join(f"{k}={v}" for k, v in t.items()) for t in spec])
        if not isinstance(labels, list) or len(labels) != len(spec) or not all(isinstance(x, str) for x in labels):
            raise DefinitionError(f"{where}.labels: must be a list of {len(spec)} strings")
        args, categorical = list(spec), tuple(labels)
    else:
        if "leaf" not in ax:
            raise DefinitionError(f"{where}: missing key 'leaf' (a parameter path such as 'friction.amplitude')")
        leaves = ax["leaf"] if isinstance(ax["leaf"], list) else [ax["leaf"]]
        if not leaves or not all(isinstance(x, str) for x in leaves):
            raise DefinitionError(f"{where}.leaf: must be a leaf path or a list of them")
        for leaf in leaves:
            _check_leaf(f"{where}.leaf", base, leaf)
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
        args = None
    relative = bool(ax.get("relative", False))
    column = ax.get("name") or (leaves[0] + ("_ratio" if relative else ""))
    n = ax.get("count")
    if sampler in ("values", "choice"):
        if not isinstance(spec, list) or not spec:
            raise DefinitionError(f"{where}.{sampler}: must be a non-empty list")
        if not bundle:
            for i, v in enumerate(spec):
                if categorical is not None:
                    _choice(f"{where}.{sampler}[{i}]", v, categorical)
                else:
                    _check_scalar(f"{where}.{sampler}[{i}]", leaves[0], v)
            args = list(spec)
    elif sampler == "keys":
        if spec is not True:
            raise DefinitionError(f"{where}.keys: must be true")
        args = []
    elif sampler in ("linspace", "logspace"):
        if not isinstance(spec, list) or len(spec) != 3:
            raise DefinitionError(f"{where}.{sampler}: must be [low, high, n], got {spec!r}")
        lo, hi = _number_list(f"{where}.{sampler}", spec[:2], 2)
        if not isinstance(spec[2], int) or isinstance(spec[2], bool) or spec[2] < 1:
            raise DefinitionError(f"{where}.{sampler}: n must be an integer >= 1, got {spec[2]!r}")
        if lo > hi:
            raise DefinitionError(f"{where}.{sampler}: low {lo:g} > high {hi:g}; must be low <= high")
        if sampler == "logspace" and lo <= 0:
            raise DefinitionError(f"{where}.logspace: endpoints must be > 0 (they are values, not exponents), got {lo:g}")
        args = [lo, hi, spec[2]]
    else:
        a, b = _number_list(f"{where}.{sampler}", spec, 2)
        if sampler in ("uniform", "loguniform", "lhs") and a > b:
            raise DefinitionError(f"{where}.{sampler}: low {a:g} > high {b:g}; must be low <= high")
        if sampler == "loguniform" and a <= 0:
            raise DefinitionError(f"{where}.loguniform: bounds must be > 0, got {a:g}")
        if sampler in ("normal", "lognormal") and b < 0:
            raise DefinitionError(f"{where}.{sampler}: the spread must be >= 0, got {b:g}")
        if sampler == "lognormal" and a <= 0:
            raise DefinitionError(f"{where}.lognormal: the median must be > 0, got {a:g}")
        args = [a, b]
    if sampler in RANDOM_SAMPLERS:
        if combine == "product":
            if n is None:
                raise DefinitionError(f"{where}: a random sampler under combine = 'product' needs 'count'")
        else:
            n = count if n is None else n
            if n is None:
                raise DefinitionError(f"{where}: a random sampler needs 'count' (here or at the top level)")
        if not isinstance(n, int) or n < 1:
            raise DefinitionError(f"{where}.count: must be an integer >= 1, got {n!r}")
    elif n is not None:
        raise DefinitionError(f"{where}.count: only random samplers ({', '.join(RANDOM_SAMPLERS)}) take a count")
    return Axis(column, tuple(leaves), sampler, args, n, relative, categorical, bundle)


def _internal_path(leaf: str) -> str:
    """Degree aliases: ``*_deg`` -> ``*_rad`` and ``*_deg_s`` -> ``*_rad_s`` (values converted)."""
    if leaf.endswith("_deg_s"):
        return leaf[: -len("_deg_s")] + "_rad_s"
    if leaf.endswith("_deg"):
        return leaf[: -len("_deg")] + "_rad"
    return leaf


def _to_internal(leaf: str, values: np.ndarray) -> np.ndarray:
    return values * DEG if _internal_path(leaf) != leaf else values


def _axis_length(ax: Axis) -> int:
    if ax.sampler == "values":
        return len(ax.args)
    if ax.random:
        return ax.count
    if ax.sampler in ("linspace", "logspace"):
        return ax.args[2]
    return ax.count


def _sample(ax: Axis, rng: np.random.Generator, n: int):
    """Draw n values of an axis (reporting values)."""
    s, a = ax.sampler, ax.args
    if ax.bundle:
        picks = np.arange(len(a)) if s == "values" else rng.integers(0, len(a), n)
        return np.array([ax.categorical[i] for i in picks], dtype=object)
    if s == "values":
        return np.array(a, dtype=object if ax.categorical else float)
    if s == "choice":
        return np.array([a[i] for i in rng.integers(0, len(a), n)], dtype=object if ax.categorical else float)
    if s == "keys":  # PRNG key data, one per rollout; the column shows it as one integer
        words = rng.integers(0, 2**32, size=(n, 2), dtype=np.uint64)
        return words[:, 0] * np.uint64(2**32) + words[:, 1]
    if s == "linspace":
        return np.linspace(a[0], a[1], a[2])
    if s == "logspace":
        return np.geomspace(a[0], a[1], a[2])
    if s == "uniform":
        return rng.uniform(a[0], a[1], n)
    if s == "loguniform":
        return np.exp(rng.uniform(math.log(a[0]), math.log(a[1]), n))
    if s == "normal":
        return rng.normal(a[0], a[1], n)
    if s == "lognormal":
        return a[0] * np.exp(rng.normal(0.0, a[1], n))
    if s == "lhs":  # one stratum per draw, strata in random order (a Latin hypercube across axes)
        strata = (rng.permutation(n) + rng.uniform(0.0, 1.0, n)) / n
        return a[0] + (a[1] - a[0]) * strata
    raise AssertionError(s)


def _combine(where: str, axes: list[Axis], combine: str, rng) -> dict:
    """Coordinate columns of every rollout of a part."""
    if not axes:
        return {}
    if combine == "zip":
        lengths = {ax.column: _axis_length(ax) for ax in axes}
        if len(set(lengths.values())) > 1:
            raise DefinitionError(f"{where}: zipped axes must have equal lengths, got {lengths}")
        n = next(iter(lengths.values()))
        return {ax.column: _sample(ax, rng, n) for ax in axes}
    columns = [_sample(ax, rng, _axis_length(ax)) for ax in axes]
    index = np.indices([len(c) for c in columns]).reshape(len(columns), -1)
    return {ax.column: col[idx] for ax, col, idx in zip(axes, columns, index)}


def _quick_axis(ax: Axis, quick: dict) -> Axis:
    ax = copy.deepcopy(ax)
    points = quick["max_points"]
    if ax.sampler == "values" and len(ax.args) > points:
        keep = np.unique(np.linspace(0, len(ax.args) - 1, points).round().astype(int))
        ax.args = [ax.args[i] for i in keep]
        if ax.bundle:
            ax.categorical = tuple(ax.categorical[i] for i in keep)
    elif ax.sampler in ("linspace", "logspace"):
        ax.args = [ax.args[0], ax.args[1], min(ax.args[2], points)]
    elif ax.random:
        ax.count = min(ax.count, quick["count"])
    return ax


def _experiment_leaves(name: str, friction: str = "mixture") -> dict:
    """Leaf assignments that turn a mixture base into experiment ``name``: the whole reference
    mixture (the experiment's family active, the others at their defaults), its friction in the
    base's family ``friction`` (the mixture, or the common family of the swept experiments:
    experiments.common_friction) and the disturbance magnitude (0 when the experiment has none)."""
    exp = experiments.get(name)
    return {
        "reference": _family_params("mixture", exp),
        "friction": experiments.friction_params_in(exp, friction),
        "disturbance.magnitude": float(exp.disturbance_params.magnitude) if exp.disturbance else 0.0,
    }


def _swept_experiments(d: dict) -> list:
    """The experiments an 'experiment' axis can take (every one if its values are not a list)."""
    names = []
    for _, ax in _axis_tables(d):
        if isinstance(ax, dict) and "experiment" in _axis_id(ax):
            values = ax.get("values", ax.get("choice"))
            if not isinstance(values, list) or not all(v in experiments.EXPERIMENTS for v in values):
                return list(experiments.EXPERIMENTS)
            names += values
    return names


def _base_settings(where, base: dict, controller: str, dtype: str, accel: str) -> experiments.Settings:
    settings = experiments.PAPER_SETTINGS[controller]
    overrides = base.get("settings", {})
    for key in overrides:
        _choice(f"{where}.settings", key, list(controllers.CONTROLLERS))
    table = overrides.get(controller, {})
    if not isinstance(table, dict):
        raise DefinitionError(f"{where}.settings.{controller}: must be a table")
    _check_keys(f"{where}.settings.{controller}", table, SETTINGS_KEYS)
    return dataclasses.replace(settings, dtype=dtype, accel_measurement=accel,
                               **{k: (float(v) if isinstance(v, (int, float)) and k.endswith("_s") else v)
                                  for k, v in table.items()})


def read_definition(path: Path, overrides=()) -> tuple[str, dict]:
    """(source, definition) of a TOML definition file with ``--set`` overrides applied; a file
    that cannot be read or parsed is a one-line DefinitionError naming it."""
    source = str(path)
    try:
        raw = tomllib.loads(Path(path).read_text())
    except tomllib.TOMLDecodeError as exc:
        raise DefinitionError(f"{source}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise DefinitionError(f"{source}: cannot read: {exc.strerror}") from None
    return source, apply_set(raw, list(overrides), source)


def in_source(source: str, resolve_fn, *args):
    """``resolve_fn(*args)`` with every DefinitionError or ValueError prefixed by the file name."""
    try:
        return resolve_fn(*args)
    except DefinitionError as exc:
        message = str(exc)
        raise DefinitionError(message if message.startswith(source) else f"{source}: {message}") from None
    except ValueError as exc:
        raise DefinitionError(f"{source}: {exc}") from None


def resolve(name_or_path: str, *, quick: bool = False, overrides: list[tuple[str, Any]] = (),
            dtype: Optional[str] = None) -> Plan:
    """Parse, validate and resolve a sweep into a Plan (raises DefinitionError, one line)."""
    name, path = locate(name_or_path)
    source, definition = read_definition(path, overrides)
    if dtype is not None:
        definition.setdefault("base", {})["dtype"] = dtype
    return in_source(source, _resolve, name, source, definition, quick)


def _resolve(name: str, source: str, d: dict, quick: bool) -> Plan:
    _check_keys("top level", d, TOP_KEYS)
    if "description" not in d:
        raise DefinitionError("description: missing (a one-line description of the sweep)")
    if "axis" in d and "part" in d:
        raise DefinitionError("axis: give either top-level 'axis' tables or 'part' tables, not both")
    ctrl_names = d.get("controllers", list(controllers.PAPER_ORDER))
    if not ctrl_names:
        raise DefinitionError("controllers: must name at least one controller")
    for c in ctrl_names:
        _choice("controllers", c, list(controllers.CONTROLLERS))
    seed = d.get("seed", 0)
    if seed < 0:
        raise DefinitionError(f"seed: must be an integer >= 0, got {seed}")
    combine = d.get("combine", "product")
    _choice("combine", combine, ("product", "zip"))
    count = d.get("count")
    if count is not None and count < 1:
        raise DefinitionError(f"count: must be an integer >= 1, got {count}")
    quick_cfg = dict(QUICK_DEFAULTS)
    _check_keys("quick", d.get("quick", {}), QUICK_KEYS)
    quick_cfg.update(d.get("quick", {}))
    figures = d.get("figures", {})
    _check_keys("figures", figures, FIGURES_KEYS)

    base = d.get("base", {})
    _check_keys("base", base, BASE_KEYS)
    exp_name = base.get("experiment", "tracking_step")
    _choice("base.experiment", exp_name, list(experiments.EXPERIMENTS))
    exp = experiments.get(exp_name)
    dtype = base.get("dtype", "float64")
    _choice("base.dtype", dtype, ("float32", "float64"))
    accel = base.get("accel_measurement", "ideal")
    _choice("base.accel_measurement", accel, sensors.ACCEL_MODES)
    tf = float(base.get("final_time_s", exp.final_time_s))
    if quick:
        tf = min(tf, float(quick_cfg["final_time_s"]))

    parts_raw = d.get("part") or [{"name": "", "axis": d.get("axis", []), "combine": combine, "count": count}]
    uses_experiment = any("experiment" in _axis_id(ax) for _, ax in _axis_tables(d))
    reference = base.get("reference", "mixture" if uses_experiment else exp.reference)
    swept = _swept_experiments(d) if uses_experiment else []
    common = experiments.common_friction(swept) if swept else "mixture"
    friction = base.get("friction", common if uses_experiment else exp.friction)
    _choice("base.reference", reference, list(references.MODELS))
    from tabjax.model import frictions
    _choice("base.friction", friction, list(frictions.MODELS))
    if uses_experiment and (reference != "mixture" or friction not in ("mixture", common)):
        raise DefinitionError(f"base: an 'experiment' axis needs reference = 'mixture' and friction = "
                              f"'mixture'{f' or {common!r}' if common != 'mixture' else ''}")
    disturbance = bool(base.get("disturbance", exp.disturbance or uses_experiment))
    structure = dataclasses.replace(exp, reference=reference, friction=friction, disturbance=disturbance,
                                    reference_params=_family_params(reference, exp),
                                    friction_params=_friction_params(friction, exp))

    rng = np.random.default_rng(seed)
    jobs, index = [], 0
    for j, part in enumerate(parts_raw):
        where = f"part[{j}]" if "part" in d else "axis"
        if not isinstance(part, dict):
            raise DefinitionError(f"{where}: must be a table")
        if "part" in d:
            _check_keys(where, part, PART_KEYS)
        part_name = part.get("name", f"part{j}" if "part" in d else "")
        part_combine = part.get("combine", combine)
        _choice(f"{where}.combine", part_combine, ("product", "zip"))
        part_count = part.get("count", count)
        if part_count is not None and quick:
            part_count = min(part_count, quick_cfg["count"])
        axes_raw = part.get("axis", [])
        if not isinstance(axes_raw, list):
            raise DefinitionError(f"{where}.axis: must be a list of tables ([[axis]])")
        for c in ctrl_names:
            settings = _base_settings("base", base, c, dtype, accel)
            # sensor noise is a sampled-data notion: continuous-time laws see the exact state
            noisy = bool(base.get("sensor_noise", False)) and settings.loop == "sampled"
            cfg, params = experiments.build(structure, c, settings, final_time_s=tf, sensor_noise=noisy)
            params = _apply_fixed(params, base.get("set", {}))
            axes = [_parse_axis(f"{where}[{i}]" if "part" not in d else f"{where}.axis[{i}]", ax, params,
                                part_combine, part_count) for i, ax in enumerate(axes_raw)]
            if quick:
                axes = [_quick_axis(ax, quick_cfg) for ax in axes]
            part_rng = np.random.default_rng([seed, j])  # the same draws for every controller
            coords = _combine(where, axes, part_combine, part_rng)
            size = len(next(iter(coords.values()))) if coords else 1
            assignments = _assignments(axes, coords, params, cfg)
            batched = params
            for leaf, values in assignments:
                batched = set_leaf(batched, leaf, values)
            try:
                validate_params(batched)
            except ValueError as exc:
                raise DefinitionError(f"{where}: {exc}") from None
            info = settings.as_dict()
            jobs.append(Job(index, part_name, c, cfg, params, info, coords, assignments, size, axes))
            index += 1
    groups = d.get("groups", [])
    columns = {col for job in jobs for col in job.coords}
    for g in groups:
        if g not in columns:
            raise DefinitionError(f"groups: {g!r} is not an axis column; columns: {', '.join(sorted(columns)) or 'none'}")
    canonical = json.dumps({"definition": d, "quick": quick}, sort_keys=True, default=str)
    digest = hashlib.sha256(canonical.encode()).hexdigest()[:16]
    del rng
    return Plan(name, source, d, digest, seed, jobs, groups, figures, quick)


def _family_params(reference: str, exp) -> Any:
    if reference == exp.reference:
        return exp.reference_params
    if reference == "mixture":
        return references.MixtureParams(kind=references.kind_index(exp.reference),
                                        **{exp.reference: exp.reference_params})
    return references.get(reference).params_type()


def _friction_params(friction: str, exp) -> Any:
    if friction == exp.friction:
        return exp.friction_params
    if friction == "mixture":
        extra = {exp.friction: exp.friction_params} if exp.friction_params is not None else {}
        return friction_mixture.MixtureParams(family=friction_mixture.family_index(exp.friction), **extra)
    return None


def _apply_fixed(params: Params, fixed: dict) -> Params:
    for leaf, value in fixed.items():
        if leaf in CATEGORICAL and leaf != "experiment":
            _choice(f"base.set.{leaf}", value, CATEGORICAL[leaf])
            value = CATEGORICAL[leaf].index(value)
        elif not isinstance(value, (int, float, list)) or isinstance(value, bool):
            raise DefinitionError(f"base.set.{leaf}: must be a number or a list of numbers, got {value!r}")
        try:
            get_leaf(params, _internal_path(leaf))
        except ValueError as exc:
            raise DefinitionError(f"base.set: {exc}") from None
        values = np.asarray(value, float)
        params = set_leaf(params, _internal_path(leaf), _to_internal(leaf, values) if values.ndim == 0 else tuple(_to_internal(leaf, values)))
    return params


def _assignments(axes: list[Axis], coords: dict, params: Params, cfg: LoopConfig) -> list:
    """(internal leaf path, per-rollout internal values) for every swept leaf."""
    out = []
    for ax in axes:
        values = coords[ax.column]
        for leaf in ax.leaves:
            if leaf == "experiment":
                per_row = [_experiment_leaves(v, cfg.friction) for v in values]
                for key in per_row[0]:
                    stacked = jax.tree_util.tree_map(lambda *xs: np.asarray(xs), *[row[key] for row in per_row])
                    out.append((key, stacked))
                if cfg.controller == "lqr":
                    angles = [experiments.reference_centre_rad(experiments.get(v).reference,
                                                               experiments.get(v).reference_params) for v in values]
                    out.append(("gains.linearization_angle_rad", np.asarray(angles, float)))
            elif ax.bundle:
                tables = [ax.args[ax.categorical.index(v)] for v in values]
                if leaf in CATEGORICAL:
                    default = CATEGORICAL[leaf][int(np.asarray(get_leaf(params, leaf)))]
                    column = [t.get(leaf, default) for t in tables]
                    out.append((leaf, np.array([CATEGORICAL[leaf].index(v) for v in column])))
                else:
                    internal = _internal_path(leaf)
                    default = float(np.asarray(get_leaf(params, internal)))
                    column = np.array([float(_to_internal(leaf, np.asarray(t[leaf], float))) if leaf in t else default
                                       for t in tables])
                    out.append((internal, column))
            elif ax.sampler == "keys":
                words = np.asarray(values, np.uint64)
                out.append((leaf, np.stack([words >> np.uint64(32), words & np.uint64(2**32 - 1)], axis=1).astype(np.uint32)))
            elif ax.categorical is not None:
                out.append((leaf, np.array([ax.categorical.index(v) for v in values])))
            else:
                internal = _internal_path(leaf)
                v = _to_internal(leaf, np.asarray(values, float))
                if ax.relative:
                    v = v * np.asarray(get_leaf(params, internal), float)
                out.append((internal, v))
    return out
