"""``python -m tabjax.tune NAME``: gain refinement by gradient through the differentiable loop.

``[optimizer] method``: ``adam`` (below), ``cmaes`` or ``es`` (derivative-free, evosax:
tabjax.studies.tune_evolve), or ``auto``, which picks Adam or CMA-ES from the gradient
diagnostics at the initial gains (tabjax.studies.tune_diagnostics).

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
import dataclasses
import functools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from tabjax import cli
from tabjax.model import components
from tabjax.report import figures, files, stats
from tabjax.report import progress as report_progress
from tabjax.definitions import reading
from tabjax.definitions.tune import TuningProblem, resolve
from tabjax.sim import batch
from tabjax.sim.loop import get_leaf, rollout, set_leaf

STATE_FILE = ".tune_state.npz"
DEFAULT_OUT = Path("results") / "tune"


# ----------------------------------------------------------------------------- the objective

def initial_theta(problem: TuningProblem) -> dict:
    """Unconstrained parameters at the definition's gains: log for positive leaves."""
    theta = {}
    for leaf in problem.leaves:
        value = np.asarray(get_leaf(problem.params, leaf), float)
        theta[leaf] = np.log(value) if problem.transforms[leaf] == "log" else value
    return theta


def physical(problem: TuningProblem, theta: dict) -> dict:
    """Gains in their own units from unconstrained parameters."""
    import jax.numpy as jnp

    return {leaf: (jnp.exp(v) if problem.transforms[leaf] == "log" else v) for leaf, v in theta.items()}


def _with_gains(problem: TuningProblem, params, gains: dict):
    for leaf, value in gains.items():
        original = get_leaf(problem.params, leaf)
        params = set_leaf(params, leaf, tuple(value[i] for i in range(len(original)))
                          if isinstance(original, tuple) else value)
    return params


@functools.cache
def _finite_tangents():
    import jax
    import jax.numpy as jnp

    @jax.custom_jvp
    def finite_tangents(x):
        """x; in forward mode, its tangent with every non-finite entry replaced by 0."""
        return x

    @finite_tangents.defjvp
    def _(primals, tangents):
        return primals[0], jnp.where(jnp.isfinite(tangents[0]), tangents[0], 0.0)

    return finite_tangents


def per_member(problem: TuningProblem, gains: dict, assignments: list, finite_tangents: bool = False):
    """Metrics, status and the per-member loss terms over a batch of assignments.
    ``finite_tangents`` (forward mode): a member whose loss term has a non-finite derivative (its
    rollout's tangents overflowed: a loop that chatters at kN) contributes no gradient instead of
    making every gradient NaN; its value still counts."""
    base = _with_gains(problem, problem.params, gains)
    paths = tuple(leaf for leaf, _ in assignments)
    values = tuple(v for _, v in assignments)
    m, status, diagnostics = batch.batch(batch.rollout_row(problem.cfg, paths, batch.with_diagnostics))(base, values)
    terms = member_terms(problem, m, diagnostics)
    if finite_tangents:
        return m, status, _finite_tangents()(terms), terms
    return m, status, terms


def member_terms(problem: TuningProblem, m: dict, diagnostics: dict):
    """The per-rollout loss terms L_i of a batch's metrics and diagnostics."""
    peak_rate = diagnostics["max_abs_rate_deg_s"]
    o = problem.objective
    limit = float(np.asarray(problem.params.limits.max_rate_rad_s)) * 180.0 / math.pi
    if o.get("kind") == "success":
        from tabjax.studies import tune_objective

        return tune_objective.spec_terms(problem.spec, o["temperature"], m) + o["invalid_weight"] * (peak_rate / limit) ** 4
    terms = m[o["metric"]]
    if o["overshoot_weight"]:
        terms = terms + o["overshoot_weight"] * m["overshoot_deg"]
    if o["effort_weight"]:
        terms = terms + o["effort_weight"] * m["effort"]
    if o["chattering_weight"]:
        terms = terms + o["chattering_weight"] * m["tv_u"]
    return terms + o["invalid_weight"] * (peak_rate / limit) ** 4


def robust_loss(problem: TuningProblem, terms, status):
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


