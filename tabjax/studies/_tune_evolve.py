"""Derivative-free refinement for ``tabjax tune``: CMA-ES and OpenAI-ES (antithetic Gaussian
smoothing) from evosax, each generation's population x training draws run as one vmapped batch
of the rollout runner (one compiled program; new generations reuse it).

Search coordinates: z with theta = theta_0 + scale * z, theta the tuner's own coordinates (log of
a positive gain, a fuzzy centre as it is), scale 1 for log leaves and the centres' spread for the
centres, so that one step size means the same for every leaf; z = 0 is the definition's gains,
member 0 of the first generation. A member's fitness is the training loss Adam minimises
(tabjax.studies._tune_objective.robust_loss of its draws); a member whose every draw failed, or whose loss
is not finite, ranks after every other and can never be the result. The result is the best
member seen over all generations, so never worse on the training loss than the initial gains.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tabjax import cli
from tabjax._util import files
from tabjax._util import progress as report_progress
from tabjax.studies import _tune_objective as tune_objective, _tune_rows as tune_rows

NAMES = {"cmaes": "CMA-ES", "es": "OpenAI-ES", "grid": "grid"}
coordinates = tune_rows.coordinates


def _evosax():
    try:
        from evosax import algorithms
    except ImportError:
        raise cli.UsageError("optimizer.method: the derivative-free methods need evosax; "
                             "install the tune extra: pip install 'tabjax[tune]'") from None
    return algorithms


def population_program(problem, population: int):
    """z (population x scalars) -> (loss, failed, ok draws) per member: the members' gains and
    the training draws as one batch of population x draws rollouts (tabjax.studies._tune_rows)."""
    rows = tune_rows.Rows(problem, population * tune_objective.set_size(problem.train))
    return lambda z: rows.losses(z, problem.train)


def _ranked(loss, failed):
    """Fitness as evosax ranks it: a failed member after every other (its order kept)."""
    finite = np.where(np.isfinite(loss), loss, 0.0)
    offset = 1e6 * (1.0 + float(np.max(np.abs(finite))))
    return np.where(failed, offset + np.where(np.isfinite(loss), np.abs(loss), offset), loss)


def algorithm(problem, n: int):
    """(evosax algorithm, its params) of the problem's method."""
    ea = _evosax()
    o = problem.optimizer
    solution = jnp.zeros(n)
    if o["method"] == "cmaes":
        algo = ea.CMA_ES(population_size=o["population"], solution=solution)
        return algo, algo.default_params.replace(std_init=jnp.asarray(o["step_size"]))
    algo = ea.Open_ES(population_size=o["population"], solution=solution, use_antithetic_sampling=True,
                      optimizer=optax.adam(o["learning_rate"]), std_schedule=optax.constant_schedule(o["step_size"]))
    return algo, algo.default_params


def _save(path: Path, problem, generation: int, state, best: dict, history: list) -> None:
    arrays = {f"state_{i}": np.asarray(x) for i, x in enumerate(jax.tree_util.tree_leaves(state))}
    arrays.update(step=np.asarray(generation), digest=np.asarray(problem.digest), best_z=np.asarray(best["z"]),
                  best=np.asarray(json.dumps({k: v for k, v in best.items() if k != "z"})),
                  history=np.asarray(json.dumps(history)))
    files.write_npz(path, arrays)


def _load(path: Path, problem, template):
    data = np.load(path)
    if str(data["digest"]) != problem.digest or "state_0" not in data:
        raise cli.UsageError(f"{path.parent}: holds the state of a different definition of {problem.name!r}; "
                             "rerun without --resume to start over")
    treedef = jax.tree_util.tree_structure(template)
    state = jax.tree_util.tree_unflatten(treedef, [np.asarray(data[f"state_{i}"]) for i in range(treedef.num_leaves)])
    best = {**json.loads(str(data["best"])), "z": np.asarray(data["best_z"])}
    return int(data["step"]), state, best, json.loads(str(data["history"]))


def grid_points(problem) -> np.ndarray:
    """The grid baseline's gain sets as search coordinates: the defaults (z = 0) first, then
    ``points`` x ``points`` log-spaced factors 10^[-decades, decades] of the grid's leaves (every
    other tuned leaf at its default)."""
    theta0, _, unflatten = coordinates(problem)
    g = problem.grid
    offsets = np.linspace(-1.0, 1.0, g["points"]) * g["decades"] * np.log(10.0)
    columns = [unflatten(np.arange(theta0.size, dtype=float))[leaf].astype(int).ravel() for leaf in g["leaves"]]
    mesh = np.meshgrid(*([offsets] * len(columns)), indexing="ij")
    zs = np.zeros((mesh[0].size, theta0.size))
    for cols, values in zip(columns, mesh):
        zs[:, cols] = values.ravel()[:, None]
    return np.vstack([np.zeros(theta0.size), zs])


