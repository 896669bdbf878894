"""Tuning problems (``sweeps/tune_*.toml``): the shared schema (``[base]``, axes) plus the
tuned leaves (``[params]``), the robust objective (``[objective]``), the training and held-out
sets (``[train]``, ``[heldout]``: random axes), the optimiser and the random-search baseline.
:func:`resolve` returns a :class:`TuningProblem` (one-line DefinitionError on bad input)."""
from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from tabjax.definitions import _axes as axes, _reading as reading, _schema as schema
from tabjax.definitions._schema import check_keys, choice, number
from tabjax.errors import DefinitionError
from tabjax.model import controllers
from tabjax.sim._channel import lines_for
from tabjax.sim._loop import get_leaf, set_leaf
from tabjax.sim._validation import validate_params

TOP_KEYS = {"description": str, "controller": str, "set": str, "seed": int, "base": dict, "train": dict, "heldout": dict,
            "objective": dict, "params": dict, "optimizer": dict, "random_search": dict, "quick": dict,
            "validation": dict, "spec": dict, "grid": dict}
SET_KEYS = {"count": int, "seed": int, "axis": list}
OBJECTIVE_KEYS = {"kind": str, "temperature": (int, float), "metric": str, "cvar_weight": (int, float), "cvar_level": (int, float),
                  "overshoot_weight": (int, float), "effort_weight": (int, float),
                  "chattering_weight": (int, float), "invalid_weight": (int, float)}
PARAMS_KEYS = {"tune": list, "fuzzy": bool}
OPTIMIZER_KEYS = {"steps": int, "learning_rate": (int, float), "clip_norm": (int, float), "schedule": str,
                  "checkpoint_every": int, "gradient": str, "method": str, "population": int, "generations": int,
                  "step_size": (int, float), "seed": int, "auto_min_finite": (int, float),
                  "auto_max_exponent": (int, float), "start": str}
METHODS = ("adam", "cmaes", "es", "auto", "grid")
OBJECTIVE_KINDS = ("metric", "success")
# success: the surrogate's relative temperature (tabjax.studies._tune_objective): a bound's term is
# the relative excess beyond it, smoothed over 5 % of the bound
SUCCESS_TEMPERATURE = 0.05
GRID_KEYS = {"leaves": list, "points": int, "decades": (int, float)}
# the grid baseline: 7 x 7 log-spaced values, one decade either side of the initial gains
GRID_POINTS = 7
GRID_DECADES = 1.0
# auto: Adam where the gradient is informative at the initial gains (at least this fraction of the
# training members has a finite derivative, and the loop's largest tangent growth rate is at most
# this many 1/s: a tangent that does not grow over the horizon), CMA-ES elsewhere (docs/tune.md).
AUTO_MIN_FINITE = 0.9
AUTO_MAX_EXPONENT = 0.0
GRADIENT_MODES = ("auto", "forward", "reverse")
# auto: forward mode up to this many tuned scalars, reverse mode above. Forward mode pushes one
# tangent per scalar through the scan alongside the primal (vmapped, so the primal runs once);
# reverse mode stores the carry (checkpointed) and walks the scan back: forward mode's cost grows
# with the count, reverse mode's does not (the bench measures both: results/bench/bench.json).
FORWARD_MODE_MAX_SCALARS = 20
RANDOM_KEYS = {"log_range": list}
QUICK_DEFAULTS = {"final_time_s": 1.0, "train_count": 4, "heldout_count": 16, "steps": 3, "generations": 3,
                  "validation_count": 8, "grid_points": 3}
METRICS = ("itae", "ise", "iae")
FUZZY_LEAVES = ("gains.fuzzy.alpha_centres_deg", "gains.fuzzy.alpha_sigma_deg",
                "gains.fuzzy.rate_centres_deg_s", "gains.fuzzy.rate_sigma_deg_s")


@dataclasses.dataclass
class TuningProblem:
    """A resolved tuning definition."""

    name: str
    source: str
    definition: dict
    digest: str
    controller: str
    cfg: Any
    params: Any
    train: list            # (leaf, values) assignments, batch axis first
    train_coords: dict
    heldout: list
    heldout_coords: dict
    leaves: list           # tuned leaf paths
    transforms: dict       # leaf -> "log" | "identity"
    objective: dict
    optimizer: dict
    random_log_range: tuple
    seed: int
    quick: bool
    validation: list = dataclasses.field(default_factory=list)   # the keep-the-defaults test's draws
    validation_coords: dict = dataclasses.field(default_factory=dict)
    spec: dict = dataclasses.field(default_factory=dict)          # metric -> upper bound ("meets spec")
    grid: dict = dataclasses.field(default_factory=dict)          # leaves, points, decades of method "grid"


