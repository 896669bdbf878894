"""``python -m tabjax.worst NAME``: worst-case search and sensitivities by gradient.

Monte Carlo samples an uncertainty set; it cannot say what the worst member is and misses
narrow failure regions. The loop is differentiable, so the worst member is searched for by
projected gradient ascent instead, from many starts in one vmapped program:

- the set (sweeps/worst_NAME.toml) is a box over plant and friction leaves, declared with the
  sweep axes' syntax (``uniform`` or ``loguniform`` bounds, ``relative`` to the base value), and
  optionally a bounded function space for the friction profile: the coefficients c of a Fourier
  series (tabjax/frictions/fourier.py) with ||c||_1 <= radius_N (so |F_f - offset| <= radius_N)
  and harmonics up to bandwidth_rad_s;
- the search runs Adam (optax) on the negated metric in normalised coordinates (u in [0, 1] per
  box axis, linear or logarithmic; z = c / radius in the unit L1 ball), projecting every iterate
  back onto the set (clip; optax.projections.projection_l1_ball). A start whose rollout fails
  (diverged, left the model) is frozen: it has found a failure, the worst outcome there is.
  Settling time is climbed through its smooth surrogate (tabjax.sim.metrics); every ranking uses
  the true metric, and failures rank above every valid rollout;
- Monte Carlo draws the same number of rollouts from the same set (the axes' samplers; uniform
  in the L1 ball), and the report states both worst values;
- the worst member is re-simulated by the plain rollout at float64 and checked against the
  specification of sweeps/margins.toml (or the file's own [spec]);
- sensitivities: d metric / d parameter at the nominal point and over a Monte Carlo set, by
  reverse mode (jax.jacrev), as elasticities (p/M dM/dp) and normalised by the parameter's
  half-range in the set (the change of M in units of M over half the set, the ranking key).
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

from tabjax import cli
from tabjax.sim import experiments
from tabjax.report import figures as plots, files
from tabjax.definitions import sweep as sweepdef
from tabjax.sim import batch
from tabjax.sim.loop import get_leaf, rollout, set_leaf
from tabjax.definitions.sweep import DefinitionError, _check_keys, _choice

TOP_KEYS = {"description": str, "controllers": list, "seed": int, "base": dict, "axis": list, "function": dict,
            "objective": dict, "search": dict, "sensitivity": dict, "spec": dict, "quick": dict}
FUNCTION_KEYS = {"leaf": str, "radius_N": (int, float), "bandwidth_rad_s": (int, float), "terms": int}
OBJECTIVE_KEYS = {"metric": str}
SEARCH_KEYS = {"starts": int, "steps": int, "learning_rate": (int, float), "checkpoint_every": int}
SENSITIVITY_KEYS = {"count": int, "metrics": list}
QUICK_KEYS = {"final_time_s": (int, float), "starts": int, "steps": int, "count": int}
SPEC_KEYS = {"settling_time_s": (int, float), "overshoot_deg": (int, float), "final_error_deg": (int, float)}
METRICS = ("itae", "iae", "ise", "overshoot_deg", "final_error_deg", "max_error_after_3s_deg", "settling_time_s",
           "max_abs_u", "tv_u")
SURROGATE = {"settling_time_s": "settling_time_smooth_s"}  # climbed instead of the piecewise-constant metric
DEFAULT_OUT = Path("results") / "worst"
PREFIX = "worst_"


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
        import jax.numpy as jnp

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
        import jax.numpy as jnp
        from optax import projections

        out = {"u": jnp.clip(x["u"], 0.0, 1.0)}
        out["z"] = projections.projection_l1_ball(x["z"], 1.0) if self.function else x["z"]
        return out

    def physical(self, x) -> dict:
        """{"box": values of the box axes, "coefficients": Fourier coefficients [N]} (internal units)."""
        import jax.numpy as jnp

        box = jnp.stack([ax.value(x["u"][i]) for i, ax in enumerate(self.axes)]) if self.axes else jnp.zeros((0,))
        coef = self.function.radius_N * x["z"] if self.function else jnp.zeros((0,))
        return {"box": box, "coefficients": coef}

    def apply(self, params, physical: dict):
        """``params`` with the set's leaves replaced by physical values."""
        import jax.numpy as jnp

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
        import jax.numpy as jnp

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
class Problem:
    """A resolved uncertainty-set definition, for one controller."""

    controller: str
    cfg: Any            # metric-only, smooth settling surrogate, checkpointed (search and Monte Carlo)
    params: Any
    cfg64: Any          # the plain float64 rollout for the specification check
    params64: Any
    spec: dict