def grid(problem, rows, progress: bool = True, bar: bool = False):
    """The grid baseline on the training set. Returns (z of the best, history, outcome)."""
    zs = grid_points(problem)
    chunk = max(1, rows.size // tune_objective.set_size(problem.train))
    loss, failed = np.empty(len(zs)), np.empty(len(zs), bool)
    shown = report_progress.Progress(len(zs), unit="gain set", desc=f"{problem.name}: grid", enabled=bar)
    history = []
    with shown:
        for start in range(0, len(zs), chunk):
            part = slice(start, min(start + chunk, len(zs)))
            shown.begin(float(part.stop - part.start), "gain set", "these gain sets")
            loss[part], failed[part], _ = rows.losses(zs[part], problem.train)
            shown.end(part.stop - part.start)
            if progress and not shown.on:
                print(f"{problem.name} grid: {part.stop}/{len(zs)} gain sets", file=sys.stderr, flush=True)
    for k, z in enumerate(zs):
        row = tune_objective.history_row(problem, k, float(loss[k]), math.nan, tune_rows.theta_of(problem, z))
        del row["grad_norm"]
        row["failed"] = bool(failed[k])
        history.append(row)
    usable = np.flatnonzero(~failed)
    best = int(usable[np.argmin(loss[usable])]) if usable.size else 0
    outcome = {"initial_loss": float(loss[0]) if not failed[0] else None,
               "final_loss": float(loss[best]) if usable.size else None, "all_failed": not usable.size,
               "kept_initial": best == 0, "best_index": best, "gain_sets": len(zs), "z": zs[best].tolist()}
    return zs[best], history, outcome


def evolve(problem, out_dir: Path, resume: bool = False, progress: bool = True, bar: bool = False, start_z=None,
           rows=None):
    """The problem's derivative-free method over ``generations``; checkpoints after every
    generation (``--resume`` continues to the same result). ``start_z``: the search's initial
    mean (the grid's best with ``optimizer.start = "grid"``; default the definition's gains),
    a member of the first generation beside the defaults. ``rows``: the tune_rows.Rows to run on.
    Returns (theta, history, timing, outcome): outcome holds the initial and best training
    losses and whether every member failed."""
    o = problem.optimizer
    theta0, scale, unflatten = coordinates(problem)
    start_z = np.zeros(theta0.size) if start_z is None else np.asarray(start_z, float)
    algo, params = algorithm(problem, theta0.size)
    key = jax.random.PRNGKey(o["seed"])
    state = algo.init(key, jnp.asarray(start_z), params)
    best = {"z": np.zeros(theta0.size), "loss": None, "failed": True, "generation": 0, "initial_loss": None,
            "initial_failed": True}
    history, start = [], 0
    state_path = out_dir / tune_objective.STATE_FILE
    if resume and state_path.exists():
        start, state, best, history = _load(state_path, problem, state)
    rows = rows or tune_rows.Rows(problem, o["population"] * tune_objective.set_size(problem.train))
    with report_progress.Progress(1, unit="program", desc=f"{problem.name}: compiling", enabled=bar, leave=False):
        rows.prepare(problem.train)
    # the run's one program: compiled here, or already by the grid that ran first on the same rows
    timing = {"compile_s": rows.compile_s, "step_s": [], "peak_memory_mb": rows.peak_memory_mb}
    generations, name = o["generations"], NAMES[o["method"]]
    shown = report_progress.Progress(generations, unit="generation", desc=f"{problem.name}: {name}", enabled=bar,
                                     initial=start)
    with shown:
        for g in range(start, generations):
            t = time.perf_counter()
            shown.begin(1.0, "generation", "this generation")
            k_ask, k_tell = jax.random.split(jax.random.fold_in(key, g))
            z, state = algo.ask(k_ask, state, params)
            z = np.array(z, dtype=float)
            if g == 0:  # the definition's gains (and the start) are members of the first generation
                z[0] = 0.0
                if np.any(start_z) and len(z) > 1:
                    z[1] = start_z
            z = np.where(np.isfinite(z), z, 0.0)
            loss, failed, ok = rows.losses(z, problem.train)
            if g == 0:
                best.update(initial_loss=float(loss[0]) if math.isfinite(loss[0]) else None,
                            initial_failed=bool(failed[0]), loss=float(loss[0]) if math.isfinite(loss[0]) else None,
                            failed=bool(failed[0]))
            usable = np.flatnonzero(~failed)
            if usable.size:
                i = int(usable[np.argmin(loss[usable])])
                if best["failed"] or loss[i] < best["loss"]:
                    best.update(z=z[i].copy(), loss=float(loss[i]), failed=False, generation=g)
            state, _ = algo.tell(k_tell, jnp.asarray(z), jnp.asarray(_ranked(loss, failed)), state, params)
            theta = {k: np.asarray(v) for k, v in unflatten(theta0 + scale * best["z"]).items()}
            row = tune_objective.history_row(problem, g, best["loss"] if best["loss"] is not None else math.nan, math.nan, theta)
            del row["grad_norm"]
            good = loss[~failed]
            row.update(generation_best=float(np.min(good)) if good.size else math.nan,
                       generation_median=float(np.median(good)) if good.size else math.nan,
                       failed_members=int(np.count_nonzero(failed)), step_size=float(np.mean(np.asarray(state.std))))
            history.append(row)
            out_dir.mkdir(parents=True, exist_ok=True)
            _save(state_path, problem, g + 1, state, best, history)
            timing["step_s"].append(time.perf_counter() - t)
            text = (f"best loss {best['loss']:.5g}" if best["loss"] is not None else "no member succeeded") + \
                   (f", {row['failed_members']} of {o['population']} failed" if row["failed_members"] else "")
            shown.finish_step(text, f"[{g + 1}/{generations}] {problem.name} {name}: {text}  ({timing['step_s'][-1]:.1f} s)"
                              if progress else None)
    z = best["z"] if not best["failed"] else np.zeros(theta0.size)
    theta = {k: np.asarray(v) for k, v in unflatten(theta0 + scale * z).items()}
    outcome = {"initial_loss": best["initial_loss"], "final_loss": best["loss"] if not best["failed"] else best["initial_loss"],
               "all_failed": bool(best["failed"]), "best_generation": int(best["generation"]),
               "kept_initial": bool(best["failed"] or not np.any(best["z"]))}
    return theta, history, timing, outcome
