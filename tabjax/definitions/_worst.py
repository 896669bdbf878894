"""Uncertainty sets (``sweeps/worst_*.toml``) for the worst-case study: the shared schema
(``[base]``, axes) plus a box (``[[axis]]`` tables with ``uniform`` or ``loguniform`` bounds), an
optional Fourier function space for the friction profile (``[function]``), the objective, the
search, the sensitivities and the specification (``[spec]``, default that of margins.toml).
:func:`resolve` returns a :class:`WorstCaseStudy` (one-line DefinitionError on bad input)."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Optional

import jax.numpy as jnp
import numpy as np
from optax import projections

from tabjax.definitions import _axes as axes, _reading as reading, _schema as schema
from tabjax.definitions._margins import check_spec
from tabjax.definitions._margins import resolve as margins_resolve
from tabjax.definitions._schema import check_keys, choice, integer, positive
from tabjax.errors import DefinitionError
from tabjax.model import controllers, frictions
from tabjax.sim._loop import get_leaf, set_leaf
from tabjax.sim._validation import validate_params

SURROGATE = {"settling_time_s": "settling_time_smooth_s"}  # climbed instead of the piecewise-constant metric

TOP_KEYS = {"description": str, "controllers": list, "seed": int, "base": dict, "axis": list, "function": dict,
            "objective": dict, "search": dict, "sensitivity": dict, "spec": dict, "quick": dict}
FUNCTION_KEYS = {"leaf": str, "radius_N": (int, float), "bandwidth_rad_s": (int, float), "terms": int}
OBJECTIVE_KEYS = {"metric": str}
SEARCH_KEYS = {"starts": int, "steps": int, "learning_rate": (int, float), "checkpoint_every": int}
SENSITIVITY_KEYS = {"count": int, "metrics": list}
QUICK_DEFAULTS = {"final_time_s": 1.0, "starts": 2, "steps": 2, "count": 2}
METRICS = ("itae", "iae", "ise", "overshoot_deg", "final_error_deg", "max_error_after_3s_deg", "settling_time_s",
           "max_abs_u", "tv_u")


# ----------------------------------------------------------------------------- the uncertainty set

@dataclasses.dataclass(frozen=True)
class BoxAxis:
    """One box coordinate: ``leaves`` (internal paths) take lo + u (hi - lo), or the geometric
    interpolation for ``log``; bounds in internal units (rad, s, N, kg, Pa, m)."""

    column: str
    leaves: tuple
    lo: float
    hi: float
    log: bool

    def value(self, u):
        """Physical value at normalised coordinate u in [0, 1]."""
        if self.log:
            return jnp.exp(math.log(self.lo) + u * (math.log(self.hi) - math.log(self.lo)))
        return self.lo + u * (self.hi - self.lo)

    def coordinate(self, value) -> float:
        """Normalised coordinate of a physical value (may lie outside [0, 1])."""
        if self.hi == self.lo:
            return 0.5
        if self.log:
            return (math.log(value) - math.log(self.lo)) / (math.log(self.hi) - math.log(self.lo))
        return (value - self.lo) / (self.hi - self.lo)


@dataclasses.dataclass(frozen=True)
class FunctionSpace:
    """Fourier coefficients c = radius_N z, ||z||_1 <= 1, over ``terms`` harmonics of
    bandwidth_rad_s / terms: z[:terms] are the cosine and z[terms:] the sine coefficients."""

    leaf: str
    radius_N: float
    bandwidth_rad_s: float
    terms: int

    @property
    def size(self) -> int:
        """Number of free coefficients."""
        return 2 * self.terms

    @property
    def fundamental_rad_s(self) -> float:
        """The lowest harmonic [rad/s]."""
        return self.bandwidth_rad_s / self.terms

    def names(self) -> list:
        """Column names of the coefficients."""
        return ([f"{self.leaf}.cos_N[{k}]" for k in range(self.terms)]
                + [f"{self.leaf}.sin_N[{k}]" for k in range(self.terms)])


@dataclasses.dataclass(frozen=True)
class UncertaintySet:
    """A box and (optionally) a function space; members are dicts {"u": (n_box,), "z": (n_coef,)}."""

    axes: tuple
    function: Optional[FunctionSpace]

    @property
    def names(self) -> list:
        """One name per scalar parameter (box columns, then coefficients)."""
        return [ax.column for ax in self.axes] + (self.function.names() if self.function else [])

    def half_ranges(self) -> np.ndarray:
        """Half the range of each parameter inside the set (internal units)."""
        box = [(ax.hi - ax.lo) / 2 for ax in self.axes]
        return np.asarray(box + [self.function.radius_N] * self.function.size if self.function else box, float)

    def project(self, x):
        """The nearest member of the set to one point (Euclidean in the normalised coordinates)."""
        out = {"u": jnp.clip(x["u"], 0.0, 1.0)}
        out["z"] = projections.projection_l1_ball(x["z"], 1.0) if self.function else x["z"]
        return out

    def physical(self, x) -> dict:
        """{"box": values of the box axes, "coefficients": Fourier coefficients [N]} (internal units)."""
        box = jnp.stack([ax.value(x["u"][i]) for i, ax in enumerate(self.axes)]) if self.axes else jnp.zeros((0,))
        coef = self.function.radius_N * x["z"] if self.function else jnp.zeros((0,))
        return {"box": box, "coefficients": coef}

    def apply(self, params, physical: dict):
        """``params`` with the set's leaves replaced by physical values."""
        for i, ax in enumerate(self.axes):
            for leaf in ax.leaves:
                params = set_leaf(params, leaf, physical["box"][i])
        if self.function:
            f, c = self.function, physical["coefficients"]
            node = get_leaf(params, f.leaf)
            pad = [jnp.zeros_like(c[0])] * (len(node.cos_N) - f.terms)
            params = set_leaf(params, f.leaf, node._replace(
                fundamental_rad_s=jnp.asarray(f.fundamental_rad_s, c.dtype),
                cos_N=tuple(c[k] for k in range(f.terms)) + tuple(pad),
                sin_N=tuple(c[f.terms + k] for k in range(f.terms)) + tuple(pad)))
        return params

    def flat(self, physical: dict):
        """One vector of every scalar parameter (box values, then coefficients)."""
        return jnp.concatenate([physical["box"], physical["coefficients"]])

    def unflat(self, vector):
        """Inverse of :meth:`flat`."""
        n = len(self.axes)
        return {"box": vector[:n], "coefficients": vector[n:]}

    def sample(self, rng: np.random.Generator, n: int) -> dict:
        """n members drawn from the set: uniform in u (uniform or log-uniform per axis), uniform in
        the L1 ball for the coefficients (exponential spacings with random signs)."""
        u = rng.uniform(0.0, 1.0, (n, len(self.axes)))
        if self.function:
            d = self.function.size
            e = rng.exponential(1.0, (n, d + 1))
            z = e[:, :d] / e.sum(axis=1, keepdims=True) * rng.choice([-1.0, 1.0], (n, d))
        else:
            z = np.zeros((n, 0))
        return {"u": u, "z": z}

    def nominal(self, params) -> dict:
        """Normalised coordinates of the base parameters (DefinitionError if outside the set)."""
        u = []
        for ax in self.axes:
            value = float(np.asarray(get_leaf(params, ax.leaves[0])))
            if ax.log and value <= 0:
                raise DefinitionError(f"axis {ax.column}: the base value {value:g} is not > 0, so no log-uniform "
                                      f"range contains it; give 'uniform' bounds")
            c = ax.coordinate(value)
            if not -1e-9 <= c <= 1 + 1e-9:
                raise DefinitionError(f"axis {ax.column}: the base value {value:g} lies outside [{ax.lo:g}, {ax.hi:g}]; "
                                      "the set must contain the nominal point")
            u.append(min(max(c, 0.0), 1.0))
        if self.function:
            node = get_leaf(params, self.function.leaf)
            t = self.function.terms
            if any(float(v) != 0.0 for v in tuple(node.cos_N[t:]) + tuple(node.sin_N[t:])):
                raise DefinitionError(f"function: the base profile has harmonics above terms = {t}")
            c = np.asarray(list(node.cos_N[:t]) + list(node.sin_N[:t]), float)
            if np.abs(c).sum() > self.function.radius_N * (1 + 1e-12):
                raise DefinitionError(f"function.radius_N: the base profile's ||c||_1 = {np.abs(c).sum():g} N exceeds "
                                      f"radius_N = {self.function.radius_N:g} N; the set must contain the nominal point")
            base_w0 = float(np.asarray(node.fundamental_rad_s))
            if np.any(c != 0) and not math.isclose(base_w0, self.function.fundamental_rad_s, rel_tol=1e-12):
                raise DefinitionError(f"function.bandwidth_rad_s: bandwidth / terms = {self.function.fundamental_rad_s:g} rad/s "
                                      f"must equal the base profile's fundamental ({base_w0:g} rad/s) to contain it")
            z = c / self.function.radius_N
        else:
            z = np.zeros(0)
        return {"u": np.asarray(u, float), "z": z}

    def coordinates(self, x) -> dict:
        """Reporting coordinates of one member by name: box values and coefficients in internal
        units (rad, s, N, kg, Pa, m; relative axes as absolute values)."""
        phys = self.physical({"u": np.asarray(x["u"]), "z": np.asarray(x["z"])})
        values = np.asarray(self.flat(phys), float)
        return dict(zip(self.names, values.tolist()))


