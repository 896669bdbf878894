"""``python -m tabjax.tune NAME``: gain refinement by gradient through the differentiable loop.

The paper tunes its gains "by trial and error" and names that as its open problem (Remark 2).
Here a robust loss over a training set of plants and friction profiles (drawn like a sweep's
axes) is minimised with optax (Adam, gradient clipping, cosine schedule) through the simulator,
and the result is compared on a held-out Monte Carlo set (different seed, larger) with the
initial gains and with a random search given the same rollout budget.

Objective (every term per training rollout i, then over the set):
    L_i = metric_i                                  e.g. ITAE [deg s^2] or ISE [deg^2 s]
          + w_overshoot * overshoot_deg_i
          + w_effort * effort_i                     int mu^2 dt [N^2 s]
          + w_chattering * tv_u_i                   total variation of mu [N]
          + w_invalid * (max|alpha_dot|_i / max_rate)^4
    loss = mean_i L_i + lambda * CVaR_beta(L)       CVaR: mean of the worst (1 - beta) fraction
The last term is a smooth barrier: negligible far from the rate limit that flags a rollout as
diverged (1e-4 at 10 % of it), 1 at the limit, so the optimiser is pushed away before members
fail. A member that fails anyway contributes the constant 2 max_ok(L) + w_invalid (no gradient:
its metrics stopped at the failure and would otherwise reward failing).

Parameters are tuned in log space (positive gains) or as they are (fuzzy centres); a tuned leaf
is any gains leaf, so the comparators' gains are tuned by the same machinery.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import hashlib
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tabjax import cli
from tabjax.sim import experiments
from tabjax.report import figures as plots, stats, files
from tabjax.definitions import sweep as sweepdef
from tabjax.sim import batch
from tabjax.sim.loop import get_leaf, rollout, set_leaf
from tabjax.definitions.sweep import DefinitionError, _check_keys, _choice

TOP_KEYS = {"description": str, "controller": str, "seed": int, "base": dict, "train": dict, "heldout": dict,
            "objective": dict, "params": dict, "optimizer": dict, "random_search": dict, "quick": dict}
SET_KEYS = {"count": int, "seed": int, "axis": list}
OBJECTIVE_KEYS = {"metric": str, "cvar_weight": (int, float), "cvar_level": (int, float),
                  "overshoot_weight": (int, float), "effort_weight": (int, float),
                  "chattering_weight": (int, float), "invalid_weight": (int, float)}
PARAMS_KEYS = {"tune": list, "fuzzy": bool}
OPTIMIZER_KEYS = {"steps": int, "learning_rate": (int, float), "clip_norm": (int, float), "schedule": str,
                  "checkpoint_every": int, "gradient": str}
GRADIENT_MODES = ("auto", "forward", "reverse")
# auto: forward mode up to this many tuned scalars, reverse mode above. Forward mode pushes one
# tangent per scalar through the scan alongside the primal (vmapped, so the primal runs once);
# reverse mode stores the carry (checkpointed) and walks the scan back. Measured on
# sweeps/tune_afsmc.toml (16 rollouts x 40000 steps, 2 cores), value and gradient over the
# forward time: 5 scalars 3.8x forward mode vs 6.8x reverse; 17 scalars (with the fuzzy sets)
# 7.9x vs 9.8x (before the small-loop XLA flag of tabjax/__init__.py; with it, 5 scalars
# measure 2.4-2.5x vs 7.4-8.2x). Forward mode's cost grows with the count, reverse mode's does not.
FORWARD_MODE_MAX_SCALARS = 20
RANDOM_KEYS = {"log_range": list}
QUICK_KEYS = {"final_time_s": (int, float), "train_count": int, "heldout_count": int, "steps": int}
METRICS = ("itae", "ise", "iae")
FUZZY_LEAVES = ("gains.fuzzy.alpha_centres_deg", "gains.fuzzy.alpha_sigma_deg",
                "gains.fuzzy.rate_centres_deg_s", "gains.fuzzy.rate_sigma_deg_s")
STATE_FILE = ".tune_state.npz"
DEFAULT_OUT = Path("results") / "tune"


@dataclasses.dataclass
class Problem:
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


def locate(name_or_path: str) -> tuple[str, Path]:
    """(name, file) of a shipped tuning definition (sweeps/tune_*.toml) or a TOML path."""
    return sweepdef.locate_prefixed(name_or_path, "tune_", "tuning problem")


def shipped() -> dict[str, Path]:
    """Shipped tuning problems -> files."""
    return sweepdef.shipped_prefixed("tune_")


def _draw(where, table, params, cfg, default_seed, quick_count):
    _check_keys(where, table, SET_KEYS)
    count = table.get("count")
    if not isinstance(count, int) or count < 1:
        raise DefinitionError(f"{where}.count: must be an integer >= 1, got {count!r}")
    if quick_count is not None:
        count = min(count, quick_count)
    seed = table.get("seed", default_seed)
    axes = [sweepdef._parse_axis(f"{where}.axis[{i}]", ax, params, "zip", count)
            for i, ax in enumerate(table.get("axis", []))]
    if any(not ax.random for ax in axes):
        raise DefinitionError(f"{where}.axis: training and held-out sets take random samplers "
                              f"({', '.join(sweepdef.RANDOM_SAMPLERS)})")
    coords = sweepdef._combine(where, axes, "zip", np.random.default_rng(seed))
    return sweepdef._assignments(axes, coords, params, cfg), coords, count


def resolve(name_or_path: str, *, quick: bool = False, overrides=(), steps=None, lr=None, seed=None) -> Problem:
    """Parse and validate a tuning definition (one-line DefinitionError on bad input)."""
    name, path = locate(name_or_path)
    source, d = sweepdef.read_definition(path, overrides)
    if steps is not None:
        d.setdefault("optimizer", {})["steps"] = steps
    if lr is not None:
        d.setdefault("optimizer", {})["learning_rate"] = lr
    if seed is not None:
        d["seed"] = seed
    return sweepdef.in_source(source, _resolve, name, source, d, quick)


def _number(where, value, lo=None, hi=None, lo_open=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DefinitionError(f"{where}: must be a finite number, got {value!r}")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise DefinitionError(f"{where}: must be {'>' if lo_open else '>='} {lo:g}, got {value:g}")
    if hi is not None and value > hi:
        raise DefinitionError(f"{where}: must be <= {hi:g}, got {value:g}")
    return float(value)


def _resolve(name, source, d, quick) -> Problem:
    _check_keys("top level", d, TOP_KEYS)
    if "description" not in d:
        raise DefinitionError("description: missing (a one-line description)")
    controller = d.get("controller", "afsmc")
    _choice("controller", controller, list(experiments.controllers.CONTROLLERS))
    seed = d.get("seed", 0)
    if seed < 0:
        raise DefinitionError(f"seed: must be an integer >= 0, got {seed}")
    quick_cfg = {"final_time_s": 1.0, "train_count": 4, "heldout_count": 16, "steps": 3}
    _check_keys("quick", d.get("quick", {}), QUICK_KEYS)
    quick_cfg.update(d.get("quick", {}))
    base = d.get("base", {})
    _check_keys("base", base, sweepdef.BASE_KEYS)
    exp_name = base.get("experiment", "tracking_step")
    _choice("base.experiment", exp_name, list(experiments.EXPERIMENTS))
    exp = experiments.get(exp_name)
    dtype = base.get("dtype", "float64")
    _choice("base.dtype", dtype, ("float32", "float64"))
    accel = base.get("accel_measurement", "ideal")
    tf = float(base.get("final_time_s", exp.final_time_s))
    if quick:
        tf = min(tf, float(quick_cfg["final_time_s"]))
    settings = sweepdef._base_settings("base", base, controller, dtype, accel)
    noisy = bool(base.get("sensor_noise", False)) and settings.loop == "sampled"
    cfg, params = experiments.build(exp, controller, settings, final_time_s=tf, sensor_noise=noisy)
    params = sweepdef._apply_fixed(params, base.get("set", {}))

    opt = d.get("optimizer", {})
    _check_keys("optimizer", opt, OPTIMIZER_KEYS)
    steps = opt.get("steps", 60)
    if not isinstance(steps, int) or steps < 1:
        raise DefinitionError(f"optimizer.steps: must be an integer >= 1, got {steps!r}")
    if quick:
        steps = min(steps, quick_cfg["steps"])
    schedule = opt.get("schedule", "cosine")
    _choice("optimizer.schedule", schedule, ("cosine", "constant"))
    every = opt.get("checkpoint_every", max(1, int(math.sqrt(cfg.n_steps))))
    if not isinstance(every, int) or every < 0:
        raise DefinitionError(f"optimizer.checkpoint_every: must be an integer >= 0, got {every!r}")
    gradient = opt.get("gradient", "auto")
    _choice("optimizer.gradient", gradient, GRADIENT_MODES)
    optimizer = {"steps": steps, "schedule": schedule,
                 "learning_rate": _number("optimizer.learning_rate", opt.get("learning_rate", 0.05), 0, lo_open=True),
                 "clip_norm": _number("optimizer.clip_norm", opt.get("clip_norm", 1.0), 0, lo_open=True),
                 "checkpoint_every": every}

    obj = d.get("objective", {})
    _check_keys("objective", obj, OBJECTIVE_KEYS)
    metric = obj.get("metric", "itae")
    _choice("objective.metric", metric, METRICS)
    objective = {
        "metric": metric,
        "cvar_weight": _number("objective.cvar_weight", obj.get("cvar_weight", 1.0), 0),
        "cvar_level": _number("objective.cvar_level", obj.get("cvar_level", 0.9), 0, 1),
        "overshoot_weight": _number("objective.overshoot_weight", obj.get("overshoot_weight", 1.0), 0),
        "effort_weight": _number("objective.effort_weight", obj.get("effort_weight", 0.0), 0),
        "chattering_weight": _number("objective.chattering_weight", obj.get("chattering_weight", 0.0), 0),
        "invalid_weight": _number("objective.invalid_weight", obj.get("invalid_weight", 10.0), 0),
    }
    if objective["overshoot_weight"] and "overshoot_deg" not in cfg.metric_names:
        raise DefinitionError("objective.overshoot_weight: the experiment's reference has no overshoot (not a step); set 0")

    par = d.get("params", {})
    _check_keys("params", par, PARAMS_KEYS)
    leaves = list(par.get("tune", []))
    if par.get("fuzzy", False):
        leaves += [leaf for leaf in FUZZY_LEAVES if leaf not in leaves]
    if not leaves:
        raise DefinitionError("params.tune: name at least one gains leaf to tune, e.g. ['gains.a']")
    transforms = {}
    for leaf in leaves:
        if not isinstance(leaf, str) or not leaf.startswith("gains."):
            raise DefinitionError(f"params.tune: {leaf!r} is not a gains leaf (tuned leaves start with 'gains.')")
        try:
            value = np.asarray(get_leaf(params, leaf), float)
        except ValueError as exc:
            raise DefinitionError(f"params.tune: {exc}") from None
        transforms[leaf] = "identity" if "centres" in leaf else "log"
        if transforms[leaf] == "log" and np.any(value <= 0):
            raise DefinitionError(f"params.tune: {leaf} = {value} must be > 0 to be tuned in log space")
    scalars = sum(int(np.size(get_leaf(params, leaf))) for leaf in leaves)
    if gradient == "auto":
        gradient = "forward" if scalars <= FORWARD_MODE_MAX_SCALARS else "reverse"
    if gradient == "forward":  # no stored trajectory to rematerialise
        every = optimizer["checkpoint_every"] = 0
    optimizer.update(gradient=gradient, tuned_scalars=scalars)
    cfg = dataclasses.replace(cfg, checkpoint_every=every)

    qc = quick_cfg["train_count"] if quick else None
    train, train_coords, _ = _draw("train", d.get("train", {"count": 8}), params, cfg, seed, qc)
    held_table = copy.deepcopy(d.get("heldout", {}))
    held_table.setdefault("axis", d.get("train", {}).get("axis", []))
    held_table.setdefault("count", 64)
    held_table.setdefault("seed", seed + 1000)
    if held_table["seed"] == d.get("train", {}).get("seed", seed):
        raise DefinitionError("heldout.seed: must differ from the training seed (held-out data must be new)")
    heldout, heldout_coords, _ = _draw("heldout", held_table, params, cfg, seed + 1000,
                                       quick_cfg["heldout_count"] if quick else None)
    rs = d.get("random_search", {})
    _check_keys("random_search", rs, RANDOM_KEYS)
    log_range = rs.get("log_range", [0.2, 5.0])
    lo, hi = (_number("random_search.log_range", v, 0, lo_open=True) for v in log_range)
    if lo >= hi:
        raise DefinitionError(f"random_search.log_range: low {lo:g} must be < high {hi:g}")
    canonical = json.dumps({"definition": d, "quick": quick}, sort_keys=True, default=str)
    digest = hashlib.sha256(canonical.encode()).hexdigest()[:16]
    return Problem(name, source, d, digest, controller, cfg, params, train, train_coords, heldout, heldout_coords,
                   leaves, transforms, objective, optimizer, (lo, hi), seed, quick)


# ----------------------------------------------------------------------------- the objective

def initial_theta(problem: Problem) -> dict:
    """Unconstrained parameters at the definition's gains: log for positive leaves."""
    theta = {}
    for leaf in problem.leaves:
        value = np.asarray(get_leaf(problem.params, leaf), float)
        theta[leaf] = np.log(value) if problem.transforms[leaf] == "log" else value
    return theta