@dataclasses.dataclass
class Plan:
    """A resolved worst-case study."""

    name: str
    source: str
    definition: dict
    digest: str
    seed: int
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
    return sweepdef.shipped_prefixed(PREFIX)


def locate(name_or_path: str) -> tuple[str, Path]:
    """(name, file) of a shipped uncertainty set or a TOML path."""
    return sweepdef.locate_prefixed(name_or_path, PREFIX, "uncertainty set")


def _positive_int(where, value, lo=1):
    if not isinstance(value, int) or isinstance(value, bool) or value < lo:
        raise DefinitionError(f"{where}: must be an integer >= {lo}, got {value!r}")
    return value


def _positive(where, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise DefinitionError(f"{where}: must be a finite number > 0, got {value!r}")
    return float(value)


def resolve(name_or_path: str, *, quick: bool = False, overrides=(), seed: Optional[int] = None) -> Plan:
    """Parse and validate an uncertainty-set definition (one-line DefinitionError on bad input)."""
    name, path = locate(name_or_path)
    source, d = sweepdef.read_definition(path, overrides)
    if seed is not None:
        d["seed"] = seed
    return sweepdef.in_source(source, _resolve, name, source, d, quick)


def _box_axis(where, ax, params) -> BoxAxis:
    parsed = sweepdef._parse_axis(where, ax, params, "zip", 1)
    if parsed.sampler not in ("uniform", "loguniform"):
        raise DefinitionError(f"{where}: an uncertainty set is a box: give 'uniform' or 'loguniform' = [low, high], "
                              f"got {parsed.sampler!r}")
    if parsed.categorical is not None or any(leaf.endswith("key") for leaf in parsed.leaves):
        raise DefinitionError(f"{where}.leaf: {parsed.leaves[0]!r} is not a continuous parameter")
    if ax.get("count") is not None:
        raise DefinitionError(f"{where}.count: a box axis takes no count (the search and Monte Carlo sizes are in [search])")
    leaves = tuple(sweepdef._internal_path(leaf) for leaf in parsed.leaves)
    lo, hi = (float(sweepdef._to_internal(parsed.leaves[0], np.asarray(v, float))) for v in parsed.args)
    if parsed.relative:
        base = float(np.asarray(get_leaf(params, leaves[0]), float))
        if base == 0:
            raise DefinitionError(f"{where}.relative: the base value of {leaves[0]} is 0; give absolute bounds")
        lo, hi = sorted((lo * base, hi * base))
    if parsed.sampler == "loguniform" and lo <= 0:
        raise DefinitionError(f"{where}.loguniform: bounds must be > 0")
    # the column names the internal leaf: worst.json reports absolute values in internal units
    return BoxAxis(ax.get("name") or leaves[0], leaves, lo, hi, parsed.sampler == "loguniform")


def _resolve(name, source, d, quick) -> Plan:
    from tabjax.studies import margins

    _check_keys("top level", d, TOP_KEYS)
    if "description" not in d:
        raise DefinitionError("description: missing (a one-line description of the set)")
    ctrls = d.get("controllers", ["afsmc"])
    if not isinstance(ctrls, list) or not ctrls:
        raise DefinitionError("controllers: name at least one controller")
    for c in ctrls:
        _choice("controllers", c, list(experiments.controllers.CONTROLLERS))
    seed = d.get("seed", 0)
    if not isinstance(seed, int) or seed < 0:
        raise DefinitionError(f"seed: must be an integer >= 0, got {seed!r}")
    quick_cfg = {"final_time_s": 1.0, "starts": 2, "steps": 2, "count": 2}
    _check_keys("quick", d.get("quick", {}), QUICK_KEYS)
    quick_cfg.update(d.get("quick", {}))

    obj = d.get("objective", {})
    _check_keys("objective", obj, OBJECTIVE_KEYS)
    metric = obj.get("metric", "itae")
    _choice("objective.metric", metric, METRICS)
    search = d.get("search", {})
    _check_keys("search", search, SEARCH_KEYS)
    starts = _positive_int("search.starts", search.get("starts", 8))
    steps = _positive_int("search.steps", search.get("steps", 20), 0)
    lr = _positive("search.learning_rate", search.get("learning_rate", 0.05))
    sens = d.get("sensitivity", {})
    _check_keys("sensitivity", sens, SENSITIVITY_KEYS)
    count = _positive_int("sensitivity.count", sens.get("count", 16), 0)
    sens_metrics = sens.get("metrics", ["itae", "overshoot_deg", "final_error_deg", "settling_time_s"])
    for i, m in enumerate(sens_metrics):
        _choice(f"sensitivity.metrics[{i}]", m, METRICS)
    if quick:
        starts, steps = min(starts, quick_cfg["starts"]), min(steps, quick_cfg["steps"])
        count = min(count, quick_cfg["count"])

    base = d.get("base", {})
    _check_keys("base", base, sweepdef.BASE_KEYS)
    exp_name = base.get("experiment", "tracking_step")
    _choice("base.experiment", exp_name, list(experiments.EXPERIMENTS))
    exp = experiments.get(exp_name)
    dtype = base.get("dtype", "float64")
    _choice("base.dtype", dtype, ("float32", "float64"))
    friction = base.get("friction", exp.friction)
    from tabjax.model import frictions
    _choice("base.friction", friction, [f for f in frictions.MODELS if f != "mixture"])
    structure = dataclasses.replace(exp, friction=friction, friction_params=sweepdef._friction_params(friction, exp))
    tf = float(base.get("final_time_s", exp.final_time_s))
    if quick:
        tf = min(tf, float(quick_cfg["final_time_s"]))

    spec_table = d.get("spec", {})
    plan_m = margins.resolve()
    problems, uset = [], None
    for c in ctrls:
        settings = sweepdef._base_settings("base", base, c, dtype, base.get("accel_measurement", "ideal"))
        cfg, params = experiments.build(structure, c, settings, final_time_s=tf)
        params = sweepdef._apply_fixed(params, base.get("set", {}))
        every = search.get("checkpoint_every", max(1, int(math.sqrt(cfg.n_steps))))
        _positive_int("search.checkpoint_every", every, 0)
        cfg = dataclasses.replace(cfg, smooth_settling=True, checkpoint_every=every)
        for where, m in [("objective.metric", metric)] + [(f"sensitivity.metrics[{i}]", m) for i, m in enumerate(sens_metrics)]:
            if m not in cfg.metric_names:
                raise DefinitionError(f"{where}: {m!r} does not apply to experiment {exp_name!r}; "
                                      f"choose from {', '.join(x for x in METRICS if x in cfg.metric_names)}")
        cfg64, params64 = experiments.build(structure, c, dataclasses.replace(settings, dtype="float64"), final_time_s=tf)
        params64 = sweepdef._apply_fixed(params64, base.get("set", {}))
        axes = tuple(_box_axis(f"axis[{i}]", ax, params) for i, ax in enumerate(d.get("axis", [])))
        function = None
        if "function" in d:
            f = d["function"]
            _check_keys("function", f, FUNCTION_KEYS)
            leaf = f.get("leaf", "friction")
            node = get_leaf(params, leaf) if leaf == "friction" or leaf.startswith("friction.") else None
            if node is None or type(node).__name__ != "FourierParams":
                raise DefinitionError(f"function.leaf: {leaf!r} must hold Fourier friction parameters "
                                      "(set base.friction = 'fourier')")
            terms = _positive_int("function.terms", f.get("terms", len(node.cos_N)))
            if terms > len(node.cos_N):
                raise DefinitionError(f"function.terms: must be <= {len(node.cos_N)}, got {terms}")
            function = FunctionSpace(leaf, _positive("function.radius_N", f.get("radius_N", 1.0)),
                                     _positive("function.bandwidth_rad_s", f.get("bandwidth_rad_s", float(terms))), terms)
        columns = [ax.column for ax in axes]
        if len(set(columns)) != len(columns):
            raise DefinitionError(f"axis: two axes share a column name: {columns}")
        if not axes and function is None:
            raise DefinitionError("axis: declare at least one [[axis]] or a [function] space")
        uset = UncertaintySet(axes, function)
        uset.nominal(params)  # the set must contain the nominal point
        spec = dict(plan_m.specs.get(c, {k: v for k, v in plan_m.definition.get("spec", {}).items()
                                         if not isinstance(v, dict)}))
        own = {k: v for k, v in spec_table.items() if not isinstance(v, dict)}
        _check_keys("spec", own, SPEC_KEYS)
        spec.update(own)
        if isinstance(spec_table.get(c), dict):
            _check_keys(f"spec.{c}", spec_table[c], SPEC_KEYS)
            spec.update(spec_table[c])
        problems.append(Problem(c, cfg, params, cfg64, params64, {k: float(v) for k, v in spec.items()}))
    for key, value in spec_table.items():
        if isinstance(value, dict):
            _choice("spec", key, list(experiments.controllers.CONTROLLERS))
    canonical = json.dumps({"definition": d, "quick": quick}, sort_keys=True, default=str)
    digest = hashlib.sha256(canonical.encode()).hexdigest()[:16]
    return Plan(name, source, d, digest, seed, uset, metric, starts, steps, lr, count, list(sens_metrics), problems, quick)


# ----------------------------------------------------------------------------- search

def projected_ascent(value_and_grad, project, x0, steps: int, learning_rate: float, progress=None):
    """Projected gradient ascent from a batch of starts, on a cosine-decayed step size.

    ``value_and_grad(x) -> ((value, (alive, aux)), grad)`` over a batch (leading axis of every
    leaf of x = {"u": box coordinates, "z": function coefficients}); ``project(x)`` maps one
    member back onto the set. The box coordinates move by Adam (per-coordinate scaling: the
    metric's sensitivities differ by orders of magnitude between axes); the coefficients by the
    per-member normalised gradient, whose projected iteration ends on the ball's vertices for
    a linear objective (Adam's sign-like steps would stop inside the L1 ball). Members whose
    ``alive`` is false stop moving. Returns (iterates, values, alive, aux) stacked over the
    steps + 1 evaluations."""
    import jax
    import jax.numpy as jnp
    import optax

    schedule = optax.cosine_decay_schedule(learning_rate, max(steps, 1), alpha=0.1)
    opt = optax.multi_transform({"adam": optax.adam(schedule), "sgd": optax.sgd(schedule)}, {"u": "adam", "z": "sgd"})
    state = opt.init(x0)

    @jax.jit
    def update(x, state, grad, alive):
        gz = grad["z"] / (jnp.linalg.norm(grad["z"], axis=-1, keepdims=True) + 1e-30)
        ascent = {"u": -grad["u"], "z": -gz}
        updates, state = opt.update(ascent, state, x)
        moved = jax.vmap(project)(optax.apply_updates(x, updates))
        keep = lambda new, old: jnp.where(alive.reshape(alive.shape + (1,) * (new.ndim - 1)), new, old)
        return jax.tree_util.tree_map(keep, moved, x), state

    x, iterates, values, alive_all, auxes = x0, [], [], [], []
    for step in range(steps + 1):
        (value, (alive, aux)), grad = value_and_grad(x)
        grad = jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
        iterates.append(jax.tree_util.tree_map(np.asarray, x))
        values.append(np.asarray(value))
        alive_all.append(np.asarray(alive))
        auxes.append(jax.tree_util.tree_map(np.asarray, aux))
        if progress:
            progress(step, values[-1], alive_all[-1])
        if step < steps:
            x, state = update(x, state, grad, alive)
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: np.stack(a), *xs)
    return stack(iterates), np.stack(values), np.stack(alive_all), stack(auxes)