# ----------------------------------------------------------------------------- the definition

@dataclasses.dataclass
class WorstCaseProblem:
    """A resolved uncertainty-set definition, for one controller."""

    controller: str
    cfg: Any            # metric-only, smooth settling surrogate, checkpointed (search and Monte Carlo)
    params: Any
    cfg64: Any          # the plain float64 rollout for the specification check
    params64: Any
    spec: dict


@dataclasses.dataclass
class WorstCaseStudy(reading.Resolved):
    """A resolved worst-case study."""

    uset: UncertaintySet
    metric: str
    starts: int
    steps: int
    learning_rate: float
    sensitivity_count: int
    sensitivity_metrics: list
    problems: list
    quick: bool


def shipped() -> dict[str, Path]:
    """Shipped uncertainty sets -> files (sweeps/worst_*.toml)."""
    return reading.shipped("worst")


def locate(name_or_path: str) -> tuple[str, Path]:
    """(name, file) of a shipped uncertainty set or a TOML path."""
    return reading.locate(name_or_path, "worst", "uncertainty set")


def resolve(name_or_path: str, *, quick: bool = False, overrides=(), seed: Optional[int] = None) -> WorstCaseStudy:
    """Parse and validate an uncertainty-set definition (one-line DefinitionError on bad input)."""
    name, path = locate(name_or_path)
    source, d = reading.read(path, overrides)
    if seed is not None:
        d["seed"] = seed
    return reading.in_source(source, _resolve, name, source, d, quick)


