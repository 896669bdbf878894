"""Rare-event definitions (``sweeps/rare_*.toml``): the shared ``[base]``, the random inputs
(``[[input]]`` tables, each one leaf with one distribution), the failure event (``[spec]``, or a
``[limit_state]`` metric with a threshold) and the estimators' sizes (``[estimator]``).
:func:`resolve` returns a :class:`RareStudy` (one-line DefinitionError on bad input).

Every input is a transform of one standard normal coordinate u (the estimators work in that
space): ``normal = [mean, sd]`` is mean + sd u; ``lognormal = [median, sigma]`` (sigma of the
log) is median exp(sigma u); ``uniform = [low, high]`` is low + (high - low) Phi(u);
``truncnormal = [mean, sd, low, high]`` is the normal's inverse CDF over [low, high] at Phi(u).
``relative = true`` multiplies the location and scale by the base value of the leaf.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Optional

import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr, ndtri

from tabjax.definitions import _reading as reading, _schema as schema
from tabjax.definitions._margins import check_spec
from tabjax.definitions._margins import resolve as margins_resolve
from tabjax.definitions._schema import CATEGORICAL, check_keys, choice, integer, positive
from tabjax.errors import DefinitionError
from tabjax.model import frictions
from tabjax.sim._loop import get_leaf, set_leaf
from tabjax.sim._validation import validate_params
from tabjax.definitions._axes import number_list

DISTRIBUTIONS = {"normal": 2, "lognormal": 2, "uniform": 2, "truncnormal": 4}
TOP_KEYS = {"description": str, "controller": str, "seed": int, "base": dict, "input": list, "spec": dict,
            "limit_state": dict, "estimator": dict, "quick": dict}
INPUT_KEYS = {"leaf": str, "name": str, "relative": bool, "source": str,
              **{k: list for k in DISTRIBUTIONS}}
LIMIT_KEYS = {"metric": str, "threshold": (int, float)}
METHODS = ("subset", "cross_entropy", "monte_carlo")
ESTIMATOR_KEYS = {"methods": list, "samples_per_level": int, "level_probability": (int, float), "max_levels": int,
                  "proposal_sd": (int, float), "ce_samples": int, "ce_quantile": (int, float),
                  "ce_max_iterations": int, "ce_final_samples": int, "mc_samples": int, "batch": int,
                  "search_starts": int, "search_steps": int, "search_learning_rate": (int, float)}
ESTIMATOR_DEFAULTS = {"methods": ["subset", "cross_entropy"], "samples_per_level": 1000, "level_probability": 0.1,
                      "max_levels": 12, "proposal_sd": 0.6, "ce_samples": 1000, "ce_quantile": 0.1,
                      "ce_max_iterations": 12, "ce_final_samples": 2000, "mc_samples": 2000, "batch": 1000,
                      "search_starts": 1, "search_steps": 8, "search_learning_rate": 0.3}
QUICK_DEFAULTS = {"final_time_s": 0.5, "samples_per_level": 40, "ce_samples": 40, "ce_final_samples": 40,
                  "mc_samples": 40, "max_levels": 3, "ce_max_iterations": 3, "search_steps": 1}
METRICS = ("itae", "iae", "ise", "overshoot_deg", "final_error_deg", "max_error_after_3s_deg", "settling_time_s",
           "max_abs_u", "tv_u", "effort")
TAIL = 8.0   # |u| up to which an unbounded input must stay a valid parameter (P(|U| > 8) ~ 1e-15)


# ----------------------------------------------------------------------------- random inputs

@dataclasses.dataclass(frozen=True)
class RandomInput:
    """One random input: ``leaf`` (internal path) = transform of a standard normal u, with
    ``args`` in internal units (relative inputs already scaled by the base value)."""

    column: str
    leaf: str
    distribution: str
    args: tuple
    source: str = ""

    def value(self, u):
        """The physical value at standard normal coordinate(s) u (NumPy or JAX arrays)."""
        a = self.args
        if self.distribution == "normal":
            return a[0] + a[1] * u
        if self.distribution == "lognormal":
            return a[0] * jnp.exp(a[1] * u)
        if self.distribution == "uniform":
            return a[0] + (a[1] - a[0]) * ndtr(u)
        mean, sd, lo, hi = a
        za, zb = (lo - mean) / sd, (hi - mean) / sd
        if za > 0:  # the interval in the upper tail: its mirror image in the lower one keeps the digits
            pa, pb = _phi(-zb), _phi(-za)
            return mean - sd * ndtri(pa + ndtr(-u) * (pb - pa))
        pa, pb = _phi(za), _phi(zb)
        return mean + sd * ndtri(pa + ndtr(u) * (pb - pa))

    def support(self) -> tuple:
        """(lowest, highest) value the estimators can draw: the bounds, or u = -/+ TAIL."""
        if self.distribution in ("uniform", "truncnormal"):
            return float(self.args[-2]), float(self.args[-1])
        return float(self.value(-TAIL)), float(self.value(TAIL))


def _phi(z: float) -> float:
    """The standard normal CDF of a number (constants of the transforms, outside any trace)."""
    return 0.5 * math.erfc(-z / math.sqrt(2.0))


def truncated_mass(mean: float, sd: float, lo: float, hi: float) -> float:
    """P(lo <= X <= hi) for X ~ N(mean, sd^2), computed in the tail nearer the interval."""
    za, zb = (lo - mean) / sd, (hi - mean) / sd
    return _phi(-za) - _phi(-zb) if za > 0 else _phi(zb) - _phi(za)


def parse_input(where: str, table: dict, params) -> RandomInput:
    """The RandomInput of an ``[[input]]`` table, checked on ``params`` (DefinitionError)."""
    if not isinstance(table, dict):
        raise DefinitionError(f"{where}: must be a table")
    unknown = [k for k in table if k not in INPUT_KEYS]
    if unknown:
        raise DefinitionError(f"{where}.{unknown[0]}: unknown key; an input takes leaf, name, relative, source and "
                              f"one distribution of {', '.join(DISTRIBUTIONS)}")
    check_keys(where, table, INPUT_KEYS)
    if "leaf" not in table:
        raise DefinitionError(f"{where}: missing key 'leaf' (a parameter path such as 'plant.m')")
    leaf = table["leaf"]
    if leaf in CATEGORICAL or leaf == "experiment" or leaf.endswith("key"):
        raise DefinitionError(f"{where}.leaf: {leaf!r} is not a numeric parameter (a random input is a number)")
    node = schema.check_leaf(f"{where}.leaf", params, leaf, scalar=True)
    path = schema.internal_path(leaf, params)
    if not np.issubdtype(np.asarray(node).dtype, np.floating) and not np.issubdtype(np.asarray(node).dtype, np.integer):
        raise DefinitionError(f"{where}.leaf: {leaf!r} is not a numeric parameter")
    if np.issubdtype(np.asarray(node).dtype, np.integer):
        raise DefinitionError(f"{where}.leaf: {leaf!r} holds an integer; a random input is a continuous parameter")
    given = [k for k in DISTRIBUTIONS if k in table]
    if len(given) != 1:
        raise DefinitionError(f"{where}: give exactly one distribution of {', '.join(DISTRIBUTIONS)} "
                              f"(normal = [mean, sd], lognormal = [median, sigma of the log], uniform = [low, high], "
                              f"truncnormal = [mean, sd, low, high]); got {given or 'none'}")
    dist = given[0]

    args = number_list(f"{where}.{dist}", table[dist], DISTRIBUTIONS[dist])
    relative = table.get("relative", False)
    scale = float(np.asarray(get_leaf(params, path), float)) if relative else 1.0
    if relative and scale == 0:
        raise DefinitionError(f"{where}.relative: the base value of {leaf} is 0; give absolute values")
    if relative and scale < 0 and dist == "lognormal":
        raise DefinitionError(f"{where}.relative: the base value of {leaf} is {scale:g} < 0, and a lognormal "
                              "value must be > 0; give absolute values")
    if not relative:  # units of the leaf (degrees to radians) for every argument but a log's sigma
        args = [v if (dist == "lognormal" and k == 1) else float(schema.to_internal(leaf, np.asarray(v, float), params))
                for k, v in enumerate(args)]
    where_d = f"{where}.{dist}"
    if dist == "normal" and args[1] <= 0:
        raise DefinitionError(f"{where_d}: the standard deviation must be > 0, got {args[1]:g}")
    if dist == "lognormal" and (args[0] <= 0 or args[1] <= 0):
        raise DefinitionError(f"{where_d}: the median and sigma (of the log) must be > 0, got {args[0]:g}, {args[1]:g}")
    if dist == "uniform" and not args[1] > args[0]:
        raise DefinitionError(f"{where_d}: high must exceed low, got [{args[0]:g}, {args[1]:g}]")
    if dist == "truncnormal":
        if args[1] <= 0:
            raise DefinitionError(f"{where_d}: the standard deviation must be > 0, got {args[1]:g}")
        if not args[3] > args[2] or truncated_mass(*args) <= 1e-300:
            raise DefinitionError(f"{where_d}: the truncation [{args[2]:g}, {args[3]:g}] excludes all the mass of "
                                  f"N({args[0]:g}, {args[1]:g}^2); give low < high around the mean")
    if relative:
        args = [a * scale for a in args]
        if scale < 0 and dist in ("uniform", "truncnormal"):
            args[-2:] = sorted(args[-2:])
        if dist != "uniform":
            args[1] = abs(args[1]) if dist != "lognormal" else args[1] / scale
    source = table.get("source", "")
    return RandomInput(table.get("name") or path, path, dist, tuple(args), source)


# ----------------------------------------------------------------------------- the definition

@dataclasses.dataclass
class RareStudy(reading.Resolved):
    """A resolved rare-event definition, for one controller."""

    controller: str
    inputs: tuple
    cfg: Any              # the rollouts of the estimators (horizon at the smallest control period)
    params: Any
    failure: dict         # {"spec": {metric: bound}} or {"metric": name, "threshold": value}
    estimator: dict
    quick: bool
    description: str = ""

    @property
    def dimension(self) -> int:
        """Number of random inputs (the standard normal space's dimension)."""
        return len(self.inputs)


def shipped() -> dict[str, Path]:
    """Shipped rare-event studies -> files (sweeps/rare_*.toml)."""
    return reading.shipped("rare")


def locate(name_or_path: str) -> tuple[str, Path]:
    """(name, file) of a shipped rare-event study or a TOML path."""
    return reading.locate(name_or_path, "rare", "rare-event study")


def resolve(name_or_path: str, *, quick: bool = False, overrides=(), seed: Optional[int] = None) -> RareStudy:
    """Parse and validate a rare-event definition (one-line DefinitionError on bad input)."""
    name, path = locate(name_or_path)
    source, d = reading.read(path, overrides)
    if seed is not None:
        d["seed"] = seed
    return reading.in_source(source, _resolve, name, source, d, quick)


def _estimator(d: dict, quick: bool, quick_cfg: dict) -> dict:
    table = d.get("estimator", {})
    check_keys("estimator", table, ESTIMATOR_KEYS)
    est = {**ESTIMATOR_DEFAULTS, **table}
    est["methods"] = schema.names_list("estimator.methods", est["methods"], METHODS, "estimator")
    for key in ("samples_per_level", "ce_samples", "ce_final_samples", "mc_samples", "batch", "search_starts"):
        integer(f"estimator.{key}", est[key], 1, schema.MAX_POINTS, "rollouts of one batch")
    for key in ("max_levels", "ce_max_iterations"):
        integer(f"estimator.{key}", est[key], 1, 100)
    integer("estimator.search_steps", est["search_steps"], 0, 1000)
    for key in ("level_probability", "ce_quantile"):
        v = est[key]
        if not schema.finite(v) or not 0 < v < 1:
            raise DefinitionError(f"estimator.{key}: must lie in (0, 1) (a level's conditional probability), "
                                  f"got {schema.shown(v)}")
    p0, n = float(est["level_probability"]), est["samples_per_level"]
    if quick:
        est.update({k: min(est[k], quick_cfg[k]) for k in QUICK_DEFAULTS if k in est})
        n = est["samples_per_level"]
    if int(round(n * p0)) < 1 or n % max(1, int(round(n * p0))):
        raise DefinitionError(f"estimator.samples_per_level: {n} x level_probability {p0:g} must be a whole number of "
                              "seeds that divides it (the chains of a level have equal lengths)")
    positive("estimator.proposal_sd", est["proposal_sd"])
    positive("estimator.search_learning_rate", est["search_learning_rate"])
    return est


def _failure(d: dict, cfg, controller: str) -> dict:
    if "limit_state" in d and "spec" in d:
        raise DefinitionError("limit_state: give either [spec] (failure: invalid or outside it) or [limit_state], "
                              "not both")
    if "limit_state" in d:
        table = d["limit_state"]
        check_keys("limit_state", table, LIMIT_KEYS)
        if "metric" not in table or "threshold" not in table:
            raise DefinitionError("limit_state: give metric and threshold (failure: invalid or metric > threshold)")
        metric = table["metric"]
        choice("limit_state.metric", metric, METRICS)
        if metric not in cfg.metric_names:
            raise DefinitionError(f"limit_state.metric: {metric!r} is not computed for this experiment; choose from "
                                  f"{', '.join(m for m in METRICS if m in cfg.metric_names)}")
        return {"metric": metric, "threshold": positive("limit_state.threshold", table["threshold"])}
    plan_m = margins_resolve()
    spec = dict(plan_m.specs.get(controller, {k: v for k, v in plan_m.definition.get("spec", {}).items()
                                              if not isinstance(v, dict)}))
    own = d.get("spec", {})
    for key in own:
        if key not in cfg.metric_names and key in METRICS:
            raise DefinitionError(f"spec.{key}: not computed for this experiment")
    check_spec("spec", own)
    spec.update(own)
    for key, bound in spec.items():
        positive(f"spec.{key}", bound)
        if key not in cfg.metric_names:
            raise DefinitionError(f"spec.{key}: {key!r} is not computed for this experiment")
    return {"spec": {k: float(v) for k, v in spec.items()}}


def _resolve(name, source, d, quick) -> RareStudy:
    check_keys("top level", d, TOP_KEYS)
    if "description" not in d:
        raise DefinitionError("description: missing (a one-line description of the study)")
    controller = schema.controller_ref("controller", d.get("controller", "afsmc"))
    seed = schema.seed_of(d)
    quick_cfg = schema.quick_table(d, QUICK_DEFAULTS)
    base = schema.parse_base(d, quick_final_time_s=quick_cfg["final_time_s"] if quick else None,
                             families=[f for f in frictions.MODELS if f != "mixture"])
    settings = base.settings(controller)
    _, params = base.build(controller, settings=settings)
    tables = d.get("input", [])
    if not tables:
        raise DefinitionError("input: declare at least one [[input]] (a leaf and its distribution)")
    inputs = tuple(parse_input(f"input[{i}]", t, params) for i, t in enumerate(tables))
    leaves = [x.leaf for x in inputs]
    for leaf in leaves:
        if leaves.count(leaf) > 1:
            raise DefinitionError(f"input: {leaf!r} is drawn twice")
    columns = [x.column for x in inputs]
    if len(set(columns)) != len(columns):
        raise DefinitionError(f"input: two inputs share a name: {columns}")
    period = next((x for x in inputs if x.leaf == "timing.control_period_s"), None)
    if period is not None:  # the horizon needs tf / T_min samples; longer periods stop at tf
        t_min = period.support()[0]
        if t_min <= 0:
            raise DefinitionError(f"{period.column}: the control period reaches {t_min:g} s; bound it above 0 "
                                  "(lognormal or truncnormal)")
        ratio = settings.control_period_s / settings.plant_step_s
        settings = dataclasses.replace(settings, control_period_s=t_min, plant_step_s=t_min / ratio)
    cfg, params = base.build(controller, settings=settings)
    if period is not None:
        params = set_leaf(params, "timing.control_period_s", np.asarray(period.value(0.0), float))
    # every value the estimators can draw must be a valid plant: the support's ends, leaf by leaf
    corners = params
    for x in inputs:
        corners = set_leaf(corners, x.leaf, np.array(x.support()))
    try:
        validate_params(corners)
    except ValueError as exc:
        raise DefinitionError(f"input: a value the distributions reach (u = +/-{TAIL:g} or the bounds) is not a valid "
                              f"parameter: {exc}; bound the input (lognormal, truncnormal)") from None
    failure = _failure(d, cfg, controller)
    est = _estimator(d, quick, quick_cfg)
    return RareStudy(name, source, d, reading.digest(d, quick), seed, controller, inputs, cfg, params, failure, est,
                     quick, d["description"])