def physical(problem: Problem, theta: dict) -> dict:
    """Gains in their own units from unconstrained parameters."""
    import jax.numpy as jnp

    return {leaf: (jnp.exp(v) if problem.transforms[leaf] == "log" else v) for leaf, v in theta.items()}


def _with_gains(problem: Problem, params, gains: dict):
    for leaf, value in gains.items():
        original = get_leaf(problem.params, leaf)
        params = set_leaf(params, leaf, tuple(value[i] for i in range(len(original)))
                          if isinstance(original, tuple) else value)
    return params


def per_member(problem: Problem, gains: dict, assignments: list):
    """Metrics, status and the per-member loss terms over a batch of assignments."""
    base = _with_gains(problem, problem.params, gains)
    paths = tuple(leaf for leaf, _ in assignments)
    values = tuple(v for _, v in assignments)
    m, status, diagnostics = batch.batch(batch.rollout_row(problem.cfg, paths, batch.with_diagnostics))(base, values)
    peak_rate = diagnostics["max_abs_rate_deg_s"]
    o = problem.objective
    limit = float(np.asarray(problem.params.limits.max_rate_rad_s)) * 180.0 / math.pi
    terms = m[o["metric"]]
    if o["overshoot_weight"]:
        terms = terms + o["overshoot_weight"] * m["overshoot_deg"]
    if o["effort_weight"]:
        terms = terms + o["effort_weight"] * m["effort"]
    if o["chattering_weight"]:
        terms = terms + o["chattering_weight"] * m["tv_u"]
    terms = terms + o["invalid_weight"] * (peak_rate / limit) ** 4
    return m, status, terms