def _box_axis(where, ax, params) -> BoxAxis:
    parsed = axes.parse_axis(where, ax, params, "zip", 1)
    if parsed.sampler not in ("uniform", "loguniform"):
        raise DefinitionError(f"{where}: an uncertainty set is a box: give 'uniform' or 'loguniform' = [low, high], "
                              f"got {parsed.sampler!r}")
    if parsed.categorical is not None or any(leaf.endswith("key") for leaf in parsed.leaves):
        raise DefinitionError(f"{where}.leaf: {parsed.leaves[0]!r} is not a continuous parameter")
    if ax.get("count") is not None:
        raise DefinitionError(f"{where}.count: a box axis takes no count (the search and Monte Carlo sizes are in [search])")
    leaves = tuple(schema.internal_path(leaf, params) for leaf in parsed.leaves)
    lo, hi = (float(schema.to_internal(parsed.leaves[0], np.asarray(v, float), params)) for v in parsed.args)
    if parsed.relative:
        base = float(np.asarray(get_leaf(params, leaves[0]), float))
        if base == 0:
            raise DefinitionError(f"{where}.relative: the base value of {leaves[0]} is 0; give absolute bounds")
        lo, hi = sorted((lo * base, hi * base))
    if parsed.sampler == "loguniform" and lo <= 0:
        raise DefinitionError(f"{where}.loguniform: bounds must be > 0")
    # every member of the box must be a valid plant (a box over [-0.9, 1.1] x L held lengths < 0):
    # its corners, as the parameter checks see them (the range is convex in each leaf)
    corners = params
    for leaf in leaves:
        corners = set_leaf(corners, leaf, np.array([lo, hi]))
    try:
        validate_params(corners)
    except ValueError as exc:
        raise DefinitionError(f"{where}: the box leaves the valid range: {exc}") from None
    # the column names the internal leaf: worst.json reports absolute values in internal units
    return BoxAxis(ax.get("name") or leaves[0], leaves, lo, hi, parsed.sampler == "loguniform")


def _function_space(f: dict, params) -> FunctionSpace:
    """``[function]``: a ball of Fourier friction profiles (the friction family must be Fourier's)."""
    check_keys("function", f, FUNCTION_KEYS)
    leaf = f.get("leaf", "friction")
    try:
        node = get_leaf(params, leaf) if leaf == "friction" or leaf.startswith("friction.") else None
    except ValueError as exc:
        raise DefinitionError(f"function.leaf: {exc}") from None
    if node is None or type(node).__name__ != "FourierParams":
        raise DefinitionError(f"function.leaf: {leaf!r} must hold Fourier friction parameters "
                              "(set base.friction = 'fourier')")
    terms = integer("function.terms", f.get("terms", len(node.cos_N)))
    if terms > len(node.cos_N):
        raise DefinitionError(f"function.terms: must be <= {len(node.cos_N)}, got {terms}")
    return FunctionSpace(leaf, positive("function.radius_N", f.get("radius_N", 1.0)),
                         positive("function.bandwidth_rad_s", f.get("bandwidth_rad_s", float(terms))), terms)