def _member_fn(plan: Plan, problem: Problem):
    """x (one member) -> (metrics, status) of its rollout."""
    uset = plan.uset

    def one(x):
        params = uset.apply(problem.params, uset.physical(x))
        r = rollout(problem.cfg, params)
        return r.metrics, r.status

    return one


def _members(fn):
    """``fn`` of one member, over a batch of members (tabjax.sim.batch: vmapped, blocked)."""
    run = batch.batch(lambda _, member: fn(member))
    return lambda members: run((), members)


def _rank(metric_values, status) -> np.ndarray:
    """Indices from worst to best: failures first, then by decreasing metric."""
    failed = np.asarray(status) != 0
    v = np.where(np.isfinite(metric_values), metric_values, np.inf)
    return np.lexsort((-v, ~failed))


def search_worst(plan: Plan, problem: Problem, progress: bool = True) -> dict:
    """Projected gradient ascent from ``starts`` members (the nominal point and random draws)."""
    import jax
    import jax.numpy as jnp

    one = _member_fn(plan, problem)
    objective = SURROGATE.get(plan.metric, plan.metric)

    def value(x):
        m, status = one(x)
        return m[objective], (status == 0, (m, status))

    batched = jax.jit(_members(jax.value_and_grad(value, has_aux=True)))
    rng = np.random.default_rng([plan.seed, 1])
    nominal = plan.uset.nominal(problem.params)
    draws = plan.uset.sample(rng, plan.starts - 1)
    x0 = {k: jnp.asarray(np.concatenate([nominal[k][None], draws[k]]), problem.cfg.dtype) for k in ("u", "z")}
    t0 = time.perf_counter()

    def show(step, values, alive):
        if progress:
            print(f"[{step + 1}/{plan.steps + 1}] {plan.name}/{problem.controller} search: max {objective} "
                  f"{np.nanmax(values):.5g}, {int((~alive).sum())} failed  ({time.perf_counter() - t0:.1f} s)",
                  file=sys.stderr, flush=True)

    iterates, values, alive, (metrics, status) = projected_ascent(batched, plan.uset.project, x0, plan.steps,
                                                                  plan.learning_rate, show)
    true = np.asarray(metrics[plan.metric], float)          # (steps + 1, starts)
    flat_rank = _rank(true.ravel(), status.ravel())
    step_idx, start_idx = np.unravel_index(flat_rank, true.shape)
    best_per_start = []  # the worst iterate of each start, worst first
    seen = set()
    for s, k in zip(step_idx, start_idx):
        if k in seen:
            continue
        seen.add(k)
        best_per_start.append((int(s), int(k)))
    return {"iterates": iterates, "metrics": metrics, "status": status, "objective": values,
            "members": best_per_start, "rollouts": int(true.size), "wall_s": time.perf_counter() - t0,
            "running_worst": _running_worst(true.max(axis=1) if true.size else true, (status != 0).any(axis=1))}