def robust_loss(problem: Problem, terms, status):
    """mean + lambda CVaR_beta of the member losses; failed members count as a constant."""
    import jax
    import jax.numpy as jnp

    ok = status == 0
    worst_ok = jax.lax.stop_gradient(jnp.max(jnp.where(ok, terms, -jnp.inf)))
    worst_ok = jnp.where(jnp.isfinite(worst_ok), worst_ok, 0.0)
    failed_value = jax.lax.stop_gradient(2.0 * worst_ok + problem.objective["invalid_weight"])
    losses = jnp.where(ok, terms, failed_value)
    n = losses.shape[0]
    k = max(1, int(math.ceil((1.0 - problem.objective["cvar_level"]) * n - 1e-9)))
    tail = jnp.mean(jnp.sort(losses)[-k:])
    return jnp.mean(losses) + problem.objective["cvar_weight"] * tail, losses


def make_loss(problem: Problem, assignments=None):
    """loss(theta) -> (loss, aux) over the training set (or ``assignments``)."""
    assignments = problem.train if assignments is None else assignments

    def loss(theta):
        m, status, terms = per_member(problem, physical(problem, theta), assignments)
        value, losses = robust_loss(problem, terms, status)
        return value, {"losses": losses, "status": status, "metric": m[problem.objective["metric"]]}

    return loss