def make_loss(problem: TuningProblem, assignments=None):
    """loss(theta) -> (loss, aux) over the training set (or ``assignments``)."""
    assignments = problem.train if assignments is None else assignments

    forward = problem.optimizer["gradient"] == "forward"

    def loss(theta):
        out = per_member(problem, physical(problem, theta), assignments, finite_tangents=forward)
        m, status, terms = out[:3]
        value, losses = robust_loss(problem, terms, status)
        aux = {"losses": losses, "status": status, "metric": m[problem.objective["metric"]]}
        return value, ({**aux, "raw_terms": out[3]} if forward else aux)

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
            (value, aux), (derivative, aux_tangent) = jax.jvp(lambda x: f(unravel(x)), (flat,), (tangent,))
            raw = aux_tangent.get("raw_terms") if isinstance(aux_tangent, dict) else None
            dropped = jnp.sum(~jnp.isfinite(raw)) if raw is not None else jnp.zeros((), jnp.int32)
            return value, aux, derivative, dropped, (raw if raw is not None else jnp.zeros(0, flat.dtype))

        value, aux, derivatives, dropped, members = jax.vmap(directional, out_axes=(None, None, 0, 0, 1))(
            jnp.eye(flat.size, dtype=flat.dtype))
        if isinstance(aux, dict) and "raw_terms" in aux:  # members whose gradient was non-finite
            # members: each training member's own derivative (members x scalars), for the diagnostics
            aux = {**{k: v for k, v in aux.items() if k != "raw_terms"}, "dropped": jnp.max(dropped),
                   "member_gradients": members}
        return (value, aux), unravel(derivatives)

    return value_and_grad


def value_and_grad(problem: TuningProblem, assignments=None):
    """theta -> ((loss, aux), gradient) of :func:`make_loss` in the problem's gradient mode
    (``optimizer.gradient``: forward or reverse)."""
    import jax

    loss = make_loss(problem, assignments)
    if problem.optimizer["gradient"] == "forward":
        return forward_value_and_grad(loss)
    return jax.value_and_grad(loss, has_aux=True)


# ----------------------------------------------------------------------------- optimisation

def optimizer(problem: TuningProblem):
    """optax: global-norm clipping, then Adam on a cosine (or constant) schedule."""
    import optax

    o = problem.optimizer
    lr = (optax.cosine_decay_schedule(o["learning_rate"], o["steps"], alpha=0.1) if o["schedule"] == "cosine"
          else o["learning_rate"])
    return optax.chain(optax.clip_by_global_norm(o["clip_norm"]), optax.adam(lr))


