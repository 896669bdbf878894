"""``python -m tabjax.tune NAME``: gain refinement by gradient through the differentiable loop.

``[optimizer] method``: ``adam`` (below), ``cmaes`` or ``es`` (derivative-free, evosax:
tabjax.studies._tune_evolve), or ``auto``, which picks Adam or CMA-ES from the gradient
diagnostics at the initial gains (tabjax.studies._tune_diagnostics).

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

import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

from tabjax import cli, _registry as registry
from tabjax.report import figures, stats
from tabjax._util import files
from tabjax._util import progress as report_progress
from tabjax.definitions._tune import TuningProblem, resolve  # noqa: F401  (the study's public names)
from tabjax._util.units import RAD_TO_DEG
from tabjax.report._tune_report import METHOD_LABELS, report_markdown, write_history  # noqa: F401
from tabjax.sim._loop import rollout
from tabjax.studies import _definition_command as definition_command, _tune_diagnostics as tune_diagnostics, _tune_evolve as tune_evolve, _tune_rows as tune_rows, _tune_select as tune_select
from tabjax.studies._tune_adam import diagnose, gradient_programs, optimizer, refine  # noqa: F401  (re-exported)
from tabjax.studies._tune_objective import (STATE_FILE, history_row, initial_theta, make_loss, member_terms,  # noqa: F401
                                           per_member, physical, physical_numpy, robust_loss, set_size,
                                           value_and_grad, with_gains)

DEFAULT_OUT = Path("results") / "tune"


def random_search(problem: TuningProblem, budget_sets: int, progress: bool = True, bar: bool = False, rows=None):
    """The best of ``budget_sets`` random gain sets (log-uniform factors of the initial gains in
    random_search.log_range), each evaluated on the whole training set: the same number of
    training-set rollouts as the gradient run. Returns (theta, best training loss, curve).
    ``bar``: a progress bar over the candidates instead of five lines. ``rows``: the
    tabjax.studies._tune_rows.Rows to run on (as many gain sets per call as it holds)."""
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


def summarise(problem: TuningProblem, m: dict, status: np.ndarray, terms: np.ndarray) -> dict:
    """Statistics of one gain set's rollouts over a set: per metric mean with a 95 % interval, p95,
    CVaR95; the valid rate (and with a [spec], the meets-spec rate) with its Wilson interval; and
    the objective."""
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


def response(problem: TuningProblem, theta: dict, record_points: int = 1500):
    """Trajectory of the nominal member (the definition's base plant and friction) [deg]."""
    cfg = dataclasses.replace(problem.cfg, checkpoint_every=0,
                              record_every=max(1, problem.cfg.n_steps // record_points))
    p = with_gains(problem, problem.params, {k: np.asarray(v) for k, v in physical(problem, theta).items()})
    tr = rollout(cfg, p).trajectory
    return {"t": np.asarray(tr.t), "alpha_deg": np.asarray(tr.alpha) * RAD_TO_DEG,
            "alpha_ref_deg": np.asarray(tr.alpha_ref) * RAD_TO_DEG,
            "error_deg": (np.asarray(tr.alpha_ref) - np.asarray(tr.alpha)) * RAD_TO_DEG}


def optimise(problem: TuningProblem, out_dir: Path, resume: bool = False, progress: bool = True,
             bar: bool = False) -> dict:
    """The problem's method (``optimizer.method``; ``auto`` decides from the gradient diagnostics
    at the initial gains). Returns {method, reason, probe, theta, history, timing, outcome,
    budget_sets}; outcome: the training losses of the initial and final gains, and whether every
    member failed. The final gains are never worse on the training loss than the initial ones."""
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
    ``bar``: progress bars (True, False, or None: tabjax._util.progress.enabled decides)."""
    start = time.perf_counter()
    files.check_writable(out_dir)
    if not resume and (out_dir / STATE_FILE).exists():
        (out_dir / STATE_FILE).unlink()
    on = progress and report_progress.enabled(bar)
    result = optimise(problem, out_dir, resume, progress, on)
    theta, history, timing, budget_sets = result["theta"], result["history"], result["timing"], result["budget_sets"]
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
                                              "components": registry.provenance(),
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
    parser = definition_command.parser("tune", "tuning problem", "results/tune/<NAME>", "seed of the training draws",
                                       __doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=None, metavar="N", help="optimizer steps (overrides the file)")
    parser.add_argument("--lr", type=float, default=None, metavar="X", help="learning rate (overrides the file)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run from its checkpoint")
    started = definition_command.start(parser, argv, "tune", "tuning problem")
    if started is None:
        return
    args = started.args
    if args.steps is not None and args.steps < 1:
        raise cli.UsageError(f"--steps: must be an integer >= 1, got {args.steps}")
    if args.lr is not None and not (math.isfinite(args.lr) and args.lr > 0):
        raise cli.UsageError(f"--lr: must be a positive number, got {args.lr}")
    problem = resolve(args.name, quick=started.quick, overrides=started.overrides, steps=args.steps,
                      lr=args.lr, seed=args.seed)
    if problem.optimizer["method"] in ("cmaes", "es"):  # before anything is written
        tune_evolve._evosax()
    out_dir = definition_command.output_directory(args.out, DEFAULT_OUT / problem.name)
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


if __name__ == "__main__":   # the same as `tabjax tune`: the process configured first
    sys.exit(cli.run_command("tune", sys.argv[1:]))