def forward_value_and_grad(f):
    """Like ``jax.value_and_grad(f, has_aux=True)`` for a scalar f of a small pytree, by forward
    mode: one Jacobian-vector product per input scalar, vmapped over the unit tangents (the
    primal and aux do not depend on the tangent, so they are computed once). Memory does not
    grow with the scan length."""
    import jax
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    def value_and_grad(theta):
        flat, unravel = ravel_pytree(theta)

        def directional(tangent):
            (value, aux), (derivative, _) = jax.jvp(lambda x: f(unravel(x)), (flat,), (tangent,))
            return value, aux, derivative

        value, aux, derivatives = jax.vmap(directional, out_axes=(None, None, 0))(jnp.eye(flat.size, dtype=flat.dtype))
        return (value, aux), unravel(derivatives)

    return value_and_grad


def value_and_grad(problem: Problem, assignments=None):
    """theta -> ((loss, aux), gradient) of :func:`make_loss` in the problem's gradient mode
    (``optimizer.gradient``: forward or reverse)."""
    import jax

    loss = make_loss(problem, assignments)
    if problem.optimizer["gradient"] == "forward":
        return forward_value_and_grad(loss)
    return jax.value_and_grad(loss, has_aux=True)


# ----------------------------------------------------------------------------- optimisation

