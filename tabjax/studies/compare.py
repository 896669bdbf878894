"""``python -m tabjax.compare [NAME]``: an equal comparison of controllers.

Every controller in the definition (the paper's four, the literature's comparators, a user's) is
tuned by :mod:`tabjax.studies.tune` with the same objective, optimiser, training set and number of
steps: the gradient run (Adam) and tabjax.tune's random search with the same rollout budget. The
tuned gains are those of the two with the lower training loss (or the defaults, if neither
improved on them). The budget is therefore the same for all. The tuned gains, and the defaults they
started from, are then evaluated on a held-out set drawn from the same uncertainty set with
another seed. One table per controller, and a summary across them, give on the held-out draws:

- success: a valid rollout (not diverged, inside the model, finite) within every bound of
  ``[spec]``, as a rate with its 95 % Wilson interval;
- ITAE [deg s^2]: median and p95;
- settling time [s]: median and p95;
- chattering: TV(u) = sum |mu_k - mu_{k-1}| [N] and its averaged power
  sum T (mu_k - mu_{k-1})^2 / sum T [N^2], medians;
- effort: int mu^2 dt [N^2 s], median.

The medians and p95 are over the valid rollouts, whose count each table gives: a metric of a
rollout that failed stopped at its failure. Writes ``summary.md``, ``<controller>.md``,
``compare.json`` and ``heldout.csv`` (every held-out rollout's metrics) into ``results/compare/``
(or ``--out DIR``). Each controller's tuning (tabjax.tune's refinement: gains, loss history, loss
curve) goes to ``tuning/<controller>/``. ``--resume`` reuses the tuning runs already written for this definition.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from tabjax import cli
from tabjax.definitions import reading
from tabjax.definitions.compare import ComparisonStudy, resolve  # noqa: F401  (the study's public names)
from tabjax.model import components
from tabjax.report import files, stats
from tabjax.report import progress as report_progress
from tabjax.sim.metrics import STATUS_NAMES
from tabjax.studies import tune

DEFAULT_OUT = Path("results") / "compare"
REPORTED = ("itae", "settling_time_s", "overshoot_deg", "final_error_deg", "tv_u", "chattering_power", "effort")
CSV_METRICS = REPORTED + ("iae", "max_abs_u")


def heldout_program(problem):
    """theta (the tuner's unconstrained parameters) -> (metrics, status) of every held-out
    rollout: one compiled program for every gain set of the problem."""
    import jax

    @jax.jit
    def run(th):
        m, status, _ = tune.per_member(problem, tune.physical(problem, th), problem.heldout)
        return m, status

    def evaluate(theta):
        m, status = run(theta)
        return {k: np.asarray(v, float) for k, v in m.items()}, np.asarray(status)

    return evaluate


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


def _theta_of(problem, gains: dict) -> dict:
    """The tuner's unconstrained parameters of physical gains (the inverse of tune.physical)."""
    return {leaf: np.log(np.asarray(gains[leaf], float)) if problem.transforms[leaf] == "log"
            else np.asarray(gains[leaf], float) for leaf in problem.leaves}


def _reuse(path: Path, problem) -> dict | None:
    """The gains of an earlier tuning run of this very problem (same digest), if written."""
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return saved if saved.get("digest") == problem.digest else None


def _tune(problem, out_dir: Path, progress: bool, bar: bool = False) -> tuple[dict, dict]:
    """tabjax.tune's refinement of one controller (its optimiser on the training set), written to
    ``out_dir`` (gains.json, history.csv, loss_curve.png); returns (gains, training losses).
    ``bar``: tabjax.tune's progress bars."""
    from tabjax.report import figures

    theta, history, timing = tune.refine(problem, out_dir, progress=progress, bar=bar)
    rs_theta, rs_loss, rs_curve = tune.random_search(problem, problem.optimizer["steps"], progress, bar)
    as_list = lambda th: {k: np.asarray(v).tolist() for k, v in tune.physical(problem, th).items()}
    gains = {"initial": as_list(tune.initial_theta(problem)), "gradient": as_list(theta), "random_search": as_list(rs_theta)}
    losses = {"initial": history[0]["loss"], "gradient": history[-1]["loss"], "random_search": rs_loss}
    # the tuned gains: the lower training loss of tabjax.tune's two searches (the same budget
    # each), or the defaults if neither improved on them
    best = min(("initial", "gradient", "random_search"), key=lambda k: (not math.isfinite(losses[k]), losses[k]))
    gains["refined"], losses["refined"], losses["tuned_by"] = gains[best], losses[best], best
    with files.staged_output(out_dir) as stage:
        files.write_json(stage / "gains.json", {**gains, "controller": problem.controller, "digest": problem.digest,
                                                "seed": problem.seed, "training_loss": losses, "timing": timing,
                                                "components": components.provenance()})
        tune.write_history(stage / "history.csv", history)
        figures.loss_curve(stage / "loss_curve.png", [r["loss"] for r in history], rs_curve, problem.name)
    (out_dir / tune.STATE_FILE).unlink(missing_ok=True)
    return gains, losses


def run(study: ComparisonStudy, out_dir: Path, resume: bool = False, progress: bool = True,
        bar: bool | None = None) -> dict:
    """Tune every controller, evaluate on the held-out set, write the tables; returns them.
    ``bar``: progress bars (True, False, or None: tabjax.report.progress.enabled decides) over the
    controllers, each one's tuning and its held-out rollouts, instead of a line per controller."""
    start = time.perf_counter()
    files.check_writable(out_dir)
    out_dir = Path(out_dir)
    on = progress and report_progress.enabled(bar)
    lines = cli.Progress(len(study.controllers), "compare ") if progress and not on else None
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
                gains, losses = _tune(problem, tuning, progress, on)
            else:
                gains, losses = saved, saved.get("training_loss", {})
            tuning_s = time.perf_counter() - t0
            sets = {"default": gains["initial"], "tuned": gains["refined"]}
            rows = {}
            coords = problem.heldout_coords
            evaluate = heldout_program(problem)
            meter.begin(1.0, "held-out", f"{controller}: held-out")
            for label, gain_set in sets.items():
                metrics, status = evaluate(_theta_of(problem, gain_set))
                rows[label] = table_row(metrics, status, study.spec)
                good = successes(metrics, status, study.spec)
                rows[label]["groups"] = {g: {_cell(v): [int(good[_same(coords[g], v)].sum()), int(_same(coords[g], v).sum())]
                                             for v in _values(coords[g])} for g in study.groups}
                for i in range(status.size):
                    csv_rows.append([controller, label, i, STATUS_NAMES[int(status[i])], int(good[i])]
                                    + [_number(metrics[m][i]) if m in metrics else "" for m in CSV_METRICS]
                                    + [_cell(coords[name][i]) for name in coordinate_names])
            results[controller] = {"leaves": problem.leaves, "gains": sets, "training_loss": losses,
                                   "heldout": rows, "tuning_s": tuning_s, "reused": saved is not None,
                                   "settings": {"control_period_s": float(problem.params.timing.control_period_s),
                                                "loop": problem.cfg.loop, "n_steps": problem.cfg.n_steps,
                                                "dtype": problem.cfg.dtype}}
            tuned = rows["tuned"]
            text = (f"{controller}: tuned success {tuned['success']}/{tuned['rollouts']}, default "
                    f"{rows['default']['success']}/{rows['default']['rollouts']}")
            if lines:
                lines.step(text)
            elif on:
                meter.write(text)
            meter.end(1)
    first = next(iter(study.problems.values()))
    payload = {"name": study.name, "source": study.source, "digest": study.digest, "seed": study.seed,
               "quick": study.quick, "set": study.set_name, "spec": study.spec, "groups": study.groups,
               "objective": first.objective, "optimizer": first.optimizer,
               "train_count": len(first.train[0][1]) if first.train else 0,
               "heldout_count": int(next(iter(results.values()))["heldout"]["tuned"]["rollouts"]),
               "heldout_seed": int(study.definition.get("heldout", {}).get("seed", study.seed + 1000)),
               "final_time_s": float(first.params.timing.final_time_s),
               "components": components.provenance(), "controllers": results,
               "wall_s": time.perf_counter() - start}
    with files.staged_output(out_dir) as stage:
        files.write_json(stage / "compare.json", payload)
        header = ["controller", "gains", "index", "status", "success", *CSV_METRICS, *coordinate_names]
        files.write_text(stage / "heldout.csv", "\n".join(",".join(map(str, r)) for r in [header] + csv_rows) + "\n")
        files.write_text(stage / "summary.md", summary_markdown(payload))
        for controller in study.controllers:
            files.write_text(stage / f"{controller}.md", controller_markdown(payload, controller))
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


def _g(value, spec: str = ".3g") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(float(value), spec)


def _stat(row: dict, name: str, which: str, spec: str = ".3g") -> str:
    return _g(row.get(name, {}).get(which), spec)


def _success(row: dict) -> str:
    lo, hi = row["success_ci95"]
    return f"{row['success']}/{row['rollouts']} = {100 * row['success_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


COLUMNS = ("| gains | success [95 % CI] | valid | ITAE median | ITAE p95 | settling median [s] | settling p95 [s] | "
           "TV(u) median [N] | chattering power median [N²] | effort median [N² s] |")


def _row(label: str, row: dict) -> str:
    return (f"| {label} | {_success(row)} | {row['valid']}/{row['rollouts']} | {_stat(row, 'itae', 'median', '.4g')} | "
            f"{_stat(row, 'itae', 'p95', '.4g')} | {_stat(row, 'settling_time_s', 'median')} | "
            f"{_stat(row, 'settling_time_s', 'p95')} | {_stat(row, 'tv_u', 'median')} | "
            f"{_stat(row, 'chattering_power', 'median')} | {_stat(row, 'effort', 'median')} |")


def _preamble(payload: dict) -> list:
    spec = ", ".join(f"{k} <= {v:g}" for k, v in payload["spec"].items()) or "none"
    o, opt = payload["objective"], payload["optimizer"]
    return [f"Held-out set: {payload['heldout_count']} draws of `{payload['set']}` (seed {payload['heldout_seed']}), "
            f"{payload['final_time_s']:g} s each. Tuning (tabjax.tune): {opt['steps']} Adam steps and a random search of "
            f"{opt['steps']} gain sets, each over the same {payload['train_count']} training draws (seed {payload['seed']}); "
            "the tuned gains are the better of the two on the training loss. Objective: mean + "
            f"{o['cvar_weight']:g} CVaR{o['cvar_level']:g} of "
            f"{o['metric']} (+ {o['overshoot_weight']:g}/deg overshoot, {o['chattering_weight']:g}/N TV(u), "
            f"{o['invalid_weight']:g} invalid), the same for every controller."
            + (" **Quick mode: a small run of the same code, not a result.**" if payload["quick"] else ""),
            "", f"Success: a valid rollout with {spec}. ITAE [deg s²], settling, TV(u), chattering power and "
            "effort: medians and p95 over the valid rollouts.", ""]


def controller_markdown(payload: dict, controller: str) -> str:
    """``<controller>.md``: its default and tuned gains on the held-out set."""
    r = payload["controllers"][controller]
    lines = [f"# {controller} on `{payload['set']}` (held-out)", "", *_preamble(payload), COLUMNS,
             "|---|---|---|---|---|---|---|---|---|---|",
             _row("default", r["heldout"]["default"]), _row("tuned", r["heldout"]["tuned"]), ""]
    failed = {label: row["failed"] for label, row in r["heldout"].items() if row["failed"]}
    if failed:
        lines += ["Invalid rollouts: " + "; ".join(f"{label}: " + ", ".join(f"{n} {k}" for k, n in f.items())
                                                   for label, f in failed.items()) + ".", ""]
    s = r["settings"]
    how = " (tuning reused from an earlier run)" if r["reused"] else f"; tuned in {r['tuning_s']:.0f} s"
    tl = r["training_loss"]
    by = {"initial": "neither search improved on the defaults", "gradient": "the gradient run's gains",
          "random_search": "the random search's gains"}.get(tl.get("tuned_by"), "")
    lines += [f"Run at T = {s['control_period_s']:g} s ({s['loop']} loop, {s['n_steps']} samples, {s['dtype']}). "
              f"Training loss: defaults {_g(tl.get('initial'), '.4g')}, gradient (Adam) {_g(tl.get('gradient'), '.4g')}, "
              f"random search {_g(tl.get('random_search'), '.4g')}; tuned = {by}{how}.",
              "", "| leaf | default | tuned |", "|---|---|---|"]
    for leaf in r["leaves"]:
        lines.append(f"| `{leaf}` | {_g(r['gains']['default'][leaf], '.4g')} | {_g(r['gains']['tuned'][leaf], '.4g')} |")
    return "\n".join(lines) + "\n"


def groups_markdown(payload: dict, order: list) -> list:
    """Where each law wins: the tuned success rate in each group of every ``groups`` coordinate
    (the best in bold)."""
    lines = []
    first = payload["controllers"][order[0]]["heldout"]["tuned"].get("groups", {})
    for g, values in first.items():
        lines += ["", f"Tuned success by `{g}` (successes / draws; the best in bold):", "",
                  f"| {g} | " + " | ".join(order) + " |", "|---|" + "---|" * len(order)]
        for v in values:
            counts = [payload["controllers"][c]["heldout"]["tuned"]["groups"][g][v] for c in order]
            rates = [k / n if n else 0.0 for k, n in counts]
            best = max(rates)
            cells = [(f"**{k}/{n}**" if r == best and best > 0 else f"{k}/{n}") for (k, n), r in zip(counts, rates)]
            lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return lines


def summary_markdown(payload: dict) -> str:
    """``summary.md``: every controller's tuned gains on the held-out set, best success first."""
    order = sorted(payload["controllers"], key=lambda c: (-payload["controllers"][c]["heldout"]["tuned"]["success"],
                                                         payload["controllers"][c]["heldout"]["tuned"].get("itae", {}).get("median") or math.inf))
    lines = ["# Equal comparison on `" + payload["set"] + "`", "", *_preamble(payload),
             COLUMNS.replace("| gains |", "| controller (tuned) |"), "|---|---|---|---|---|---|---|---|---|---|"]
    lines += [_row(c, payload["controllers"][c]["heldout"]["tuned"]) for c in order]
    lines += ["", "At their default gains:", "", COLUMNS.replace("| gains |", "| controller (default) |"),
              "|---|---|---|---|---|---|---|---|---|---|"]
    lines += [_row(c, payload["controllers"][c]["heldout"]["default"]) for c in order]
    lines += groups_markdown(payload, order)
    lines += ["", "Each controller's gains and invalid rollouts: `<controller>.md`; every held-out rollout: "
              "`heldout.csv`; each tuning run: `tuning/<controller>/`.", ""]
    return "\n".join(lines)


def main(argv=None):
    """Entry point of ``python -m tabjax.compare``."""
    parser = argparse.ArgumentParser(prog=cli.prog("compare"), description=__doc__.splitlines()[0])
    cli.add_definition(parser, "comparison", "results/compare", "seed of the training draws")
    parser.add_argument("--resume", action="store_true", help="reuse the tuning runs already written for this definition")
    cli.add_progress(parser)
    args = parser.parse_args(argv)
    if args.list:
        print(reading.listing("compare"))
        return
    if not args.name:
        args.name = "hardware"
    cli.check_definition_args(args, "comparison")
    study = resolve(args.name, quick=args.quick or cli.quick_from_env(), overrides=reading.parse_set(args.set), seed=args.seed)
    out_dir = Path(args.out or DEFAULT_OUT)
    payload = run(study, out_dir, resume=args.resume, bar=args.progress)
    print(f"wrote {out_dir}/summary.md, compare.json, heldout.csv and {len(study.controllers)} controller tables "
          f"in {payload['wall_s']:.0f} s")