def _running_worst(values_per_round, failed_per_round):
    out, best = [], -math.inf
    for v, f in zip(values_per_round, failed_per_round):
        best = math.inf if f else max(best, float(v))
        out.append(best)
    return out


def monte_carlo_worst(plan: Plan, problem: Problem, budget: int, chunk: int = 256) -> dict:
    """The worst of ``budget`` Monte Carlo draws from the same set."""
    import jax
    import jax.numpy as jnp

    run = jax.jit(_members(_member_fn(plan, problem)))
    x = plan.uset.sample(np.random.default_rng([plan.seed, 2]), budget)
    t0 = time.perf_counter()
    metrics, status = [], []
    for i in range(0, budget, chunk):
        part = {k: jnp.asarray(v[i:i + chunk], problem.cfg.dtype) for k, v in x.items()}
        n = len(part["u"])
        if n < chunk and budget > chunk:  # one compiled size: pad the last chunk
            part = {k: jnp.concatenate([v, jnp.repeat(v[-1:], chunk - n, axis=0)]) for k, v in part.items()}
        m, s = run(part)
        metrics.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[:n], m))
        status.append(np.asarray(s)[:n])
    metrics = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *metrics)
    status = np.concatenate(status)
    order = _rank(np.asarray(metrics[plan.metric], float), status)
    true = np.asarray(metrics[plan.metric], float)
    return {"x": x, "metrics": metrics, "status": status, "order": order, "rollouts": budget,
            "wall_s": time.perf_counter() - t0,
            "running_worst": _running_worst(np.where(status != 0, np.inf, true), status != 0)}