def locate(name_or_path: str) -> tuple[str, Path]:
    """(name, file) of a shipped tuning definition (sweeps/tune_*.toml) or a TOML path."""
    return reading.locate(name_or_path, "tune", "tuning problem")


def shipped() -> dict[str, Path]:
    """Shipped tuning problems -> reading."""
    return reading.shipped("tune")


def _draw(where, table, params, cfg, default_seed, quick_count):
    check_keys(where, table, SET_KEYS)
    count = schema.integer(f"{where}.count", table.get("count"), 1, schema.MAX_POINTS, "members of a set")
    if quick_count is not None:
        count = min(count, quick_count)
    seed = schema.integer(f"{where}.seed", table.get("seed", default_seed), 0)
    drawn = [axes.parse_axis(f"{where}.axis[{i}]", ax, params, "zip", count)
            for i, ax in enumerate(table.get("axis", []))]
    columns = [ax.column for ax in drawn]
    for column in columns:
        if columns.count(column) > 1:
            raise DefinitionError(f"{where}.axis: two axes have the column {column!r}; give one a 'name'")
    if any(not ax.random for ax in drawn):
        raise DefinitionError(f"{where}.axis: training and held-out sets take random samplers "
                              f"({', '.join(axes.RANDOM_SAMPLERS)})")
    coords = axes.combine(where, drawn, "zip", np.random.default_rng(seed))
    return axes.assignments(drawn, coords, params, cfg), coords, count


