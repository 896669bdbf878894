"""Equal comparisons (``sweeps/compare_*.toml``): every controller tuned by the same objective,
optimiser and rollout budget on one training set, then evaluated on a held-out set.

The uncertainty comes from a sweep definition (``set = "hardware_monte_carlo"``, or a path
relative to this file): its ``[base]``
and its random axes are the training and held-out draws (another seed for each), so the
comparison runs on exactly the set the sweep studies. A ``[base]`` table here overrides the set's.
``[tune]`` names each controller's tuned leaves; ``groups`` (default: the set's) the held-out
coordinates by which the summary breaks the success rates down. Every other table (``[objective]``,
``[optimizer]``, ``[train]``, ``[heldout]``, ``[quick]``) is a tuning problem's
(:mod:`tabjax.definitions._tune`) and applies to every controller alike. ``[spec]`` is the success
criterion of the held-out tables: a valid rollout within every bound.

:func:`resolve` returns a :class:`ComparisonStudy` with one resolved TuningProblem per controller
(one-line DefinitionError on bad input).
"""
from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

from tabjax.definitions import _reading as reading, _schema as schema, _tune as tune_defs
from tabjax.definitions._schema import check_keys, choice
from tabjax.model import controllers as controllers_mod
from tabjax.errors import DefinitionError

TOP_KEYS = {"description": str, "controllers": list, "seed": int, "set": str, "base": dict, "train": dict,
            "heldout": dict, "objective": dict, "optimizer": dict, "spec": dict, "tune": dict, "quick": dict,
            "groups": list, "validation": dict, "grid": dict}
SPEC_METRICS = schema.SPEC_METRICS   # the metrics a [spec] may bound (a sweep's too)
QUICK_DEFAULTS = dict(tune_defs.QUICK_DEFAULTS)


@dataclasses.dataclass
class ComparisonStudy:
    """A resolved comparison: the set it draws from and one tuning problem per controller."""

    name: str
    source: str
    definition: dict
    digest: str
    seed: int
    quick: bool
    set_name: str
    controllers: list
    problems: dict          # controller name -> TuningProblem
    spec: dict              # metric -> upper bound (success: valid and within every bound)
    groups: list = dataclasses.field(default_factory=list)  # held-out coordinates the success is broken down by


def locate(name_or_path: str) -> tuple[str, Path]:
    """(name, file) of a shipped comparison (sweeps/compare_*.toml) or a TOML path."""
    return reading.locate(name_or_path, "compare", "comparison")


def resolve(name_or_path: str, *, quick: bool = False, overrides=(), seed=None) -> ComparisonStudy:
    """Parse and validate a comparison definition (one-line DefinitionError on bad input)."""
    name, path = locate(name_or_path)
    source, d = reading.read(path, overrides)
    if seed is not None:
        d["seed"] = seed
    return reading.in_source(source, _resolve, name, source, d, quick)


def _resolve(name, source, d, quick) -> ComparisonStudy:
    check_keys("top level", d, TOP_KEYS)
    if "description" not in d:
        raise DefinitionError("description: missing (a one-line description)")
    seed = schema.seed_of(d)
    if "set" not in d:
        raise DefinitionError(f"set: missing; name the sweep whose uncertainty set the comparison draws from "
                              f"(shipped: {', '.join(reading.shipped('sweep'))}) or a sweep's TOML path")
    set_name, set_d, axes = tune_defs.uncertainty_set(d["set"], source, "a comparison")
    base = tune_defs.merge(set_d.get("base", {}), d.get("base", {}))
    controllers = schema.controller_names(d)
    table = d.get("tune", {})
    if not isinstance(table, dict):
        raise DefinitionError("tune: must be a table of controller = [tuned gains leaves]")
    for key in table:  # a table of a controller the comparison does not run is ignored
        choice("tune", key, list(controllers_mod.CONTROLLERS))
    spec = schema.spec_table(d)
    train = d.get("train", {})
    heldout = d.get("heldout", {})
    check_keys("train", train, {"count": int, "seed": int})
    check_keys("heldout", heldout, {"count": int, "seed": int})
    validation = d.get("validation", {})
    check_keys("validation", validation, {"count": int, "seed": int})
    grid = d.get("grid", {})
    if not isinstance(grid, dict):
        raise DefinitionError("grid: must be a table of controller = [one or two tuned leaves], points, decades")
    for key in grid:
        if key not in ("points", "decades"):
            choice("grid", key, list(controllers_mod.CONTROLLERS))
    problems = {}
    refs = d.get("controllers")
    for i, controller in enumerate(controllers):
        if controller not in table:
            raise DefinitionError(f"tune.{controller}: missing; name the gains leaves to tune, e.g. {controller} = ['gains.a']")
        problem_d = {
            "description": f"{d['description']} ({controller})",
            "controller": refs[i] if refs else controller,
            "seed": seed,
            "base": base,
            "train": {**train, "axis": copy.deepcopy(axes)},
            "heldout": {"count": 64, "seed": seed + 1000, **heldout, "axis": copy.deepcopy(axes)},
            "validation": {"count": 64, "seed": seed + 2000, **validation, "axis": copy.deepcopy(axes)},
            "spec": d.get("spec", {}),
            "grid": {**{k: v for k, v in grid.items() if k in ("points", "decades")},
                     **({"leaves": grid[controller]} if controller in grid else {})},
            "objective": d.get("objective", {}),
            "params": {"tune": table[controller]},
            "optimizer": d.get("optimizer", {}),
            "quick": d.get("quick", {}),
        }
        try:
            problem = tune_defs.resolve_table(f"{name}_{controller}", source, problem_d, quick)
        except DefinitionError as exc:  # the tables are this file's: name them as written here
            message = (str(exc).removeprefix(f"{source}: ").replace("params.tune", f"tune.{controller}")
                       .replace("grid.leaves", f"grid.{controller}"))
            raise DefinitionError(message) from None
        problems[controller] = problem
    groups = d.get("groups", set_d.get("groups", []))
    coordinates = next(iter(problems.values())).heldout_coords
    for i, g in enumerate(groups):
        if g not in coordinates:
            raise DefinitionError(f"groups[{i}]: {schema.shown(g)} is not a coordinate of the held-out draws; "
                                  f"coordinates: {', '.join(coordinates)}")
    return ComparisonStudy(name, source, d, reading.digest(d, quick), seed, quick, set_name, controllers, problems, spec,
                           list(groups))