def resimulate(plan: Plan, problem: Problem, x) -> dict:
    """The member re-simulated by the plain rollout at float64 and checked against the spec."""
    from tabjax.sim.loop import STATUS_CODES

    x = {k: np.asarray(v, float) for k, v in x.items()}
    params = plan.uset.apply(problem.params64, plan.uset.physical(x))
    r = rollout(problem.cfg64, params)
    metrics = {k: float(v) for k, v in r.metrics.items()}
    status = int(r.status)
    broken = [] if status == 0 else [f"invalid rollout ({[k for k, v in STATUS_CODES.items() if v == status][0]})"]
    for name, bound in problem.spec.items():
        if name in metrics and not metrics[name] <= bound:
            broken.append(f"{name} = {metrics[name]:.4g} > {bound:g}")
    return {"metrics": metrics, "status": status, "breaks_spec": bool(broken), "broken": broken}


# ----------------------------------------------------------------------------- sensitivities

def sensitivities(plan: Plan, problem: Problem) -> dict:
    """d metric / d parameter (reverse mode) at the nominal point and over ``count`` Monte Carlo
    members; elasticities and half-range-normalised sensitivities."""
    import jax
    import jax.numpy as jnp

    uset, names = plan.uset, plan.sensitivity_metrics
    keys = [SURROGATE.get(m, m) for m in names]

    def metrics_of(vector):
        r = rollout(problem.cfg, uset.apply(problem.params, uset.unflat(vector)))
        return jnp.stack([r.metrics[k] for k in keys]), r.status

    def jac(vector):
        return jax.jacrev(lambda v: metrics_of(v)[0])(vector), *metrics_of(vector)

    run = jax.jit(_members(jac))
    nominal = uset.nominal(problem.params)
    draws = uset.sample(np.random.default_rng([plan.seed, 3]), plan.sensitivity_count)
    members = {k: np.concatenate([nominal[k][None], draws[k]]) for k in ("u", "z")}
    vectors = np.stack([np.asarray(uset.flat(uset.physical({"u": members["u"][i], "z": members["z"][i]})))
                        for i in range(len(members["u"]))])
    t0 = time.perf_counter()
    J, M, status = (np.asarray(a, float) for a in run(jnp.asarray(vectors, problem.cfg.dtype)))
    half = uset.half_ranges()
    with np.errstate(divide="ignore", invalid="ignore"):
        # a metric that is 0 (no overshoot) has no relative change: 0 where it does not move either
        ratio = lambda num: np.where((M[:, :, None] == 0) & (num == 0), 0.0, num / M[:, :, None])
        normalised = ratio(J * half[None, None, :])
        elastic = ratio(J * vectors[:, None, :])
    ok = (status == 0)[:, None, None] & np.isfinite(normalised)
    return {"metrics": names, "parameters": uset.names, "vectors": vectors, "jacobian": J, "values": M,
            "status": status, "normalised": np.where(ok, normalised, np.nan), "elasticity": np.where(ok, elastic, np.nan),
            "wall_s": time.perf_counter() - t0}


