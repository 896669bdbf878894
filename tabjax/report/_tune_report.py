"""``tabjax tune``'s outputs as text: ``report.md`` (what was tuned, the method and why, the
selection on the validation draws, the held-out table with intervals, the costs) and
``history.csv``. Every number is one the run computed (tabjax.studies.tune)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from tabjax.definitions._tune import TuningProblem
from tabjax._util import files

METHOD_LABELS = {"adam": "Adam (gradient)", "cmaes": "CMA-ES", "es": "OpenAI-ES", "grid": "log grid"}
SHORT_LABELS = {"adam": "gradient", "cmaes": "CMA-ES", "es": "OpenAI-ES", "grid": "grid"}


def _draws(coords: dict) -> int:
    """The draws of a set, from its coordinates (one column per axis)."""
    return len(next(iter(coords.values()))) if coords else 1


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
                  f"Validation set: {_draws(problem.validation_coords)} draws of their own (another seed). "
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
        cost = [f"- {budget_sets} gain sets x {_draws(problem.train_coords)} training draws, in batches of "
                f"{result['rows'].size} rollouts, {mean_s:.2f} s, compile {timing['compile_s']:.1f} s, wall {wall_s:.0f} s;"]
    elif used == "adam":
        cost = [f"- {o['steps']} Adam steps, {mean_s:.2f} s per step (value and gradient over the training set), "
                f"compile {timing['compile_s']:.1f} s, wall {wall_s:.0f} s;",
                f"- peak memory of the compiled gradient program: {timing['peak_memory_mb']:.3g} MB "
                f"({_gradient_words(problem)});"]
    else:
        cost = [f"- {o['generations']} generations of {o['population']} members x {_draws(problem.train_coords)} training "
                f"draws = {o['population'] * _draws(problem.train_coords)} rollouts per generation (one batch), "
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
                f"bound, temperature {o['temperature']:g}, tabjax/studies/_tune_objective.py)")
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