def _spec_of(c: str, plan_m, spec_table: dict) -> dict:
    """Controller ``c``'s specification: the margins' (its own, else the shared one), then this
    file's shared [spec], then its own [spec.<c>]."""
    spec = dict(plan_m.specs.get(c, {k: v for k, v in plan_m.definition.get("spec", {}).items()
                                     if not isinstance(v, dict)}))
    own = {k: v for k, v in spec_table.items() if not isinstance(v, dict)}
    check_spec("spec", own)
    spec.update(own)
    if isinstance(spec_table.get(c), dict):
        check_spec(f"spec.{c}", spec_table[c])
        spec.update(spec_table[c])
    return spec


def _resolve(name, source, d, quick) -> WorstCaseStudy:
    check_keys("top level", d, TOP_KEYS)
    if "description" not in d:
        raise DefinitionError("description: missing (a one-line description of the set)")
    ctrls = schema.controller_names(d, default=["afsmc"])
    seed = schema.seed_of(d)
    quick_cfg = schema.quick_table(d, QUICK_DEFAULTS, zero_allowed=("steps", "count"))

    obj = d.get("objective", {})
    check_keys("objective", obj, OBJECTIVE_KEYS)
    metric = obj.get("metric", "itae")
    choice("objective.metric", metric, METRICS)
    search = d.get("search", {})
    check_keys("search", search, SEARCH_KEYS)
    starts = integer("search.starts", search.get("starts", 8), 1, schema.MAX_POINTS, "starts of the search")
    steps = integer("search.steps", search.get("steps", 20), 0, schema.MAX_ITERATIONS, "search steps")
    if starts * (steps + 1) > schema.MAX_ROLLOUTS:
        raise DefinitionError(f"search: starts x (steps + 1) = {starts} x {steps + 1} rollouts; at most "
                              f"{schema.cap(schema.MAX_ROLLOUTS)}")
    lr = positive("search.learning_rate", search.get("learning_rate", 0.05))
    sens = d.get("sensitivity", {})
    check_keys("sensitivity", sens, SENSITIVITY_KEYS)
    count = integer("sensitivity.count", sens.get("count", 16), 0, schema.MAX_POINTS, "Monte Carlo members")
    sens_metrics = sens.get("metrics", ["itae", "overshoot_deg", "final_error_deg", "settling_time_s"])
    for i, m in enumerate(sens_metrics):
        choice(f"sensitivity.metrics[{i}]", m, METRICS)
    if quick:
        starts, steps = min(starts, quick_cfg["starts"]), min(steps, quick_cfg["steps"])
        count = min(count, quick_cfg["count"])

    base = schema.parse_base(d, quick_final_time_s=quick_cfg["final_time_s"] if quick else None,
                             families=[f for f in frictions.MODELS if f != "mixture"])
    exp_name = base.experiment

    spec_table = d.get("spec", {})
    plan_m = margins_resolve()
    problems, uset = [], None
    for c in ctrls:
        settings = base.settings(c)
        cfg, params = base.build(c, settings=settings)
        every = search.get("checkpoint_every", max(1, int(math.sqrt(cfg.n_steps))))
        integer("search.checkpoint_every", every, 0)
        cfg = dataclasses.replace(cfg, smooth_settling=True, checkpoint_every=every)
        for where, m in [("objective.metric", metric)] + [(f"sensitivity.metrics[{i}]", m) for i, m in enumerate(sens_metrics)]:
            if m not in cfg.metric_names:
                raise DefinitionError(f"{where}: {m!r} does not apply to experiment {exp_name!r}; "
                                      f"choose from {', '.join(x for x in METRICS if x in cfg.metric_names)}")
        cfg64, params64 = base.build(c, settings=dataclasses.replace(settings, dtype="float64"))
        box = tuple(_box_axis(f"axis[{i}]", ax, params) for i, ax in enumerate(d.get("axis", [])))
        function = _function_space(d["function"], params) if "function" in d else None
        columns = [ax.column for ax in box]
        if len(set(columns)) != len(columns):
            raise DefinitionError(f"axis: two axes share a column name: {columns}")
        if not box and function is None:
            raise DefinitionError("axis: declare at least one [[axis]] or a [function] space")
        uset = UncertaintySet(box, function)
        uset.nominal(params)  # the set must contain the nominal point
        spec = _spec_of(c, plan_m, spec_table)
        problems.append(WorstCaseProblem(c, cfg, params, cfg64, params64, {k: float(v) for k, v in spec.items()}))
    for key, value in spec_table.items():
        if isinstance(value, dict):
            choice("spec", key, list(controllers.CONTROLLERS))
    return WorstCaseStudy(name, source, d, reading.digest(d, quick), seed, uset, metric, starts, steps, lr, count,
                          list(sens_metrics), problems, quick)