def sensitivity_rows(controller: str, s: dict) -> list:
    """Rows of sensitivities.csv (ranked per metric by the median |normalised| over the MC set)."""
    rows = []
    mc = slice(1, None) if s["normalised"].shape[0] > 1 else slice(0, 1)
    for i, metric in enumerate(s["metrics"]):
        block = np.abs(s["normalised"][mc, i, :])
        counted = np.isfinite(block).sum(axis=0)
        med = np.array([np.median(col[np.isfinite(col)]) if n else math.nan for col, n in zip(block.T, counted)])
        order = np.argsort(-np.nan_to_num(med, nan=-1.0))
        for rank, j in enumerate(order, start=1):
            dist = s["normalised"][mc, i, j]
            finite = dist[np.isfinite(dist)]
            rows.append({
                "controller": controller, "metric": metric, "parameter": s["parameters"][j], "rank": rank,
                "nominal_value": s["vectors"][0, j], "metric_at_nominal": s["values"][0, i],
                "gradient_at_nominal": s["jacobian"][0, i, j], "elasticity_at_nominal": s["elasticity"][0, i, j],
                "normalised_at_nominal": s["normalised"][0, i, j],
                "normalised_median_abs": med[j],
                "normalised_p10": float(np.percentile(finite, 10)) if finite.size else math.nan,
                "normalised_p90": float(np.percentile(finite, 90)) if finite.size else math.nan,
                "members": int(finite.size),
            })
    return rows


# ----------------------------------------------------------------------------- outputs

def _member(plan: Plan, x, metrics: dict, status: int) -> dict:
    return {"coordinates": plan.uset.coordinates(x), "u": np.asarray(x["u"], float).tolist(),
            "z": np.asarray(x["z"], float).tolist(), "status": int(status),
            "metrics": {k: float(v) for k, v in metrics.items()}}