def merge(base: dict, over: dict) -> dict:
    """``base`` with ``over``'s keys, tables merged key by key."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def uncertainty_set(where, source: str, what: str) -> tuple[str, dict, list]:
    """(name, definition, axes) of the sweep named by ``set`` (a shipped name or a TOML path,
    relative to ``source``'s folder): the uncertainty set a study draws its sets from."""
    if isinstance(where, str) and where.endswith(".toml") and not Path(where).is_absolute():
        where = str(Path(source).parent / where)  # a path is taken relative to this file
    try:
        set_name, set_path = reading.locate(where, "sweep")
        _, set_d = reading.read(set_path, ())
    except DefinitionError as exc:
        raise DefinitionError(f"set: {exc}") from None
    if "part" in set_d:
        raise DefinitionError(f"set: {where!r} has parts; {what} draws from one set of axes")
    axes = set_d.get("axis", [])
    if not axes:
        raise DefinitionError(f"set: {where!r} has no axes to draw from")
    return set_name, set_d, axes


def resolve(name_or_path: str, *, quick: bool = False, overrides=(), steps=None, lr=None, seed=None) -> TuningProblem:
    """Parse and validate a tuning definition (one-line DefinitionError on bad input)."""
    name, path = locate(name_or_path)
    source, d = reading.read(path, overrides)
    if steps is not None:
        d.setdefault("optimizer", {})["steps"] = steps
    if lr is not None:
        d.setdefault("optimizer", {})["learning_rate"] = lr
    if seed is not None:
        d["seed"] = seed
    return reading.in_source(source, _resolve, name, source, d, quick)


def resolve_table(name: str, source: str, d: dict, quick: bool = False) -> TuningProblem:
    """A tuning problem from a definition table ``d`` built by another file kind (a comparison
    builds one per controller); errors name ``source``."""
    return reading.in_source(source, _resolve, name, source, d, quick)


def _resolve(name, source, d, quick) -> TuningProblem:
    check_keys("top level", d, TOP_KEYS)
    if "set" in d:  # the sweep's [base] under this file's, and its axes for every set without its own
        _, set_d, set_axes = uncertainty_set(d["set"], source, "a tuning problem")
        d = {**d, "base": merge(set_d.get("base", {}), d.get("base", {}))}
        for key in ("train", "validation", "heldout"):
            d[key] = {"axis": copy.deepcopy(set_axes), **d.get(key, {})}
    if "description" not in d:
        raise DefinitionError("description: missing (a one-line description)")
    controller = schema.controller_ref("controller", d.get("controller", "afsmc"))
    seed = schema.seed_of(d)
    quick_cfg = schema.quick_table(d, QUICK_DEFAULTS)
    base = schema.parse_base(d, quick_final_time_s=quick_cfg["final_time_s"] if quick else None)
    cfg, params = base.build(controller)
    optimizer = _optimizer(d, cfg, seed, quick_cfg if quick else None)
    spec = _spec(d, cfg)
    objective = _objective(d, cfg, spec)
    leaves, transforms, scalars = _tuned_leaves(d, params)
    gradient = optimizer["gradient"]
    if gradient == "auto":
        gradient = "forward" if scalars <= FORWARD_MODE_MAX_SCALARS else "reverse"
    if gradient == "forward":  # no stored trajectory to rematerialise
        optimizer["checkpoint_every"] = 0
    optimizer.update(gradient=gradient, tuned_scalars=scalars)
    cfg = dataclasses.replace(cfg, checkpoint_every=optimizer["checkpoint_every"])
    cfg, draws = _draws(d, params, cfg, seed, quick_cfg if quick else None)
    (train, train_coords), (heldout, heldout_coords), (validation, validation_coords) = draws
    lo, hi = _random_search(d)
    grid = _grid(d.get("grid", {}), leaves, transforms, quick_cfg["grid_points"] if quick else None)
    return TuningProblem(name, source, d, reading.digest(d, quick), controller, cfg, params, train, train_coords,
                         heldout, heldout_coords, leaves, transforms, objective, optimizer, (lo, hi), seed, quick,
                         validation, validation_coords, spec, grid)


def _optimizer(d: dict, cfg, seed: int, quick_cfg) -> dict:
    """``[optimizer]``: the gradient method's and the population methods' settings (``quick_cfg``:
    the [quick] caps, or None). ``gradient`` is still the file's ("auto" resolved by the caller)."""
    opt = d.get("optimizer", {})
    check_keys("optimizer", opt, OPTIMIZER_KEYS)
    steps = schema.integer("optimizer.steps", opt.get("steps", 60), 1, schema.MAX_ITERATIONS, "optimizer steps")
    if quick_cfg:
        steps = min(steps, quick_cfg["steps"])
    schedule = opt.get("schedule", "cosine")
    choice("optimizer.schedule", schedule, ("cosine", "constant"))
    every = opt.get("checkpoint_every", max(1, int(math.sqrt(cfg.n_steps))))
    if not isinstance(every, int) or every < 0:
        raise DefinitionError(f"optimizer.checkpoint_every: must be an integer >= 0, got {every!r}")
    gradient = opt.get("gradient", "auto")
    choice("optimizer.gradient", gradient, GRADIENT_MODES)
    optimizer = {"steps": steps, "schedule": schedule,
                 "learning_rate": number("optimizer.learning_rate", opt.get("learning_rate", 0.05), 0, lo_open=True),
                 "clip_norm": number("optimizer.clip_norm", opt.get("clip_norm", 1.0), 0, lo_open=True),
                 "checkpoint_every": every}
    method = opt.get("method", "adam")
    choice("optimizer.method", method, METHODS)
    population = schema.integer("optimizer.population", opt.get("population", 16), 2, schema.MAX_POINTS,
                                "members of a generation")
    if method == "es" and population % 2:
        raise DefinitionError(f"optimizer.population: method 'es' takes an even population (antithetic pairs), "
                              f"got {population}")
    generations = schema.integer("optimizer.generations", opt.get("generations", 20), 1, schema.MAX_ITERATIONS,
                                 "generations")
    if quick_cfg:
        generations = min(generations, quick_cfg["generations"])
    # 0.5: one standard deviation is a factor e^0.5 = 1.65 on a positive gain (half the random
    # search's default range [0.2, 5] = e^+-1.6 in two sigma), and half the spread of the centres
    optimizer.update(method=method, population=population, generations=generations,
                     step_size=number("optimizer.step_size", opt.get("step_size", 0.5), 0, lo_open=True),
                     seed=schema.integer("optimizer.seed", opt.get("seed", seed), 0),
                     auto_min_finite=number("optimizer.auto_min_finite", opt.get("auto_min_finite", AUTO_MIN_FINITE), 0, 1),
                     auto_max_exponent=number("optimizer.auto_max_exponent",
                                              opt.get("auto_max_exponent", AUTO_MAX_EXPONENT)))

    start = opt.get("start", "defaults")
    choice("optimizer.start", start, ("defaults", "grid"))
    if start == "grid" and method not in ("cmaes", "es"):
        raise DefinitionError(f"optimizer.start: 'grid' starts a population method (cmaes, es) from the grid's best; "
                              f"method is {method!r}")
    optimizer["start"] = start

    optimizer["gradient"] = gradient
    return optimizer


def _objective(d: dict, cfg, spec: dict) -> dict:
    """``[objective]``: the loss each draw counts (kind success needs ``spec``)."""
    obj = d.get("objective", {})
    check_keys("objective", obj, OBJECTIVE_KEYS)
    kind = obj.get("kind", "metric")
    choice("objective.kind", kind, OBJECTIVE_KINDS)
    if kind == "success" and not spec:
        raise DefinitionError("objective.kind: 'success' needs a [spec] table (metric = upper bound, e.g. "
                              "settling_time_s = 3.0) to be a surrogate of")
    metric = obj.get("metric", "itae")
    choice("objective.metric", metric, METRICS)
    objective = {
        "kind": kind,
        "temperature": number("objective.temperature", obj.get("temperature", SUCCESS_TEMPERATURE), 0, lo_open=True),
        "metric": metric,
        "cvar_weight": number("objective.cvar_weight", obj.get("cvar_weight", 0.0 if kind == "success" else 1.0), 0),
        "cvar_level": number("objective.cvar_level", obj.get("cvar_level", 0.9), 0, 1),
        "overshoot_weight": number("objective.overshoot_weight", obj.get("overshoot_weight", 1.0), 0),
        "effort_weight": number("objective.effort_weight", obj.get("effort_weight", 0.0), 0),
        "chattering_weight": number("objective.chattering_weight", obj.get("chattering_weight", 0.0), 0),
        "invalid_weight": number("objective.invalid_weight", obj.get("invalid_weight", 0.1 if kind == "success" else 10.0),
                                 0),
    }
    if objective["overshoot_weight"] and "overshoot_deg" not in cfg.metric_names:
        raise DefinitionError("objective.overshoot_weight: the experiment's reference has no overshoot (not a step); set 0")

    return objective


def _tuned_leaves(d: dict, params) -> tuple[list, dict, int]:
    """``[params]``: (the tuned gains leaves, each one's transform, the scalars they hold)."""
    par = d.get("params", {})
    check_keys("params", par, PARAMS_KEYS)
    leaves = list(par.get("tune", []))
    if par.get("fuzzy", False):
        leaves += [leaf for leaf in FUZZY_LEAVES if leaf not in leaves]
    if not leaves:
        raise DefinitionError("params.tune: name at least one gains leaf to tune, e.g. ['gains.a']")
    transforms = {}
    for leaf in leaves:
        if not isinstance(leaf, str) or not leaf.startswith("gains."):
            raise DefinitionError(f"params.tune: {schema.shown(leaf)} is not a gains leaf (tuned leaves start with 'gains.')")
        if leaves.count(leaf) > 1:
            raise DefinitionError(f"params.tune: {leaf!r} is named twice")
        try:  # (the path as written: the fuzzy sets' own leaves are in degrees)
            node = get_leaf(params, leaf)
        except ValueError as exc:
            raise DefinitionError(f"params.tune: {exc}") from None
        if hasattr(node, "_fields"):
            raise DefinitionError(f"params.tune: {leaf!r} is a group of parameters ({', '.join(node._fields)}), not a leaf")
        value = np.asarray(node, float)
        transforms[leaf] = "identity" if "centres" in leaf else "log"
        if transforms[leaf] == "log" and np.any(value <= 0):
            raise DefinitionError(f"params.tune: {leaf} = {value} must be > 0 to be tuned in log space")
    scalars = sum(int(np.size(get_leaf(params, leaf))) for leaf in leaves)
    return leaves, transforms, scalars


def _draws(d: dict, params, cfg, seed: int, quick_cfg):
    """The training, held-out and validation draws ((assignments, coordinates) each, seeds of
    their own) and ``cfg`` with the delay and latency lines they need."""
    qc = quick_cfg["train_count"] if quick_cfg else None
    train, train_coords, _ = _draw("train", d.get("train", {"count": 8}), params, cfg, seed, qc)
    held_table = copy.deepcopy(d.get("heldout", {}))
    held_table.setdefault("axis", d.get("train", {}).get("axis", []))
    held_table.setdefault("count", 64)
    held_table.setdefault("seed", seed + 1000)
    if held_table["seed"] == d.get("train", {}).get("seed", seed):
        raise DefinitionError("heldout.seed: must differ from the training seed (held-out data must be new)")
    heldout, heldout_coords, _ = _draw("heldout", held_table, params, cfg, seed + 1000,
                                       quick_cfg["heldout_count"] if quick_cfg else None)
    val_table = copy.deepcopy(d.get("validation", {}))
    val_table.setdefault("axis", d.get("train", {}).get("axis", []))
    val_table.setdefault("count", 64)
    val_table.setdefault("seed", seed + 2000)
    if val_table["seed"] in (d.get("train", {}).get("seed", seed), held_table["seed"]):
        raise DefinitionError("validation.seed: must differ from the training and held-out seeds "
                              "(the validation draws are a set of their own)")
    validation, validation_coords, _ = _draw("validation", val_table, params, cfg, seed + 2000,
                                             quick_cfg["validation_count"] if quick_cfg else None)
    for where, drawn in (("train", train), ("heldout", heldout), ("validation", validation)):  # delay and latency lines the draws need
        batched = params
        for leaf, values in drawn:
            batched = set_leaf(batched, leaf, values)
        schema.check_channel_leaves(f"{where}.axis", cfg, [leaf for leaf, _ in drawn])
        cfg = lines_for(cfg, batched)
        try:
            validate_params(batched, cfg)
        except ValueError as exc:
            raise DefinitionError(f"{where}.axis: {exc}") from None
    return cfg, ((train, train_coords), (heldout, heldout_coords), (validation, validation_coords))


def _random_search(d: dict) -> tuple[float, float]:
    """``[random_search] log_range``: the factors a random search draws each gain within."""
    rs = d.get("random_search", {})
    check_keys("random_search", rs, RANDOM_KEYS)
    log_range = rs.get("log_range", [0.2, 5.0])
    if len(log_range) != 2:
        raise DefinitionError(f"random_search.log_range: must be [low, high] (factors > 0), got {schema.shown(log_range)}")
    lo, hi = (number("random_search.log_range", v, 0, lo_open=True) for v in log_range)
    if lo >= hi:
        raise DefinitionError(f"random_search.log_range: low {lo:g} must be < high {hi:g}")
    return lo, hi


def _spec(d: dict, cfg) -> dict:
    """``[spec]`` (tabjax.definitions._schema.spec_table), each metric one the experiment has."""
    spec = schema.spec_table(d)
    for k in spec:
        if k not in cfg.metric_names:
            raise DefinitionError(f"spec.{k}: the experiment has no such metric; it has {', '.join(cfg.metric_names)}")
    return spec


def _grid(table, leaves, transforms, quick_points) -> dict:
    """``[grid]``: the baseline grid (method "grid", or optimizer.start = "grid") over at most two
    positive tuned leaves (default: the first two), ``points`` log-spaced values each over
    ``decades`` either side of the initial gains."""
    check_keys("grid", table, GRID_KEYS)
    positive = [leaf for leaf in leaves if transforms[leaf] == "log"]
    chosen = list(table.get("leaves", positive[:2]))
    if not chosen or len(chosen) > 2:
        raise DefinitionError(f"grid.leaves: one or two tuned leaves, got {schema.shown(chosen)}")
    for leaf in chosen:
        if leaf not in positive:
            raise DefinitionError(f"grid.leaves: {schema.shown(leaf)} is not a positive tuned leaf "
                                  f"(params.tune's: {', '.join(positive) or 'none'})")
    points = schema.integer("grid.points", table.get("points", GRID_POINTS), 2, 101, "values per leaf")
    if quick_points is not None:
        points = min(points, quick_points)
    return {"leaves": chosen, "points": points,
            "decades": number("grid.decades", table.get("decades", GRID_DECADES), 0, lo_open=True)}


