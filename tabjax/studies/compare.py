"""``python -m tabjax.compare [NAME]``: an equal comparison of controllers.

Every controller in the definition (the paper's four, the literature's comparators, a user's) is
tuned by :mod:`tabjax.studies.tune` with the same objective, method, budget and training draws;
beside it runs the grid baseline (a log grid over the law's two most important gains,
``[grid]``) on the same draws. Each one's gains replace the defaults only if they beat them on a
validation set of their own by a paired test (tabjax.studies._tune_select); otherwise the
defaults are kept. The defaults, the grid's and the tuned gains are then evaluated on a held-out
set drawn from the same uncertainty set with another seed. One table per controller, and a
summary across them, give on the held-out draws:

- meets spec: a valid rollout (not diverged, inside the model, finite) within every bound of
  ``[spec]``, as a rate with its 95 % Wilson interval, and the paired differences (tuned -
  default, grid - default, tuned - grid) with a paired bootstrap interval and McNemar's p;
- ITAE [deg s^2]: median and p95;
- settling time [s]: median and p95;
- chattering: TV(u) = sum |mu_k - mu_{k-1}| [N] and its averaged power
  sum T (mu_k - mu_{k-1})^2 / sum T [N^2], medians;
- effort: int mu^2 dt [N^2 s], median.

The medians and p95 are over the valid rollouts, whose count each table gives: a metric of a
rollout that failed stopped at its failure. Writes ``summary.md``, ``<controller>.md``,
``compare.json`` and ``heldout.csv`` (every held-out rollout's metrics) into ``results/compare/``
(or ``--out DIR``). Each controller's tuning (gains.json with its tests, history.csv, grid.csv)
goes to ``tuning/<controller>/``. ``--resume`` reuses the tuning runs already written for this
definition. Every rollout of one controller (search, grid, validation, held-out) runs through one
compiled program (tabjax.studies._tune_rows).
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from tabjax import _registry as registry
from tabjax.definitions._compare import ComparisonStudy, resolve  # noqa: F401  (the study's public names)
from tabjax.report import stats
from tabjax._util import files
from tabjax._util import progress as report_progress
from tabjax.sim._metrics import STATUS_NAMES
from tabjax.report import _compare_report as compare_report
from tabjax.studies import _definition_command as definition_command, tune, _tune_evolve as tune_evolve, _tune_rows as tune_rows, _tune_select as tune_select

DEFAULT_OUT = Path("results") / "compare"
REPORTED = ("itae", "settling_time_s", "overshoot_deg", "final_error_deg", "tv_u", "chattering_power", "effort")
CSV_METRICS = REPORTED + ("iae", "max_abs_u")


def successes(metrics: dict, status: np.ndarray, spec: dict) -> np.ndarray:
    """Per rollout: valid and within every bound of ``spec`` (:func:`tabjax.report.stats.meets_spec`,
    what a sweep's report counts as meeting its ``[spec]`` too)."""
    return stats.meets_spec(np.asarray(status) == 0, metrics, spec)


def _quantile(values: np.ndarray, q: float):
    return float(np.quantile(values, q)) if values.size else None


def table_row(metrics: dict, status: np.ndarray, spec: dict) -> dict:
    """The held-out statistics of one gain set (see the module docstring)."""
    valid = status == 0
    good = successes(metrics, status, spec)
    n = int(status.size)
    row = {"rollouts": n, "valid": int(valid.sum()), "success": int(good.sum()),
           "success_rate": float(good.mean()) if n else None,
           "success_ci95": list(stats.wilson_interval(int(good.sum()), n)),
           "failed": {STATUS_NAMES[k]: int((status == k).sum()) for k in range(1, len(STATUS_NAMES)) if (status == k).any()}}
    for name in REPORTED:
        if name in metrics:
            v = metrics[name][valid]
            row[name] = {"median": _quantile(v, 0.5), "p95": _quantile(v, 0.95)}
    return row


def _reuse(path: Path, problem) -> dict | None:
    """The record of an earlier tuning run of this very problem (same digest), if written."""
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return saved if saved.get("digest") == problem.digest and "z" in saved else None


def _tune(problem, out_dir: Path, progress: bool, bar: bool = False) -> tuple[dict, object]:
    """One controller's tuning: the definition's method (tabjax.tune's optimise), the grid
    baseline over its two most important gains (from the method's own start, or run here), and
    each one's keep-the-defaults test on the validation draws. Writes ``out_dir`` (gains.json,
    history.csv, grid.csv); returns (the record, the Rows program it ran on)."""
    result = tune.optimise(problem, out_dir, progress=progress, bar=bar)
    rows, outcome = result["rows"], result["outcome"]
    z_search = tune_rows.z_of(problem, tune.physical_numpy(problem, result["theta"]))
    if "grid" in outcome:
        grid_outcome, grid_history = outcome["grid"], [r for r in result["history"] if r.get("stage") == "grid"]
    else:
        _, grid_history, grid_outcome = tune_evolve.grid(problem, rows, progress, bar)
    z_grid = np.asarray(grid_outcome["z"], float)
    zero = np.zeros_like(z_search)
    default, searched, gridded = rows.candidates(np.stack([zero, z_search, z_grid]), problem.validation)
    better = lambda o: not o.get("all_failed") and not o.get("kept_initial")
    selection = tune_select.decide(problem, rows, z_search, better(outcome), (default, searched))
    grid_selection = tune_select.decide(problem, rows, z_grid, better(grid_outcome), (default, gridded))
    z = {"default": zero, "search": z_search, "grid_search": z_grid,
         "tuned": z_search if selection["keep"] == "tuned" else zero,
         "grid": z_grid if grid_selection["keep"] == "tuned" else zero}
    gains = {k: {leaf: np.asarray(v).tolist() for leaf, v in tune.physical_numpy(problem, tune_rows.theta_of(problem, zk)).items()}
             for k, zk in z.items()}
    record = {"controller": problem.controller, "digest": problem.digest, "seed": problem.seed,
              "method": tune.method_record(problem, result), "gains": gains, "z": {k: v.tolist() for k, v in z.items()},
              "training_loss": {"default": outcome.get("initial_loss"), "search": outcome.get("final_loss"),
                                "grid": grid_outcome.get("final_loss")},
              "selection": selection, "grid_selection": grid_selection,
              "budget": {"search_gain_sets": result["budget_sets"] - (len(grid_history) if "grid" in outcome else 0),
                         "grid_gain_sets": grid_outcome["gain_sets"], "train_draws": tune.set_size(problem.train),
                         "validation_draws": tune.set_size(problem.validation), "rows_per_call": rows.size},
              "timing": result["timing"], "components": registry.provenance()}
    with files.staged_output(out_dir) as stage:
        files.write_json(stage / "gains.json", record)
        search_history = [r for r in result["history"] if r.get("stage") != "grid"]
        if search_history:
            tune.write_history(stage / "history.csv", search_history)
        tune.write_history(stage / "grid.csv", grid_history)
    (out_dir / tune.STATE_FILE).unlink(missing_ok=True)
    return record, rows


LABELS = ("default", "grid", "tuned")


def _differences(good: dict) -> dict:
    """Paired differences of the meets-spec rate on the held-out draws, with McNemar's p."""
    out = {}
    for a, b in (("default", "tuned"), ("default", "grid"), ("grid", "tuned")):
        x, y = good[a], good[b]
        out[f"{b}-{a}"] = {**tune_select.paired_rate(x, y), "gained": int(np.count_nonzero(y & ~x)),
                           "lost": int(np.count_nonzero(x & ~y)),
                           "p_value": stats.mcnemar_exact(int(np.count_nonzero(y & ~x)), int(np.count_nonzero(x & ~y)))}
    return out


def run(study: ComparisonStudy, out_dir: Path, resume: bool = False, progress: bool = True,
        bar: bool | None = None) -> dict:
    """Tune every controller, evaluate on the held-out set, write the tables; returns them.
    ``bar``: progress bars (True, False, or None: tabjax._util.progress.enabled decides) over the
    controllers, each one's tuning and its held-out rollouts, instead of a line per controller."""
    start = time.perf_counter()
    files.check_writable(out_dir)
    out_dir = Path(out_dir)
    on = progress and report_progress.enabled(bar)
    lines = report_progress.Lines(len(study.controllers), "compare ") if progress and not on else None
    meter = report_progress.Progress(len(study.controllers), unit="controller", desc="compare", enabled=on)
    results, csv_rows = {}, []
    coordinate_names = list(next(iter(study.problems.values())).heldout_coords)
    with meter:
        for controller in study.controllers:
            problem = study.problems[controller]
            tuning = out_dir / "tuning" / controller
            saved = _reuse(tuning / "gains.json", problem) if resume else None
            t0 = time.perf_counter()
            if saved is None:
                meter.begin(1.0, "tuning", f"{controller}: tuning")
                record, rows = _tune(problem, tuning, progress, on)
            else:
                record = saved
                rows = tune_rows.Rows(problem, record["budget"]["rows_per_call"])
            tuning_s = time.perf_counter() - t0
            coords = problem.heldout_coords
            meter.begin(1.0, "held-out", f"{controller}: held-out")
            evaluated = rows.candidates(np.asarray([record["z"][k] for k in LABELS], float), problem.heldout)
            table, good = {}, {}
            for label, (metrics, status, _) in zip(LABELS, evaluated):
                table[label] = table_row(metrics, status, study.spec)
                good[label] = successes(metrics, status, study.spec)
                table[label]["groups"] = {g: {_cell(v): [int(good[label][_same(coords[g], v)].sum()),
                                                         int(_same(coords[g], v).sum())]
                                              for v in _values(coords[g])} for g in study.groups}
                for i in range(status.size):
                    csv_rows.append([controller, label, i, STATUS_NAMES[int(status[i])], int(good[label][i])]
                                    + [_number(metrics[m][i]) if m in metrics else "" for m in CSV_METRICS]
                                    + [_cell(coords[name][i]) for name in coordinate_names])
            results[controller] = {"leaves": problem.leaves, "gains": {k: record["gains"][k] for k in LABELS},
                                   "searched_gains": {"search": record["gains"]["search"],
                                                      "grid": record["gains"]["grid_search"]},
                                   "grid_leaves": problem.grid["leaves"], "method": record["method"],
                                   "selection": record["selection"], "grid_selection": record["grid_selection"],
                                   "training_loss": record["training_loss"], "budget": record["budget"],
                                   "heldout": table, "differences": _differences(good),
                                   "tuning_s": tuning_s, "reused": saved is not None,
                                   "settings": {"control_period_s": float(problem.params.timing.control_period_s),
                                                "loop": problem.cfg.loop, "n_steps": problem.cfg.n_steps,
                                                "dtype": problem.cfg.dtype}}
            tuned = table["tuned"]
            text = (f"{controller}: tuned success {tuned['success']}/{tuned['rollouts']}, grid "
                    f"{table['grid']['success']}/{tuned['rollouts']}, default "
                    f"{table['default']['success']}/{tuned['rollouts']}")
            if lines:
                lines.step(text)
            elif on:
                meter.write(text)
            meter.end(1)
    first = next(iter(study.problems.values()))
    payload = {"name": study.name, "source": study.source, "digest": study.digest, "seed": study.seed,
               "quick": study.quick, "set": study.set_name, "spec": study.spec, "groups": study.groups,
               "objective": first.objective, "optimizer": first.optimizer, "grid": {k: v for k, v in first.grid.items() if k != "leaves"},
               "train_count": tune.set_size(first.train), "validation_count": tune.set_size(first.validation),
               "heldout_count": tune.set_size(first.heldout),
               "heldout_seed": int(study.definition.get("heldout", {}).get("seed", study.seed + 1000)),
               "validation_seed": int(study.definition.get("validation", {}).get("seed", study.seed + 2000)),
               "final_time_s": float(first.params.timing.final_time_s),
               "components": registry.provenance(), "controllers": results,
               "wall_s": time.perf_counter() - start}
    with files.staged_output(out_dir) as stage:
        files.write_json(stage / "compare.json", payload)
        header = ["controller", "gains", "index", "status", "success", *CSV_METRICS, *coordinate_names]
        files.write_text(stage / "heldout.csv", "\n".join(",".join(map(str, r)) for r in [header] + csv_rows) + "\n")
        files.write_text(stage / "summary.md", compare_report.summary_markdown(payload))
        for controller in study.controllers:
            files.write_text(stage / f"{controller}.md", compare_report.controller_markdown(payload, controller))
    return payload


def _values(column) -> list:
    """The distinct values of a held-out coordinate, in order."""
    column = np.asarray(column)
    return sorted(set(column.tolist()), key=lambda v: (isinstance(v, str), v))


def _same(column, value) -> np.ndarray:
    return np.asarray([c == value for c in np.asarray(column).tolist()])


def _number(value) -> str:
    """A metric as a CSV cell: empty where a failed rollout never reached it (NaN)."""
    return "" if math.isnan(float(value)) else format(float(value), ".9g")


def _cell(value) -> str:
    """A held-out draw's coordinate as a CSV cell (numbers to 17 digits, names as they are)."""
    value = np.asarray(value)
    if value.dtype.kind in "fc":
        return format(float(value), ".17g")
    if value.dtype.kind in "iub":
        return str(int(value))
    return str(value.item() if value.ndim == 0 else value.tolist()).replace(",", ";")


def main(argv=None):
    """Entry point of ``python -m tabjax.compare``."""
    parser = definition_command.parser("compare", "comparison", "results/compare", "seed of the training draws",
                                       __doc__.splitlines()[0])
    parser.add_argument("--resume", action="store_true", help="reuse the tuning runs already written for this definition")
    started = definition_command.start(parser, argv, "compare", "comparison", default_name="hardware")
    if started is None:
        return
    args = started.args
    study = resolve(args.name, quick=started.quick, overrides=started.overrides, seed=args.seed)
    out_dir = Path(args.out or DEFAULT_OUT)
    payload = run(study, out_dir, resume=args.resume, bar=args.progress)
    print(f"wrote {out_dir}/summary.md, compare.json, heldout.csv and {len(study.controllers)} controller tables "
          f"in {payload['wall_s']:.0f} s")
