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
  Settling time is climbed through its smooth surrogate (tabjax.sim._metrics); every ranking uses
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

import dataclasses
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tabjax import cli, _registry as registry
from tabjax.report import figures
from tabjax._util import files
from tabjax._util import progress as report_progress
from tabjax.definitions._worst import (  # noqa: F401  (the study's public names)
    BoxAxis, FunctionSpace, WorstCaseStudy, WorstCaseProblem, UncertaintySet, resolve,
)
from tabjax.definitions._worst import SURROGATE
from tabjax.report._worst_report import report_markdown, sensitivity_rows  # noqa: F401  (re-exported)
from tabjax.sim import _batch as batch
from tabjax.sim._loop import rollout
from tabjax._util.units import RAD_TO_DEG
from tabjax.sim._loop import STATUS_CODES
from tabjax.studies import _definition_command as definition_command

DEFAULT_OUT = Path("results") / "worst"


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


def _member_fn(plan: WorstCaseStudy, problem: WorstCaseProblem):
    """x (one member) -> (metrics, status) of its rollout."""
    uset = plan.uset

    def one(x):
        params = uset.apply(problem.params, uset.physical(x))
        r = rollout(problem.cfg, params)
        return r.metrics, r.status

    return one


def _members(fn):
    """``fn`` of one member, over a batch of members (tabjax.sim._batch: vmapped, blocked)."""
    run = batch.batch(lambda _, member: fn(member))
    return lambda members: run((), members)


def _rank(metric_values, status) -> np.ndarray:
    """Indices from worst to best: failures first, then by decreasing metric."""
    failed = np.asarray(status) != 0
    v = np.where(np.isfinite(metric_values), metric_values, np.inf)
    return np.lexsort((-v, ~failed))


def search_worst(plan: WorstCaseStudy, problem: WorstCaseProblem, progress: bool = True, bar: bool = False) -> dict:
    """Projected gradient ascent from ``starts`` members (the nominal point and random draws).
    ``bar``: a progress bar over the evaluations (tabjax._util.progress) instead of a line each."""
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
    shown = report_progress.Progress(plan.steps + 1, unit="step", desc=f"{plan.name}/{problem.controller}: search",
                                     enabled=bar)

    def show(step, values, alive):
        text = f"max {objective} {np.nanmax(values):.5g}, {int((~alive).sum())} failed"
        if shown.on:
            shown.set_postfix_str(text)
            shown.end(1)
            if step < plan.steps:
                shown.begin(1.0, "step", "this step")
        elif progress:
            print(f"[{step + 1}/{plan.steps + 1}] {plan.name}/{problem.controller} search: {text}  "
                  f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)

    with shown:
        shown.begin(1.0, "first", "first step (compiles)")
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


def monte_carlo_worst(plan: WorstCaseStudy, problem: WorstCaseProblem, budget: int, chunk: int = 256,
                      bar: bool = False) -> dict:
    """The worst of ``budget`` Monte Carlo draws from the same set (``bar``: a progress bar)."""
    run = jax.jit(_members(_member_fn(plan, problem)))
    x = plan.uset.sample(np.random.default_rng([plan.seed, 2]), budget)
    t0 = time.perf_counter()
    metrics, status = [], []
    shown = report_progress.Progress(budget, desc=f"{plan.name}/{problem.controller}: Monte Carlo", enabled=bar)
    with shown:
        for i in range(0, budget, chunk):
            part = {k: jnp.asarray(v[i:i + chunk], problem.cfg.dtype) for k, v in x.items()}
            n = len(part["u"])
            if n < chunk and budget > chunk:  # one compiled size: pad the last chunk
                part = {k: jnp.concatenate([v, jnp.repeat(v[-1:], chunk - n, axis=0)]) for k, v in part.items()}
            shown.begin(len(part["u"]), "chunk", f"rollouts {i}-{i + n - 1}")
            m, s = run(part)
            metrics.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[:n], m))
            status.append(np.asarray(s)[:n])
            shown.end(n)
    metrics = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *metrics)
    status = np.concatenate(status)
    order = _rank(np.asarray(metrics[plan.metric], float), status)
    true = np.asarray(metrics[plan.metric], float)
    return {"x": x, "metrics": metrics, "status": status, "order": order, "rollouts": budget,
            "wall_s": time.perf_counter() - t0,
            "running_worst": _running_worst(np.where(status != 0, np.inf, true), status != 0)}