def _response(plan: Plan, problem: Problem, x, points: int = 1500) -> dict:
    cfg = dataclasses.replace(problem.cfg64, record_every=max(1, problem.cfg64.n_steps // points))
    params = plan.uset.apply(problem.params64, plan.uset.physical({k: np.asarray(v, float) for k, v in x.items()}))
    tr = rollout(cfg, params).trajectory
    rad = 180.0 / math.pi
    return {"t": np.asarray(tr.t), "alpha_deg": np.asarray(tr.alpha) * rad, "alpha_ref_deg": np.asarray(tr.alpha_ref) * rad,
            "error_deg": (np.asarray(tr.alpha_ref) - np.asarray(tr.alpha)) * rad}


def study(plan: Plan, problem: Problem, progress: bool = True) -> dict:
    """Search, the Monte Carlo comparison at the same budget, the spec checks and sensitivities."""
    s = search_worst(plan, problem, progress)
    pick = lambda tree, i, k: {key: np.asarray(v)[i, k] for key, v in tree.items()}
    members = [_member(plan, pick(s["iterates"], i, k), pick(s["metrics"], i, k), s["status"][i, k])
               for i, k in s["members"]]
    for (i, k), m in zip(s["members"], members):
        m["start"], m["step"] = k, i
    mc = monte_carlo_worst(plan, problem, s["rollouts"])
    j = int(mc["order"][0])
    mc_worst = _member(plan, {k: v[j] for k, v in mc["x"].items()}, {k: v[j] for k, v in mc["metrics"].items()},
                       mc["status"][j])
    i0, k0 = s["members"][0]
    worst_x = pick(s["iterates"], i0, k0)
    members[0]["float64"] = resimulate(plan, problem, worst_x)
    mc_worst["float64"] = resimulate(plan, problem, {k: v[j] for k, v in mc["x"].items()})
    nominal_x = plan.uset.nominal(problem.params)
    nominal = resimulate(plan, problem, nominal_x)
    if progress:
        print(f"{plan.name}/{problem.controller}: worst {plan.metric} by search {members[0]['metrics'][plan.metric]:.5g}"
              f" (status {members[0]['status']}), by Monte Carlo {mc_worst['metrics'][plan.metric]:.5g}; "
              f"sensitivities over {plan.sensitivity_count} members...", file=sys.stderr, flush=True)
    sens = sensitivities(plan, problem) if plan.sensitivity_metrics else None
    return {"controller": problem.controller, "spec": problem.spec, "nominal": {"coordinates": plan.uset.coordinates(nominal_x),
                                                                                **nominal},
            "search": {"worst": members[0], "per_start": members, "rollouts": s["rollouts"], "wall_s": s["wall_s"],
                       "running_worst": s["running_worst"], "starts": plan.starts, "steps": plan.steps},
            "monte_carlo": {"worst": mc_worst, "rollouts": mc["rollouts"], "wall_s": mc["wall_s"],
                            "failed": int((mc["status"] != 0).sum()), "running_worst": mc["running_worst"]},
            "sensitivity": sens, "_responses": {"nominal": _response(plan, problem, nominal_x),
                                                "worst": _response(plan, problem, worst_x)}}


def report_markdown(plan: Plan, results: list, wall_s: float) -> str:
    """report.md: the set, the worst members by search and by Monte Carlo, the sensitivity ranking."""
    u = plan.uset
    lines = [f"# Worst-case search: {plan.name}", "", plan.definition.get("description", ""), "",
             f"Objective: maximise `{plan.metric}`" + (" (climbed through its smooth surrogate "
                                                        f"`{SURROGATE[plan.metric]}`)" if plan.metric in SURROGATE else "")
             + f". Search: projected gradient ascent (Adam on the box, the normalised gradient on the coefficients, cosine-decayed steps), {plan.starts} starts (the nominal point and random members) x "
             f"{plan.steps + 1} evaluations, learning rate {plan.learning_rate:g} in normalised coordinates; "
             "Monte Carlo: the same number of rollouts drawn from the set. Seed "
             f"{plan.seed}; experiment horizon {float(plan.problems[0].params.timing.final_time_s):g} s, "
             f"dtype {plan.problems[0].cfg.dtype}.", "", "## The set", "", "| parameter | low | high | scale |", "|---|---|---|---|"]
    for ax in u.axes:
        lines.append(f"| `{ax.column}` ({', '.join(ax.leaves)}) | {ax.lo:.4g} | {ax.hi:.4g} | {'log' if ax.log else 'linear'} |")
    if u.function:
        f = u.function
        lines.append(f"| `{f.leaf}` Fourier coefficients | ‖c‖₁ ≤ {f.radius_N:g} N | {f.terms} harmonics of "
                     f"{f.fundamental_rad_s:.4g} rad/s (bandwidth {f.bandwidth_rad_s:g} rad/s) | L1 ball |")
    lines += ["", "## Worst members (re-simulated at float64 by the plain rollout)", "",
              f"| controller | nominal {plan.metric} | worst by search | worst by Monte Carlo | search breaks spec | "
              "MC breaks spec | search / MC rollouts | search / MC wall [s] |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        sw, mw = r["search"]["worst"], r["monte_carlo"]["worst"]
        fmt = lambda m: (f"{m['float64']['metrics'][plan.metric]:.4g}" + ("" if m["float64"]["status"] == 0 else " (failed)"))
        lines.append(f"| {r['controller']} | {r['nominal']['metrics'][plan.metric]:.4g} | {fmt(sw)} | {fmt(mw)} | "
                     f"{'yes: ' + '; '.join(sw['float64']['broken']) if sw['float64']['breaks_spec'] else 'no'} | "
                     f"{'yes: ' + '; '.join(mw['float64']['broken']) if mw['float64']['breaks_spec'] else 'no'} | "
                     f"{r['search']['rollouts']} / {r['monte_carlo']['rollouts']} | "
                     f"{r['search']['wall_s']:.0f} / {r['monte_carlo']['wall_s']:.0f} |")
    lines += ["", "A search rollout costs a forward and a reverse pass (the wall times above include compilation), "
              "so at equal wall time Monte Carlo could draw several times more members; the budget compared "
              "here is rollouts. Specifications: " + "; ".join(f"{r['controller']}: " + ", ".join(f"{k} <= {v:g}" for k, v in r['spec'].items())
                                                        for r in results) + ", and every rollout valid.", ""]
    for r in results:
        sw = r["search"]["worst"]
        lines += [f"### {r['controller']}: the worst member found", "", "| parameter | nominal | worst |", "|---|---|---|"]
        for name, value in sw["coordinates"].items():
            lines.append(f"| `{name}` | {r['nominal']['coordinates'][name]:.4g} | {value:.4g} |")
        lines.append("")
    if any(r["sensitivity"] for r in results):
        lines += ["## Sensitivities", "",
                  "Normalised sensitivity S = (dM/dp) x (half the range of p in the set) / M: the relative change of "
                  "the metric M over half the set along p, to first order. Ranked by the median |S| over the "
                  f"Monte Carlo set ({plan.sensitivity_count} members); elasticity (p/M) dM/dp at the nominal point. "
                  "Gradients by reverse mode through the loop (settling time through its surrogate). "
                  "Top five per controller and metric; all in sensitivities.csv.", ""]
        for r in results:
            rows = sensitivity_rows(r["controller"], r["sensitivity"])
            for metric in plan.sensitivity_metrics:
                top = [row for row in rows if row["metric"] == metric][:5]
                cells = ", ".join(f"`{row['parameter']}` {row['normalised_median_abs']:.3g}" for row in top)
                lines.append(f"- **{r['controller']}**, {metric}: {cells}")
        lines.append("")
    lines += [f"Wall time {wall_s:.0f} s."]
    return "\n".join(lines) + "\n"


def run(plan: Plan, out_dir: Path, progress: bool = True) -> dict:
    """Every controller's study; writes worst.json, sensitivities.csv, report.md and figures."""
    start = time.perf_counter()
    files.check_writable(out_dir)
    results = [study(plan, problem, progress) for problem in plan.problems]
    wall = time.perf_counter() - start
    rows = [row for r in results if r["sensitivity"] for row in sensitivity_rows(r["controller"], r["sensitivity"])]
    manifest = {"name": plan.name, "source": plan.source, "digest": plan.digest, "seed": plan.seed, "quick": plan.quick,
                "metric": plan.metric, "starts": plan.starts, "steps": plan.steps, "learning_rate": plan.learning_rate,
                "set": {"axes": [dataclasses.asdict(ax) for ax in plan.uset.axes],
                        "function": dataclasses.asdict(plan.uset.function) if plan.uset.function else None},
                "wall_s": wall}
    payload = {**manifest, "controllers": [
        {k: v for k, v in r.items() if k not in ("sensitivity", "_responses")} for r in results]}
    with files.staged_output(out_dir) as stage:
        files.write_json(stage / "worst.json", payload)
        if rows:
            columns = list(rows[0])
            fmt = lambda v: format(v, ".10g") if isinstance(v, (float, np.floating)) else str(v)
            files.write_text(stage / "sensitivities.csv", ",".join(columns) + "\n"
                           + "\n".join(",".join(fmt(row[c]) for c in columns) for row in rows) + "\n")
        files.write_text(stage / "report.md", report_markdown(plan, results, wall))
        plots.worst_responses(stage / "worst_response.png", plan.name, plan.metric,
                              {r["controller"]: r["_responses"] for r in results})
        plots.search_vs_monte_carlo(stage / "search_vs_monte_carlo.png", plan.metric,
                                    {r["controller"]: (r["search"]["running_worst"], r["search"]["starts"],
                                                       r["monte_carlo"]["running_worst"]) for r in results})
        if rows:
            plots.sensitivity_ranking(stage / "sensitivity_ranking.png", plan.sensitivity_metrics[0], rows)
    return {"results": results, "wall_s": wall}


def main(argv=None):
    """Entry point of ``python -m tabjax.worst``."""
    parser = argparse.ArgumentParser(prog=cli.prog("worst"), description=__doc__.splitlines()[0])
    cli.add_definition(parser, "uncertainty set", "results/worst/<NAME>", "seed of the starts and Monte Carlo draws")
    args = parser.parse_args(argv)
    if args.list:
        print(sweepdef.listing(shipped()))
        return
    cli.check_definition_args(args, "uncertainty set")
    quick = args.quick or cli.quick_from_env()
    plan = resolve(args.name, quick=quick, overrides=sweepdef.parse_set(args.set), seed=args.seed)
    out_dir = Path(args.out or DEFAULT_OUT / plan.name)
    files.check_writable(out_dir)
    result = run(plan, out_dir)
    for r in result["results"]:
        sw, mw = r["search"]["worst"], r["monte_carlo"]["worst"]
        print(f"{r['controller']}: worst {plan.metric} by search {sw['float64']['metrics'][plan.metric]:.4g}"
              f"{' (breaks the spec)' if sw['float64']['breaks_spec'] else ''}, by Monte Carlo "
              f"{mw['float64']['metrics'][plan.metric]:.4g} (same {r['search']['rollouts']} rollouts)")
    print(f"wrote {out_dir}/worst.json, sensitivities.csv, report.md and figures in {result['wall_s']:.0f} s")


if __name__ == "__main__":
    sys.exit(cli.main_wrapper(main))