def optimizer(problem: Problem):
    """optax: global-norm clipping, then Adam on a cosine (or constant) schedule."""
    import optax

    o = problem.optimizer
    lr = (optax.cosine_decay_schedule(o["learning_rate"], o["steps"], alpha=0.1) if o["schedule"] == "cosine"
          else o["learning_rate"])
    return optax.chain(optax.clip_by_global_norm(o["clip_norm"]), optax.adam(lr))


def _save_state(path: Path, problem: Problem, step: int, theta, opt_state, history: list) -> None:
    import jax

    leaves = jax.tree_util.tree_leaves(opt_state)
    arrays = {f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays.update({f"theta_{i}": np.asarray(theta[leaf]) for i, leaf in enumerate(problem.leaves)})
    arrays["step"] = np.asarray(step)
    arrays["digest"] = np.asarray(problem.digest)
    arrays["history"] = np.asarray(json.dumps(history))
    files.write_npz(path, arrays)


def _load_state(path: Path, problem: Problem, opt_state_template):
    import jax

    data = np.load(path)
    if str(data["digest"]) != problem.digest:
        raise cli.UsageError(f"{path.parent}: holds the state of a different definition of {problem.name!r}; "
                             "rerun without --resume to start over")
    treedef = jax.tree_util.tree_structure(opt_state_template)
    n = treedef.num_leaves
    opt_state = jax.tree_util.tree_unflatten(treedef, [np.asarray(data[f"opt_{i}"]) for i in range(n)])
    theta = {leaf: np.asarray(data[f"theta_{i}"]) for i, leaf in enumerate(problem.leaves)}
    return int(data["step"]), theta, opt_state, json.loads(str(data["history"]))


def _norm(tree) -> float:
    return float(math.sqrt(sum(float(np.sum(np.asarray(v) ** 2)) for v in tree.values())))


def _row(problem: Problem, step: int, loss: float, grad_norm: float, theta) -> dict:
    gains = {leaf: np.asarray(v) for leaf, v in physical(problem, theta).items()}
    row = {"step": step, "loss": loss, "grad_norm": grad_norm}
    for leaf, value in gains.items():
        flat = np.atleast_1d(value)
        if flat.size == 1:
            row[leaf] = float(flat[0])
        else:
            for i, v in enumerate(flat):
                row[f"{leaf}[{i}]"] = float(v)
    return row


def refine(problem: Problem, out_dir: Path, resume: bool = False, progress: bool = True):
    """Adam through the simulator; checkpoints after every step. Returns (theta, history, timing)."""
    import jax

    opt = optimizer(problem)
    theta = {k: np.asarray(v) for k, v in initial_theta(problem).items()}
    opt_state = opt.init(theta)
    history, start_step = [], 0
    state_path = out_dir / STATE_FILE
    if resume and state_path.exists():
        start_step, theta, opt_state, history = _load_state(state_path, problem, opt_state)
    update = jax.jit(opt.update)
    t0 = time.perf_counter()
    compiled = jax.jit(value_and_grad(problem)).lower(theta).compile()
    compile_s = time.perf_counter() - t0
    memory = compiled.memory_analysis()
    timing = {"compile_s": compile_s, "step_s": [],
              "peak_memory_mb": (memory.temp_size_in_bytes + memory.argument_size_in_bytes
                                 + memory.output_size_in_bytes) / 1e6 if memory is not None else None}
    steps = problem.optimizer["steps"]
    for step in range(start_step, steps):
        t = time.perf_counter()
        (loss, aux), grads = compiled(theta)
        if not all(np.all(np.isfinite(np.asarray(g))) for g in grads.values()):
            raise FloatingPointError(f"non-finite gradient at step {step}: {grads}")
        history.append(_row(problem, step, float(loss), _norm(grads), theta))
        updates, opt_state = update(grads, opt_state, theta)
        theta = {k: np.asarray(theta[k] + updates[k]) for k in theta}
        out_dir.mkdir(parents=True, exist_ok=True)
        _save_state(state_path, problem, step + 1, theta, opt_state, history)
        timing["step_s"].append(time.perf_counter() - t)
        if progress:
            failed = int(np.count_nonzero(np.asarray(aux["status"])))
            print(f"[{step + 1}/{steps}] {problem.name}: loss {float(loss):.5g}, |grad| {history[-1]['grad_norm']:.3g}"
                  + (f", {failed} failed" if failed else "") + f"  ({timing['step_s'][-1]:.1f} s)", file=sys.stderr, flush=True)
    (final_loss, _), final_grads = compiled(theta)
    history.append(_row(problem, steps, float(final_loss), _norm(final_grads), theta))
    return theta, history, timing


def random_search(problem: Problem, budget_sets: int, progress: bool = True):
    """The best of ``budget_sets`` random gain sets (log-uniform factors of the initial gains in
    random_search.log_range), each evaluated on the whole training set: the same number of
    training-set rollouts as the gradient run. Returns (theta, best training loss, curve)."""
    import jax

    rng = np.random.default_rng([problem.seed, 77])
    lo, hi = problem.random_log_range
    base = initial_theta(problem)
    loss = jax.jit(lambda th: make_loss(problem)(th)[0])
    best, best_theta, curve = math.inf, base, []
    for i in range(budget_sets):
        theta = {}
        for leaf, v in base.items():
            if problem.transforms[leaf] == "log":
                theta[leaf] = v + rng.uniform(math.log(lo), math.log(hi), np.shape(v))
            else:  # centres: shifted by up to +-20 % of their spread
                spread = float(np.ptp(v)) or 1.0
                theta[leaf] = v + rng.uniform(-0.2, 0.2, np.shape(v)) * spread
        value = float(loss(theta))
        if value < best:
            best, best_theta = value, theta
        curve.append(best)
        if progress and (i + 1) % max(1, budget_sets // 5) == 0:
            print(f"random search {i + 1}/{budget_sets}: best loss {best:.5g}", file=sys.stderr, flush=True)
    return best_theta, best, curve


def evaluate(problem: Problem, theta: dict) -> dict:
    """Held-out statistics of a gain set: per metric mean with a 95 % interval, p95, CVaR95;
    success rate with its Wilson interval; and the objective on the held-out set."""
    import jax

    @jax.jit
    def run(th):
        m, status, terms = per_member(problem, physical(problem, th), problem.heldout)
        value, _ = robust_loss(problem, terms, status)
        return m, status, value

    m, status, value = run(theta)
    status = np.asarray(status)
    ok = status == 0
    out = {"objective": float(value), "count": int(status.size), "ok": int(ok.sum()),
           "success_rate_ci95": list(stats.wilson_interval(int(ok.sum()), int(status.size))), "metrics": {}}
    for name in (problem.objective["metric"], "iae", "settling_time_s", "overshoot_deg", "final_error_deg", "tv_u"):
        if name not in m:
            continue
        v = np.asarray(m[name], float)[ok]
        d = stats.describe(v)
        half = 1.96 * d["std"] / math.sqrt(v.size) if v.size > 1 else 0.0
        out["metrics"][name] = {**d, "ci95": [d["mean"] - half, d["mean"] + half] if d["mean"] is not None else None}
    return out


def response(problem: Problem, theta: dict, record_points: int = 1500):
    """Trajectory of the nominal member (the definition's base plant and friction) [deg]."""
    cfg = dataclasses.replace(problem.cfg, checkpoint_every=0,
                              record_every=max(1, problem.cfg.n_steps // record_points))
    p = _with_gains(problem, problem.params, {k: np.asarray(v) for k, v in physical(problem, theta).items()})
    tr = rollout(cfg, p).trajectory
    rad = 180.0 / math.pi
    return {"t": np.asarray(tr.t), "alpha_deg": np.asarray(tr.alpha) * rad,
            "alpha_ref_deg": np.asarray(tr.alpha_ref) * rad,
            "error_deg": (np.asarray(tr.alpha_ref) - np.asarray(tr.alpha)) * rad}


def report_markdown(problem, gains_table, evaluations, timing, budget_sets, wall_s) -> str:
    """report.md: what was tuned, the held-out table with intervals, costs."""
    metric = problem.objective["metric"]
    lines = [f"# Gain refinement: {problem.name}", "", problem.definition.get("description", ""), "",
             f"Controller `{problem.controller}`; tuned: {', '.join(f'`{x}`' for x in problem.leaves)}; objective "
             f"mean + {problem.objective['cvar_weight']:g} CVaR{problem.objective['cvar_level']:g} of {metric}"
             f" (+ penalties, see tabjax/tune.py). Training set {len(next(iter(problem.train_coords.values())))} "
             f"rollouts (seed {problem.seed}); held-out set {evaluations['initial']['count']} rollouts (another seed). "
             f"Random search: {budget_sets} gain sets on the training set (the gradient run's rollout budget).",
             "", "## Held-out results (mean [95 % CI], p95, CVaR95 over the ok rollouts)", "",
             f"| gains | objective | success | {metric} mean [95 % CI] | {metric} p95 | {metric} CVaR95 | settling [s] | overshoot [deg] |",
             "|---|---|---|---|---|---|---|---|"]
    for label, key in (("paper (initial)", "initial"), ("refined (gradient)", "refined"), ("random search", "random")):
        e = evaluations[key]
        mm = e["metrics"][metric]
        st = e["metrics"].get("settling_time_s", {})
        os_ = e["metrics"].get("overshoot_deg", {})
        fmt = lambda d, k: f"{d[k]:.4g}" if d and d.get(k) is not None else "-"
        lines.append(f"| {label} | {e['objective']:.4g} | {e['ok']}/{e['count']} | {mm['mean']:.4g} "
                     f"[{mm['ci95'][0]:.4g}, {mm['ci95'][1]:.4g}] | {mm['p95']:.4g} | {mm['cvar95']:.4g} | "
                     f"{fmt(st, 'mean')} | {fmt(os_, 'mean')} |")
    lines += ["", "## Gains", "", "| leaf | initial | refined | random search |", "|---|---|---|---|"]
    for leaf in problem.leaves:
        fmt = lambda v: ", ".join(f"{x:.4g}" for x in np.atleast_1d(v))
        lines.append(f"| `{leaf}` | {fmt(gains_table['initial'][leaf])} | {fmt(gains_table['refined'][leaf])} | "
                     f"{fmt(gains_table['random_search'][leaf])} |")
    step_s = timing["step_s"]
    lines += ["", "## Cost", "",
              f"- {problem.optimizer['steps']} Adam steps, {np.mean(step_s) if step_s else float('nan'):.2f} s per step "
              f"(value and gradient over the training set), compile {timing['compile_s']:.1f} s, wall {wall_s:.0f} s;",
              f"- peak memory of the compiled gradient program: {timing['peak_memory_mb']:.3g} MB "
              f"({_gradient_words(problem)});",
              f"- horizon {float(problem.params.timing.final_time_s):g} s at T = {float(problem.params.timing.control_period_s):g} s, "
              f"dtype {problem.cfg.dtype}."]
    return "\n".join(lines) + "\n"


def _gradient_words(problem: Problem) -> str:
    o = problem.optimizer
    if o["gradient"] == "forward":
        return f"forward mode, {o['tuned_scalars']} tangents, {problem.cfg.n_steps} steps"
    return f"reverse mode, jax.checkpoint every {o['checkpoint_every']} of {problem.cfg.n_steps} steps"


def run(problem: Problem, out_dir: Path, resume: bool = False, progress: bool = True) -> dict:
    """Refine, run the random-search baseline, evaluate on held-out data, write the outputs."""
    start = time.perf_counter()
    files.check_writable(out_dir)
    if not resume and (out_dir / STATE_FILE).exists():
        (out_dir / STATE_FILE).unlink()
    theta, history, timing = refine(problem, out_dir, resume, progress)
    budget_sets = problem.optimizer["steps"]
    rs_theta, rs_loss, rs_curve = random_search(problem, budget_sets, progress)
    init = initial_theta(problem)
    evaluations = {"initial": evaluate(problem, init), "refined": evaluate(problem, theta),
                   "random": evaluate(problem, rs_theta)}
    as_list = lambda th: {k: np.asarray(v).tolist() for k, v in physical(problem, th).items()}
    gains_table = {"initial": as_list(init), "refined": as_list(theta), "random_search": as_list(rs_theta)}
    wall = time.perf_counter() - start
    with files.staged_output(out_dir) as stage:
        files.write_json(stage / "gains.json", {**gains_table, "controller": problem.controller,
                                              "digest": problem.digest, "seed": problem.seed,
                                              "training_loss": {"initial": history[0]["loss"], "refined": history[-1]["loss"],
                                                                "random_search": rs_loss},
                                              "heldout": evaluations})
        columns = list(history[0])
        files.write_text(stage / "history.csv", ",".join(columns) + "\n" + "\n".join(
            ",".join(format(row[c], ".17g") if isinstance(row[c], float) else str(row[c]) for c in columns)
            for row in history) + "\n")
        files.write_text(stage / "report.md", report_markdown(problem, gains_table, evaluations, timing, budget_sets, wall))
        plots.loss_curve(stage / "loss_curve.png", [r["loss"] for r in history], rs_curve, problem.name)
        plots.response_figure(stage / "response.png", f"{problem.name}: nominal response, initial vs refined gains",
                              {"initial": response(problem, init), "refined": response(problem, theta)})
    (out_dir / STATE_FILE).unlink(missing_ok=True)
    return {"gains": gains_table, "heldout": evaluations, "history": history, "timing": timing, "wall_s": wall}


def main(argv=None):
    """Entry point of ``python -m tabjax.tune``."""
    parser = argparse.ArgumentParser(prog=cli.prog("tune"), description=__doc__.splitlines()[0])
    cli.add_definition(parser, "tuning problem", "results/tune/<NAME>", "seed of the training draws")
    parser.add_argument("--steps", type=int, default=None, metavar="N", help="optimizer steps (overrides the file)")
    parser.add_argument("--lr", type=float, default=None, metavar="X", help="learning rate (overrides the file)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run from its checkpoint")
    args = parser.parse_args(argv)
    if args.list:
        print(sweepdef.listing(shipped()))
        return
    cli.check_definition_args(args, "tuning problem")
    if args.steps is not None and args.steps < 1:
        raise cli.UsageError(f"--steps: must be an integer >= 1, got {args.steps}")
    if args.lr is not None and not (math.isfinite(args.lr) and args.lr > 0):
        raise cli.UsageError(f"--lr: must be a positive number, got {args.lr}")
    quick = args.quick or cli.quick_from_env()
    problem = resolve(args.name, quick=quick, overrides=sweepdef.parse_set(args.set), steps=args.steps,
                      lr=args.lr, seed=args.seed)
    out_dir = Path(args.out or DEFAULT_OUT / problem.name)
    files.check_writable(out_dir)
    if args.resume and not (out_dir / STATE_FILE).exists():
        print(f"{out_dir}: no interrupted run to resume; starting from the beginning", file=sys.stderr)
    result = run(problem, out_dir, resume=args.resume)
    ev = result["heldout"]
    metric = problem.objective["metric"]
    print(f"held-out {metric}: initial {ev['initial']['metrics'][metric]['mean']:.4g}, refined "
          f"{ev['refined']['metrics'][metric]['mean']:.4g}, random search {ev['random']['metrics'][metric]['mean']:.4g}; "
          f"wrote {out_dir}/gains.json, history.csv, report.md and figures in {result['wall_s']:.0f} s")


if __name__ == "__main__":
    sys.exit(cli.main_wrapper(main))