def resimulate(plan: WorstCaseStudy, problem: WorstCaseProblem, x) -> dict:
    """The member re-simulated by the plain rollout at float64 and checked against the spec."""

    x = {k: np.asarray(v, float) for k, v in x.items()}
    params = plan.uset.apply(problem.params64, plan.uset.physical(x))
    r = rollout(problem.cfg64, params)
    metrics = {k: float(v) for k, v in r.metrics.items()}
    status = int(r.status)
    broken = [] if status == 0 else [f"invalid rollout ({[k for k, v in STATUS_CODES.items() if v == status][0]})"]
    for name, bound in problem.spec.items():
        if name in metrics and not metrics[name] <= bound and not (status and math.isnan(metrics[name])):
            broken.append(f"{name} = {metrics[name]:.4g} > {bound:g}")
    return {"metrics": metrics, "status": status, "breaks_spec": bool(broken), "broken": broken}


# ----------------------------------------------------------------------------- sensitivities

def sensitivities(plan: WorstCaseStudy, problem: WorstCaseProblem, bar: bool = False) -> dict:
    """d metric / d parameter (reverse mode) at the nominal point and over ``count`` Monte Carlo
    members; elasticities and half-range-normalised sensitivities (``bar``: a progress bar over
    the one batched call: its elapsed time)."""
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
    with report_progress.Progress(len(vectors), desc=f"{plan.name}/{problem.controller}: sensitivities",
                                  enabled=bar) as shown:
        J, M, status = (np.asarray(a, float) for a in run(jnp.asarray(vectors, problem.cfg.dtype)))
        shown.update(len(vectors))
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


def _member(plan: WorstCaseStudy, x, metrics: dict, status: int) -> dict:
    return {"coordinates": plan.uset.coordinates(x), "u": np.asarray(x["u"], float).tolist(),
            "z": np.asarray(x["z"], float).tolist(), "status": int(status),
            "metrics": {k: float(v) for k, v in metrics.items()}}