def _save_state(path: Path, problem: TuningProblem, step: int, theta, opt_state, history: list) -> None:
    import jax

    leaves = jax.tree_util.tree_leaves(opt_state)
    arrays = {f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays.update({f"theta_{i}": np.asarray(theta[leaf]) for i, leaf in enumerate(problem.leaves)})
    arrays["step"] = np.asarray(step)
    arrays["digest"] = np.asarray(problem.digest)
    arrays["history"] = np.asarray(json.dumps(history))
    files.write_npz(path, arrays)


def _load_state(path: Path, problem: TuningProblem, opt_state_template):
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
    """The global 2-norm, scaled by the largest entry first (finite gradients of 1e200 stay finite)."""
    flat = np.concatenate([np.ravel(np.asarray(v, float)) for v in tree.values()])
    scale = float(np.max(np.abs(flat))) if flat.size else 0.0
    if not math.isfinite(scale) or scale == 0.0:
        return scale
    return scale * float(np.sqrt(np.sum((flat / scale) ** 2)))


def _row(problem: TuningProblem, step: int, loss: float, grad_norm: float, theta) -> dict:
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


def set_size(assignments: list) -> int:
    """Rollouts of a training or held-out set (its assignments' batch axis)."""
    import jax

    leaves = [leaf for _, values in assignments for leaf in jax.tree_util.tree_leaves(values)]
    return int(np.shape(leaves[0])[0]) if leaves else 1


def gradient_programs(problem: TuningProblem, theta, bar: bool = False):
    """(compiled value-and-gradient, jitted tangent program, compile seconds): what an Adam step
    runs, and what its diagnostics run (tabjax.studies.tune_diagnostics)."""
    import jax

    from tabjax.studies import tune_diagnostics

    t0 = time.perf_counter()
    with report_progress.Progress(1, unit="program", desc=f"{problem.name}: compiling", enabled=bar, leave=False):
        compiled = jax.jit(value_and_grad(problem)).lower(theta).compile()
    return compiled, tune_diagnostics.tangent_program(problem), time.perf_counter() - t0


def diagnose(problem: TuningProblem, aux, tangents, theta) -> dict:
    """The diagnostic columns of a gradient step at ``theta`` (its aux from the gradient program)."""
    from tabjax.studies import tune_diagnostics

    t, norms, status = tangents(theta)
    return tune_diagnostics.summary(aux.get("member_gradients", np.zeros((0, 0))), t, norms, status)


def refine(problem: TuningProblem, out_dir: Path, resume: bool = False, progress: bool = True, bar: bool = False,
           programs=None):
    """Adam through the simulator; checkpoints after every step. Returns (theta, history, timing).
    Every step also records its diagnostics (:func:`diagnose`). ``programs``: those of
    :func:`gradient_programs`, when already compiled. ``bar``: a progress bar over the steps
    (tabjax.report.progress) instead of a line per step."""
    import jax

    opt = optimizer(problem)
    theta = {k: np.asarray(v) for k, v in initial_theta(problem).items()}
    opt_state = opt.init(theta)
    history, start_step = [], 0
    state_path = out_dir / STATE_FILE
    if resume and state_path.exists():
        start_step, theta, opt_state, history = _load_state(state_path, problem, opt_state)
    update = jax.jit(opt.update)
    compiled, tangents, compile_s = programs if programs is not None else gradient_programs(problem, theta, bar)
    memory = compiled.memory_analysis()
    timing = {"compile_s": compile_s, "step_s": [],
              "peak_memory_mb": (memory.temp_size_in_bytes + memory.argument_size_in_bytes
                                 + memory.output_size_in_bytes) / 1e6 if memory is not None else None}
    steps = problem.optimizer["steps"]
    shown = report_progress.Progress(steps, unit="step", desc=f"{problem.name}: Adam", enabled=bar, initial=start_step)
    with shown:
        for step in range(start_step, steps):
            t = time.perf_counter()
            shown.begin(1.0, "step", "this step")
            (loss, aux), grads = compiled(theta)
            diagnostics = diagnose(problem, aux, tangents, theta)
            if not all(np.all(np.isfinite(np.asarray(g))) for g in grads.values()):
                raise FloatingPointError(f"non-finite gradient at step {step}: {grads}")
            norm = _norm(grads)
            history.append(_row(problem, step, float(loss), norm, theta))
            if norm > problem.optimizer["clip_norm"]:  # clipped here, where a norm of 1e200 does not overflow
                grads = {k: np.asarray(v) * (problem.optimizer["clip_norm"] / norm) for k, v in grads.items()}
            history[-1]["dropped_gradients"] = int(aux.get("dropped", 0))
            history[-1].update(diagnostics)
            updates, opt_state = update(grads, opt_state, theta)
            theta = {k: np.asarray(theta[k] + updates[k]) for k in theta}
            out_dir.mkdir(parents=True, exist_ok=True)
            _save_state(state_path, problem, step + 1, theta, opt_state, history)
            timing["step_s"].append(time.perf_counter() - t)
            failed = int(np.count_nonzero(np.asarray(aux["status"])))
            dropped = history[-1]["dropped_gradients"]
            text = (f"loss {float(loss):.5g}, |grad| {history[-1]['grad_norm']:.3g}"
                    + (f", {failed} failed" if failed else "") + (f", {dropped} without gradient" if dropped else ""))
            shown.finish_step(text, f"[{step + 1}/{steps}] {problem.name}: {text}  ({timing['step_s'][-1]:.1f} s)"
                              if progress else None)
    (final_loss, final_aux), final_grads = compiled(theta)
    history.append(_row(problem, steps, float(final_loss), _norm(final_grads), theta))
    history[-1]["dropped_gradients"] = int(final_aux.get("dropped", 0))
    history[-1].update(diagnose(problem, final_aux, tangents, theta))
    return theta, history, timing


def random_search(problem: TuningProblem, budget_sets: int, progress: bool = True, bar: bool = False, rows=None):
    """The best of ``budget_sets`` random gain sets (log-uniform factors of the initial gains in
    random_search.log_range), each evaluated on the whole training set: the same number of
    training-set rollouts as the gradient run. Returns (theta, best training loss, curve).
    ``bar``: a progress bar over the candidates instead of five lines. ``rows``: the
    tabjax.studies.tune_rows.Rows to run on (as many gain sets per call as it holds)."""
    from tabjax.studies import tune_rows

    rng = np.random.default_rng([problem.seed, 77])
    lo, hi = problem.random_log_range
    base = initial_theta(problem)
    rows = rows or tune_rows.Rows(problem, set_size(problem.train))
    candidates = []
    for _ in range(budget_sets):
        theta = {}
        for leaf, v in base.items():
            if problem.transforms[leaf] == "log":
                theta[leaf] = v + rng.uniform(math.log(lo), math.log(hi), np.shape(v))
            else:  # centres: shifted by up to +-20 % of their spread
                spread = float(np.ptp(v)) or 1.0
                theta[leaf] = v + rng.uniform(-0.2, 0.2, np.shape(v)) * spread
        candidates.append(theta)
    per_call = max(1, rows.size // set_size(problem.train))
    best, best_theta, curve = math.inf, base, []
    shown = report_progress.Progress(budget_sets, unit="candidate", desc=f"{problem.name}: random search", enabled=bar)
    with shown:
        for start in range(0, budget_sets, per_call):
            part = candidates[start:start + per_call]
            shown.begin(float(len(part)), "candidate", "these candidates")
            losses, failed, _ = rows.losses([tune_rows.z_of(problem, physical_numpy(problem, th)) for th in part],
                                            problem.train)
            for theta, value, bad in zip(part, losses, failed):
                value = math.inf if bad else float(value)
                if value < best:
                    best, best_theta = value, theta
                curve.append(best)
            if shown.on:
                shown.set_postfix_str(f"best loss {best:.5g}")
                shown.end(len(part))
            elif progress:
                print(f"random search {len(curve)}/{budget_sets}: best loss {best:.5g}", file=sys.stderr, flush=True)
    return best_theta, best, curve


def evaluate(problem: TuningProblem, theta: dict, rows=None, assignments=None) -> dict:
    """Statistics of a gain set on a set (default the held-out one): per metric mean with a 95 %
    interval, p95, CVaR95; the valid rate (and with a [spec], the meets-spec rate) with its Wilson
    interval; and the objective. ``rows``: the tabjax.studies.tune_rows.Rows to run on."""
    from tabjax.studies import tune_rows

    assignments = problem.heldout if assignments is None else assignments
    rows = rows or tune_rows.Rows(problem, set_size(assignments))
    m, status, terms = rows.candidates(tune_rows.z_of(problem, physical_numpy(problem, theta))[None], assignments)[0]
    return summarise(problem, m, status, terms)


def summarise(problem: TuningProblem, m: dict, status: np.ndarray, terms: np.ndarray) -> dict:
    """:func:`evaluate`'s statistics of one gain set's rollouts over a set."""
    from tabjax.studies import tune_rows

    value, _ = robust_loss(problem, terms, status)
    ok = status == 0
    out = {"objective": float(value), "count": int(status.size), "ok": int(ok.sum()),
           **tune_rows.success_record(problem, m, status), "metrics": {}}
    for name in (problem.objective["metric"], "iae", "settling_time_s", "overshoot_deg", "final_error_deg", "tv_u"):
        if name not in m:
            continue
        v = np.asarray(m[name], float)[ok]
        d = stats.describe(v)
        half = 1.96 * d["std"] / math.sqrt(v.size) if v.size > 1 else 0.0
        out["metrics"][name] = {**d, "ci95": [d["mean"] - half, d["mean"] + half] if d["mean"] is not None else None}
    return out


def physical_numpy(problem: TuningProblem, theta: dict) -> dict:
    """:func:`physical` in NumPy (no JAX array for values that only go back to NumPy)."""
    return {leaf: (np.exp(np.asarray(v, float)) if problem.transforms[leaf] == "log" else np.asarray(v, float))
            for leaf, v in theta.items()}


def response(problem: TuningProblem, theta: dict, record_points: int = 1500):
    """Trajectory of the nominal member (the definition's base plant and friction) [deg]."""
    cfg = dataclasses.replace(problem.cfg, checkpoint_every=0,
                              record_every=max(1, problem.cfg.n_steps // record_points))
    p = _with_gains(problem, problem.params, {k: np.asarray(v) for k, v in physical(problem, theta).items()})
    tr = rollout(cfg, p).trajectory
    rad = 180.0 / math.pi
    return {"t": np.asarray(tr.t), "alpha_deg": np.asarray(tr.alpha) * rad,
            "alpha_ref_deg": np.asarray(tr.alpha_ref) * rad,
            "error_deg": (np.asarray(tr.alpha_ref) - np.asarray(tr.alpha)) * rad}


def report_markdown(problem, gains_table, evaluations, timing, budget_sets, wall_s, result=None) -> str:
    """report.md: what was tuned, the method (and why), the held-out table with intervals, costs."""
    metric = problem.objective["metric"]
    result = result or {"method": "adam", "reason": "named by optimizer.method", "outcome": {}}
    used = result["method"]
    label = METHOD_LABELS[used]
    lines = [f"# Gain refinement: {problem.name}", "", problem.definition.get("description", ""), "",
             f"Controller `{problem.controller}`; tuned: {', '.join(f'`{x}`' for x in problem.leaves)}; objective "
             f"{objective_words(problem)}. Training set {len(next(iter(problem.train_coords.values())))} "
             f"rollouts (seed {problem.seed}); held-out set {evaluations['initial']['count']} rollouts (another seed). "
             f"Random search: {budget_sets} gain sets on the training set (the refinement's rollout budget).",
             "", "## Method", "", f"{label}: {result['reason']}."]
    outcome = result["outcome"]
    if outcome.get("all_failed"):
        lines.append("Every member failed on the training set: the initial gains are kept.")
    elif outcome.get("kept_initial"):
        lines.append("The refinement found nothing better than the initial gains on the training loss: they are kept.")
    history = result.get("history") or []
    if used == "adam" and history and "finite_fraction" in history[0]:
        d = history[0]
        lines.append(f"At the initial gains: finite derivative in {d['finite_fraction']:.0%} of the training members, "
                     f"their gradient norms {d['grad_norm_min']:.3g} / {d['grad_norm_median']:.3g} / "
                     f"{d['grad_norm_max']:.3g} (min / median / max), largest tangent growth rate "
                     f"{d['exponent_max']:.4g} 1/s (history.csv has them per step).")
    selection = result.get("selection")
    if selection:
        val = selection["validation"]
        lines += ["", "## Selection (never worse than the defaults)", "",
                  f"Validation set: {set_size(problem.validation)} draws of their own (another seed). "
                  f"Kept: **{'the refined gains' if selection['keep'] == 'tuned' else 'the defaults'}**: "
                  f"{selection['reason']}.", ""]
        if problem.spec:
            lines += ["| gains | train meets spec | validation meets spec | held-out meets spec |", "|---|---|---|---|"]
            for label, key, vkey in (("defaults", "initial", "default"), ("refined", "refined", "tuned")):
                tr, v, h = result.get("train_success", {}).get(key), val.get(vkey), evaluations[key]
                lines.append(f"| {label} | {_rate(tr)} | {_rate(v)} | {_rate(h)} |")
            d = evaluations.get("tuned_minus_initial")
            if d:
                lines += ["", f"Held-out, tuned (kept) - defaults: {100 * d['difference']:+.1f} percentage points "
                          f"[{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}] (paired bootstrap 95 %), "
                          f"{d['gained']} draws gained and {d['lost']} lost, McNemar p = {d['p_value']:.2g}."]
    lines += [
             "", f"Training set over {', '.join(f'`{c}`' for c in problem.train_coords) or 'no axis'}; held-out set over "
             f"{', '.join(f'`{c}`' for c in problem.heldout_coords) or 'no axis'}.",
             "", "## Held-out results (mean [95 % CI], p95, CVaR95 over the ok rollouts)", "",
             f"| gains | objective | valid | {metric} mean [95 % CI] | {metric} p95 | {metric} CVaR95 | settling [s] | overshoot [deg] |",
             "|---|---|---|---|---|---|---|---|"]
    for label, key in (("paper (initial)", "initial"), (f"refined ({SHORT_LABELS[used]})", "refined"), ("random search", "random")):
        e = evaluations[key]
        mm = e["metrics"][metric]
        st = e["metrics"].get("settling_time_s", {})
        os_ = e["metrics"].get("overshoot_deg", {})
        fmt = lambda d, k: f"{d[k]:.4g}" if d and d.get(k) is not None else "-"
        ci = f" [{mm['ci95'][0]:.4g}, {mm['ci95'][1]:.4g}]" if mm.get("ci95") else ""  # none: no ok rollout
        lines.append(f"| {label} | {e['objective']:.4g} | {e['ok']}/{e['count']} | {fmt(mm, 'mean')}{ci} | "
                     f"{fmt(mm, 'p95')} | {fmt(mm, 'cvar95')} | {fmt(st, 'mean')} | {fmt(os_, 'mean')} |")
    lines += ["", "## Gains", "", "| leaf | initial | refined | random search | tuned (kept) |", "|---|---|---|---|---|"]
    for leaf in problem.leaves:
        fmt = lambda v: ", ".join(f"{x:.4g}" for x in np.atleast_1d(v))
        lines.append(f"| `{leaf}` | {fmt(gains_table['initial'][leaf])} | {fmt(gains_table['refined'][leaf])} | "
                     f"{fmt(gains_table['random_search'][leaf])} | {fmt(gains_table.get('tuned', gains_table['refined'])[leaf])} |")
    step_s = timing["step_s"]
    o, mean_s = problem.optimizer, np.mean(step_s) if step_s else float("nan")
    if used == "grid":
        cost = [f"- {budget_sets} gain sets x {set_size(problem.train)} training draws, in batches of "
                f"{result['rows'].size} rollouts, {mean_s:.2f} s, compile {timing['compile_s']:.1f} s, wall {wall_s:.0f} s;"]
    elif used == "adam":
        cost = [f"- {o['steps']} Adam steps, {mean_s:.2f} s per step (value and gradient over the training set), "
                f"compile {timing['compile_s']:.1f} s, wall {wall_s:.0f} s;",
                f"- peak memory of the compiled gradient program: {timing['peak_memory_mb']:.3g} MB "
                f"({_gradient_words(problem)});"]
    else:
        cost = [f"- {o['generations']} generations of {o['population']} members x {set_size(problem.train)} training "
                f"draws = {o['population'] * set_size(problem.train)} rollouts per generation (one batch), "
                f"{mean_s:.2f} s per generation, compile {timing['compile_s']:.1f} s, wall {wall_s:.0f} s;",
                f"- peak memory of the compiled population program: {timing['peak_memory_mb']:.3g} MB;"]
    lines += ["", "## Cost", "", *cost,
              f"- horizon {float(problem.params.timing.final_time_s):g} s at T = {float(problem.params.timing.control_period_s):g} s, "
              f"dtype {problem.cfg.dtype}."]
    return "\n".join(lines) + "\n"


def objective_words(problem: TuningProblem) -> str:
    """The objective in a few words."""
    o = problem.objective
    cvar = f" + {o['cvar_weight']:g} CVaR{o['cvar_level']:g}" if o["cvar_weight"] else ""
    if o["kind"] == "success":
        bounds = ", ".join(f"{k} <= {v:g}" for k, v in problem.spec.items())
        return (f"mean{cvar} of the success surrogate of the spec ({bounds}; softplus margins relative to each "
                f"bound, temperature {o['temperature']:g}, tabjax/studies/tune_objective.py)")
    return f"mean{cvar} of {o['metric']} (+ penalties, see tabjax/studies/tune.py)"


def _rate(record) -> str:
    """``k/n = p % [lo, hi]`` of a success record's meets-spec count (Wilson 95 %), or "-"."""
    if not record or "meets_spec" not in record:
        return "-"
    k, n = record["meets_spec"], record["count"]
    lo, hi = record["meets_spec_ci95"]
    return f"{k}/{n} = {100 * k / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


def _gradient_words(problem: TuningProblem) -> str:
    o = problem.optimizer
    if o["gradient"] == "forward":
        return f"forward mode, {o['tuned_scalars']} tangents, {problem.cfg.n_steps} steps"
    return f"reverse mode, jax.checkpoint every {o['checkpoint_every']} of {problem.cfg.n_steps} steps"


def write_history(path: Path, history: list) -> None:
    """history.csv: one row per evaluation of the training loss (step, loss, |grad| or the
    generation's statistics, the gains, the diagnostics); a value that does not exist (no member
    succeeded, no per-member derivative) is left empty."""
    columns = list(history[0])

    def cell(value):
        if isinstance(value, float):
            return "" if math.isnan(value) else format(value, ".17g")
        return "" if value is None else str(value)

    files.write_text(path, ",".join(columns) + "\n" + "\n".join(",".join(cell(row.get(c)) for c in columns)
                                                                for row in history) + "\n")


def optimise(problem: TuningProblem, out_dir: Path, resume: bool = False, progress: bool = True,
             bar: bool = False) -> dict:
    """The problem's method (``optimizer.method``; ``auto`` decides from the gradient diagnostics
    at the initial gains). Returns {method, reason, probe, theta, history, timing, outcome,
    budget_sets}; outcome: the training losses of the initial and final gains, and whether every
    member failed. The final gains are never worse on the training loss than the initial ones."""
    from tabjax.studies import tune_diagnostics, tune_evolve

    from tabjax.studies import tune_rows

    o = problem.optimizer
    method, reason, probe, programs = o["method"], "named by optimizer.method", None, None
    rows = tune_rows.Rows(problem, o["population"] * set_size(problem.train))
    if method == "auto":
        theta0 = {k: np.asarray(v) for k, v in initial_theta(problem).items()}
        programs = gradient_programs(problem, theta0, bar)
        (_, aux), _ = programs[0](theta0)
        probe = diagnose(problem, aux, programs[1], theta0)
        method, reason = tune_diagnostics.decide(problem, probe)
        if progress:
            print(f"{problem.name}: method auto chose {method}: {reason}", file=sys.stderr, flush=True)
    if method == "adam":
        theta, history, timing = refine(problem, out_dir, resume, progress, bar, programs)
        initial, final = history[0]["loss"], history[-1]["loss"]
        kept = not (math.isfinite(final) and final <= initial)
        if kept:  # Adam ended worse than it started: the definition's gains stay
            theta = initial_theta(problem)
        outcome = {"initial_loss": initial, "final_loss": initial if kept else final, "all_failed": False,
                   "kept_initial": kept}
        budget = o["steps"]
    elif method == "grid":
        t0 = time.perf_counter()
        z, history, outcome = tune_evolve.grid(problem, rows, progress, bar)
        theta, budget = tune_rows.theta_of(problem, z), outcome["gain_sets"]
        timing = {"compile_s": rows.compile_s, "step_s": [time.perf_counter() - t0],
                  "peak_memory_mb": rows.peak_memory_mb}
    else:
        chosen = dataclasses.replace(problem, optimizer={**o, "method": method})
        start_z, grid_history, grid_outcome = None, [], None
        if o["start"] == "grid":
            start_z, grid_history, grid_outcome = tune_evolve.grid(problem, rows, progress, bar)
        theta, history, timing, outcome = tune_evolve.evolve(chosen, out_dir, resume, progress, bar, start_z, rows)
        budget = o["population"] * o["generations"] + (len(grid_history) if grid_outcome else 0)
        if grid_outcome:
            outcome["grid"] = grid_outcome
            history = [{**r, "stage": "grid"} for r in grid_history] + [{**r, "stage": method} for r in history]
    return {"method": method, "reason": reason, "probe": probe, "theta": theta, "history": history,
            "timing": timing, "outcome": outcome, "budget_sets": budget, "rows": rows}


METHOD_LABELS = {"adam": "Adam (gradient)", "cmaes": "CMA-ES", "es": "OpenAI-ES", "grid": "log grid"}
SHORT_LABELS = {"adam": "gradient", "cmaes": "CMA-ES", "es": "OpenAI-ES", "grid": "grid"}


def method_record(problem: TuningProblem, result: dict) -> dict:
    """gains.json's ``method``: what was asked, what ran and why, its seeds and sizes."""
    o = problem.optimizer
    record = {"requested": o["method"], "used": result["method"], "reason": result["reason"],
              "diagnostics_at_initial": result["probe"], "seed": o["seed"], **result["outcome"]}
    if result["method"] == "adam":
        record.update(steps=o["steps"], learning_rate=o["learning_rate"], gradient=o["gradient"])
    elif result["method"] == "grid":
        record.update(grid=problem.grid, rollouts=result["budget_sets"] * set_size(problem.train))
    else:
        record.update(population=o["population"], generations=o["generations"], step_size=o["step_size"],
                      rollouts_per_generation=o["population"] * set_size(problem.train), start=o["start"])
    return record


def run(problem: TuningProblem, out_dir: Path, resume: bool = False, progress: bool = True,
        bar: bool | None = None) -> dict:
    """Refine, run the random-search baseline, evaluate on held-out data, write the outputs.
    ``bar``: progress bars (True, False, or None: tabjax.report.progress.enabled decides)."""
    start = time.perf_counter()
    files.check_writable(out_dir)
    if not resume and (out_dir / STATE_FILE).exists():
        (out_dir / STATE_FILE).unlink()
    on = progress and report_progress.enabled(bar)
    result = optimise(problem, out_dir, resume, progress, on)
    theta, history, timing, budget_sets = result["theta"], result["history"], result["timing"], result["budget_sets"]
    from tabjax.studies import tune_rows, tune_select

    rs_theta, rs_loss, rs_curve = random_search(problem, budget_sets, progress, on, result["rows"])
    init, rows = initial_theta(problem), result["rows"]
    outcome = result["outcome"]
    z_refined = tune_rows.z_of(problem, physical_numpy(problem, theta))
    trained_better = not outcome.get("all_failed") and not outcome.get("kept_initial")
    selection = tune_select.decide(problem, rows, z_refined, trained_better)
    tuned_theta = theta if selection["keep"] == "tuned" else init
    if progress:
        print(f"{problem.name}: {selection['reason']}", file=sys.stderr, flush=True)
    evaluations, count, good = {}, set_size(problem.heldout), {}
    with report_progress.Progress(3 * count, desc=f"{problem.name}: held-out", enabled=on) as shown:
        for key, th in (("initial", init), ("refined", theta), ("random", rs_theta)):
            shown.begin(count, "held-out", f"{key} gains")
            m, status, terms = rows.candidates(tune_rows.z_of(problem, physical_numpy(problem, th))[None],
                                               problem.heldout)[0]
            evaluations[key] = summarise(problem, m, status, terms)
            good[key] = stats.meets_spec(status == 0, m, problem.spec) if problem.spec else None
            shown.end(count)
    evaluations["tuned"] = evaluations["refined" if selection["keep"] == "tuned" else "initial"]
    if problem.spec:  # the paired difference of the meets-spec rate on the held-out draws
        after = good["refined" if selection["keep"] == "tuned" else "initial"]
        gained, lost = int(np.sum(after & ~good["initial"])), int(np.sum(good["initial"] & ~after))
        evaluations["tuned_minus_initial"] = {**tune_select.paired_rate(good["initial"], after), "gained": gained,
                                              "lost": lost, "p_value": stats.mcnemar_exact(gained, lost)}
    train_success = {key: tune_rows.success_record(problem, *rows.candidates(
        tune_rows.z_of(problem, physical_numpy(problem, th))[None], problem.train)[0][:2])
        for key, th in (("initial", init), ("refined", theta))}
    as_list = lambda th: {k: np.asarray(v).tolist() for k, v in physical(problem, th).items()}
    gains_table = {"initial": as_list(init), "refined": as_list(theta), "random_search": as_list(rs_theta),
                   "tuned": as_list(tuned_theta)}
    result = {**result, "selection": selection, "train_success": train_success}
    wall = time.perf_counter() - start
    with files.staged_output(out_dir) as stage:
        files.write_json(stage / "gains.json", {**gains_table, "controller": problem.controller,
                                              "components": components.provenance(),
                                              "digest": problem.digest, "seed": problem.seed,
                                              "method": method_record(problem, result),
                                              "selection": selection, "train_success": train_success,
                                              "training_loss": {"initial": result["outcome"]["initial_loss"],
                                                                "refined": result["outcome"]["final_loss"],
                                                                "random_search": rs_loss},
                                              "heldout": evaluations})
        write_history(stage / "history.csv", history)
        files.write_text(stage / "report.md", report_markdown(problem, gains_table, evaluations, timing, budget_sets, wall,
                                                              result))
        figures.loss_curve(stage / "loss_curve.png", [r["loss"] for r in history], rs_curve, problem.name)
        figures.response_figure(stage / "response.png", f"{problem.name}: nominal response, initial vs refined gains",
                              {"initial": response(problem, init), "refined": response(problem, theta)})
    (out_dir / STATE_FILE).unlink(missing_ok=True)
    return {"gains": gains_table, "heldout": evaluations, "history": history, "timing": timing, "wall_s": wall,
            "method": result["method"], "reason": result["reason"], "outcome": result["outcome"],
            "selection": selection}


def main(argv=None):
    """Entry point of ``python -m tabjax.tune``."""
    parser = argparse.ArgumentParser(prog=cli.prog("tune"), description=__doc__.splitlines()[0])
    cli.add_definition(parser, "tuning problem", "results/tune/<NAME>", "seed of the training draws")
    parser.add_argument("--steps", type=int, default=None, metavar="N", help="optimizer steps (overrides the file)")
    parser.add_argument("--lr", type=float, default=None, metavar="X", help="learning rate (overrides the file)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run from its checkpoint")
    cli.add_progress(parser)
    args = parser.parse_args(argv)
    if args.list:
        print(reading.listing("tune"))
        return
    cli.check_definition_args(args, "tuning problem")
    if args.steps is not None and args.steps < 1:
        raise cli.UsageError(f"--steps: must be an integer >= 1, got {args.steps}")
    if args.lr is not None and not (math.isfinite(args.lr) and args.lr > 0):
        raise cli.UsageError(f"--lr: must be a positive number, got {args.lr}")
    quick = args.quick or cli.quick_from_env()
    problem = resolve(args.name, quick=quick, overrides=reading.parse_set(args.set), steps=args.steps,
                      lr=args.lr, seed=args.seed)
    if problem.optimizer["method"] in ("cmaes", "es"):  # before anything is written
        from tabjax.studies import tune_evolve

        tune_evolve._evosax()
    out_dir = Path(args.out or DEFAULT_OUT / problem.name)
    files.check_writable(out_dir)
    if args.resume and not (out_dir / STATE_FILE).exists():
        print(f"{out_dir}: no interrupted run to resume; starting from the beginning", file=sys.stderr)
    result = run(problem, out_dir, resume=args.resume, bar=args.progress)
    ev = result["heldout"]
    metric = problem.objective["metric"]
    mean = lambda key: (f"{ev[key]['metrics'][metric]['mean']:.4g}" if ev[key]["metrics"][metric]["mean"] is not None
                        else "none ok")
    if result["outcome"].get("all_failed"):
        print(f"{problem.name}: every member failed on the training set; the initial gains are kept", file=sys.stderr)
    kept = "the refined gains" if result["selection"]["keep"] == "tuned" else "the defaults"
    print(f"held-out {metric} ({METHOD_LABELS[result['method']]}): initial {mean('initial')}, refined "
          f"{mean('refined')}, random search {mean('random')}; kept {kept}; "
          f"wrote {out_dir}/gains.json, history.csv, report.md and figures in {result['wall_s']:.0f} s")


if __name__ == "__main__":
    sys.exit(cli.main_wrapper(main))