def _response(plan: WorstCaseStudy, problem: WorstCaseProblem, x, points: int = 1500) -> dict:
    cfg = dataclasses.replace(problem.cfg64, record_every=max(1, problem.cfg64.n_steps // points))
    params = plan.uset.apply(problem.params64, plan.uset.physical({k: np.asarray(v, float) for k, v in x.items()}))
    tr = rollout(cfg, params).trajectory
    return {"t": np.asarray(tr.t), "alpha_deg": np.asarray(tr.alpha) * RAD_TO_DEG, "alpha_ref_deg": np.asarray(tr.alpha_ref) * RAD_TO_DEG,
            "error_deg": (np.asarray(tr.alpha_ref) - np.asarray(tr.alpha)) * RAD_TO_DEG}


def study(plan: WorstCaseStudy, problem: WorstCaseProblem, progress: bool = True, bar: bool | None = None) -> dict:
    """Search, the Monte Carlo comparison at the same budget, the spec checks and sensitivities.
    ``bar``: progress bars (True, False, or None: tabjax._util.progress.enabled decides)."""
    on = progress and report_progress.enabled(bar)
    s = search_worst(plan, problem, progress, on)
    pick = lambda tree, i, k: {key: np.asarray(v)[i, k] for key, v in tree.items()}
    members = [_member(plan, pick(s["iterates"], i, k), pick(s["metrics"], i, k), s["status"][i, k])
               for i, k in s["members"]]
    for (i, k), m in zip(s["members"], members):
        m["start"], m["step"] = k, i
    mc = monte_carlo_worst(plan, problem, s["rollouts"], bar=on)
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
    sens = sensitivities(plan, problem, on) if plan.sensitivity_metrics else None
    return {"controller": problem.controller, "spec": problem.spec, "nominal": {"coordinates": plan.uset.coordinates(nominal_x),
                                                                                **nominal},
            "search": {"worst": members[0], "per_start": members, "rollouts": s["rollouts"], "wall_s": s["wall_s"],
                       "running_worst": s["running_worst"], "starts": plan.starts, "steps": plan.steps},
            "monte_carlo": {"worst": mc_worst, "rollouts": mc["rollouts"], "wall_s": mc["wall_s"],
                            "failed": int((mc["status"] != 0).sum()), "running_worst": mc["running_worst"]},
            "sensitivity": sens, "_responses": {"nominal": _response(plan, problem, nominal_x),
                                                "worst": _response(plan, problem, worst_x)}}


def run(plan: WorstCaseStudy, out_dir: Path, progress: bool = True, bar: bool | None = None) -> dict:
    """Every controller's study; writes worst.json, sensitivities.csv, report.md and figures
    (``bar``: progress bars, see :func:`study`)."""
    start = time.perf_counter()
    files.check_writable(out_dir)
    results = [study(plan, problem, progress, bar) for problem in plan.problems]
    wall = time.perf_counter() - start
    rows = [row for r in results if r["sensitivity"] for row in sensitivity_rows(r["controller"], r["sensitivity"])]
    manifest = {"name": plan.name, "source": plan.source, "digest": plan.digest, "seed": plan.seed, "quick": plan.quick,
                "metric": plan.metric, "starts": plan.starts, "steps": plan.steps, "learning_rate": plan.learning_rate,
                "set": {"axes": [dataclasses.asdict(ax) for ax in plan.uset.axes],
                        "function": dataclasses.asdict(plan.uset.function) if plan.uset.function else None},
                "wall_s": wall, "components": registry.provenance()}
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
        figures.worst_responses(stage / "worst_response.png", plan.name, plan.metric,
                              {r["controller"]: r["_responses"] for r in results})
        figures.search_vs_monte_carlo(stage / "search_vs_monte_carlo.png", plan.metric,
                                    {r["controller"]: (r["search"]["running_worst"], r["search"]["starts"],
                                                       r["monte_carlo"]["running_worst"]) for r in results})
        if rows:
            figures.sensitivity_ranking(stage / "sensitivity_ranking.png", plan.sensitivity_metrics[0], rows)
    return {"results": results, "wall_s": wall}


def main(argv=None):
    """Entry point of ``python -m tabjax.worst``."""
    kind = "uncertainty set"
    started = definition_command.start(definition_command.parser(
        "worst", kind, "results/worst/<NAME>", "seed of the starts and Monte Carlo draws", __doc__.splitlines()[0]),
        argv, "worst", kind)
    if started is None:
        return
    args = started.args
    plan = resolve(args.name, quick=started.quick, overrides=started.overrides, seed=args.seed)
    out_dir = definition_command.output_directory(args.out, DEFAULT_OUT / plan.name)
    result = run(plan, out_dir, bar=args.progress)
    for r in result["results"]:
        sw, mw = r["search"]["worst"], r["monte_carlo"]["worst"]
        print(f"{r['controller']}: worst {plan.metric} by search {sw['float64']['metrics'][plan.metric]:.4g}"
              f"{' (breaks the spec)' if sw['float64']['breaks_spec'] else ''}, by Monte Carlo "
              f"{mw['float64']['metrics'][plan.metric]:.4g} (same {r['search']['rollouts']} rollouts)")
    print(f"wrote {out_dir}/worst.json, sensitivities.csv, report.md and figures in {result['wall_s']:.0f} s")


if __name__ == "__main__":   # the same as `tabjax worst`: the process configured first
    sys.exit(cli.run_command("worst", sys.argv[1:]))
