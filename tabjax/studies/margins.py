"""``python -m tabjax.margins``: empirical stability margins, Lyapunov diagnostics, linear margins,
and the CI check against a committed baseline.

An empirical margin is the largest perturbation at which every rollout of the
declared set (sweeps/margins.toml: experiments, horizon) stays valid and meets the declared
specification. It is found by batched grid refinement: ``points`` candidates between the last
passing and the first failing value are simulated in one vmapped batch, ``rounds`` times, so the
bracket shrinks by points^rounds (log-spaced for continuous perturbations, integers for delays).
The margin is the last passing value; margins.json also keeps the first failing one.

Perturbations: the control period T (sampled-data implementations: the comparators run their
sampled form here), the plant/nominal mass ratio (down and up), the modulus ratio (up), a scale
of the friction amplitude, the gain scale k at the actuator (the plant receives k mu while the
controller's estimate uses mu; down and up), and an added actuator delay (samples of the
sampled form's period).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from tabjax import cli
from tabjax.report import files
from tabjax.sim import experiments
from tabjax.model import linear
from tabjax.definitions import reading, schema
from tabjax.definitions.margins import (  # noqa: F401  (the study's public names)
    BY_NAME, DEFINITION, MARGINS, Margin, MarginsPlan, resolve,
)
from tabjax.sim import batch
from tabjax.sim.loop import get_leaf

DEFAULT_OUT = Path("results") / "margins"
BASELINE = DEFAULT_OUT / "baseline.json"


# ----------------------------------------------------------------------------- evaluation

PERTURBED = ("plant.m", "plant.E", "friction.amplitude", "actuator.gain", "actuator.delay_steps",
             "timing.control_period_s")


def _problem(plan: MarginsPlan, controller: str, settings, tf: float, max_delay: int = 0, lyapunov: bool = False):
    structure = experiments.batch_structure(plan.experiments)
    cfg, params = experiments.build(structure, controller, settings, final_time_s=tf)
    cfg = dataclasses.replace(cfg, max_delay_steps=max_delay, lyapunov=lyapunov)
    params = schema.apply_fixed("base.set", params, plan.fixed.get(controller, {}))
    params = params._replace(metrics=params.metrics._replace(reaching_rate_eta=plan.lyapunov["eta"],
                                                             lyapunov_after_s=plan.lyapunov["after_s"]))
    return cfg, params, experiments.batch_rows(plan.experiments, structure, controller)


def passes(plan: MarginsPlan, controller: str, metrics: dict, status) -> np.ndarray:
    """Per-rollout: valid and within the controller's specification."""
    ok = np.asarray(status) == 0
    for name, bound in plan.specs[controller].items():
        if name in metrics:
            ok &= np.asarray(metrics[name]) <= bound
    return ok


def _run(cfg, params, rows: dict):
    """(metrics, status, diagnostics) of a batch of leaf values on ``params``: one compiled program
    per config (tabjax.sim.batch.run_batch), so every margin of a controller that keeps the config
    reuses it."""
    paths = tuple(sorted(rows))
    return batch.run_batch(params, tuple(rows[k] for k in paths), cfg=cfg, paths=paths, outputs=batch.with_diagnostics)


def _batch(plan: MarginsPlan, params, rows, overrides: dict, n_values: int) -> dict:
    """Rows: every candidate value x every experiment. Perturbed leaves take their base value
    unless ``overrides`` gives per-candidate values."""
    import jax

    n_exp = len(plan.experiments)
    out = {k: jax.tree_util.tree_map(lambda a: np.tile(a, (n_values,) + (1,) * (np.ndim(a) - 1)), v)
           for k, v in rows.items()}
    for leaf in PERTURBED:
        values = overrides.get(leaf)
        if values is None:
            values = np.full(n_values, np.asarray(get_leaf(params, leaf)))
        out[leaf] = np.repeat(np.asarray(values), n_exp)
    out["actuator.delay_steps"] = out["actuator.delay_steps"].astype(np.int64)
    return out


def _evaluate(plan: MarginsPlan, controller: str, margin: Margin, values: np.ndarray):
    """(pass per candidate value, per-rollout metrics, status) for candidate values of a margin."""
    settings = plan.sampled.get(controller) if margin.sampled else plan.settings[controller]
    if margin.name == "control_period_s":  # the horizon needs tf / T_min samples; larger T stop at tf
        settings = dataclasses.replace(settings, control_period_s=float(np.min(values)),
                                       plant_step_s=float(np.min(values)))
    max_delay = int(plan.limits.get("delay_s", BY_NAME["delay_s"].limit)) if margin.integer else 0
    tf = plan.sampled_tf.get(controller, plan.final_time_s) if margin.sampled else plan.final_time_s
    cfg, params, rows = _problem(plan, controller, settings, tf, max_delay=max_delay)
    if margin.name == "control_period_s":
        cfg = dataclasses.replace(cfg, substeps=1)  # the plant step follows each candidate T
    base_value = float(np.asarray(get_leaf(params, margin.leaf), float)) if margin.relative else 1.0
    m, status, _ = _run(cfg, params, _batch(plan, params, rows, {margin.leaf: np.asarray(values, float) * base_value},
                                            len(values)))
    m = {k: np.asarray(v) for k, v in m.items()}
    ok = passes(plan, controller, m, status).reshape(len(values), len(plan.experiments)).all(axis=1)
    return ok, m, np.asarray(status)


def _grid(lo: float, hi: float, points: int, integer: bool, log: bool):
    if integer:
        vals = np.unique(np.round(np.linspace(lo, hi, points + 1)[1:]).astype(int))
        return vals[vals > lo]
    if log:
        return np.geomspace(lo, hi, points + 1)[1:]
    return np.linspace(lo, hi, points + 1)[1:]


def search(evaluate, start: float, limit: float, points: int, rounds: int, integer: bool = False) -> dict:
    """Grid refinement from ``start`` (must pass) towards ``limit``: returns the last passing
    value, the first failing one (None if none up to the limit) and every evaluated point.
    ``evaluate(values) -> bool array``."""
    tested = []
    ok0 = bool(evaluate(np.array([start]))[0])
    tested.append((float(start), ok0))
    if not ok0:
        return {"margin": None, "first_fail": float(start), "fails_at_nominal": True, "beyond_limit": False,
                "tested": tested}
    lo, hi = float(start), float(limit)
    first_fail = None
    log = not integer and start > 0
    for _ in range(rounds):
        cands = _grid(lo, hi, points, integer, log)
        if len(cands) == 0:
            break
        ok = np.asarray(evaluate(cands), bool)
        tested += list(zip(map(float, cands), map(bool, ok)))
        fails = np.nonzero(~ok)[0]
        if len(fails) == 0:
            lo = float(cands[-1])
            break
        i = int(fails[0])
        first_fail = float(cands[i])
        lo = float(cands[i - 1]) if i > 0 else lo
        hi = first_fail
        if integer and hi - lo <= 1:
            break
    return {"margin": lo, "first_fail": first_fail, "fails_at_nominal": False,
            "beyond_limit": first_fail is None, "tested": tested}


def empirical(plan: MarginsPlan, progress: bool = True) -> dict:
    """Every declared margin of every controller."""
    out = {}
    for c in plan.controllers:
        out[c] = {}
        for margin in plan.margins:
            if margin.sampled and c not in plan.sampled:
                out[c][margin.name] = {"margin": None, "not_applicable": f"{c} has no sampled form declared in [sampled.{c}]"}
                continue
            t0 = time.perf_counter()
            limit = float(plan.limits.get(margin.name, margin.limit))
            start = 0.0 if margin.integer else 1.0
            period = (plan.sampled.get(c) or plan.settings[c]).control_period_s
            if margin.name == "control_period_s":
                start = period
            if margin.direction < 0:  # search downwards on the reciprocal
                res = search(lambda v: _evaluate(plan, c, margin, 1.0 / v)[0], 1.0 / start, 1.0 / limit,
                             plan.points, plan.rounds)
                res = {**res, "margin": None if res["margin"] is None else 1.0 / res["margin"],
                       "first_fail": None if res["first_fail"] is None else 1.0 / res["first_fail"],
                       "tested": [(1.0 / v, ok) for v, ok in res["tested"]]}
            else:
                res = search(lambda v: _evaluate(plan, c, margin, v)[0], start, limit, plan.points, plan.rounds,
                             margin.integer)
            if margin.integer:  # report seconds
                res = {**res, "samples": res["margin"], "margin": None if res["margin"] is None else res["margin"] * period,
                       "first_fail": None if res["first_fail"] is None else res["first_fail"] * period,
                       "tested": [(v * period, ok) for v, ok in res["tested"]], "period_s": period}
            res["unit"], res["description"], res["direction"] = margin.unit, margin.description, margin.direction
            res["seconds"] = time.perf_counter() - t0
            out[c][margin.name] = res
            if progress:
                shown = "fails at nominal" if res["fails_at_nominal"] else (
                    f"{res['margin']:.4g}" + (" (beyond the searched range)" if res["beyond_limit"] else
                                              f" (fails at {res['first_fail']:.4g})"))
                print(f"{c} {margin.name}: {shown}  ({res['seconds']:.1f} s)", file=sys.stderr, flush=True)
    return out


def nominal(plan: MarginsPlan) -> dict:
    """Each controller's metrics on the declared set at its nominal settings, the verdict
    against its specification, and (AFSMC) the Lyapunov diagnostics."""
    out = {}
    for c in plan.controllers:
        settings = plan.settings[c]
        lyap = experiments.controllers.get(c).diagnostics is not None and settings.loop == "sampled"
        cfg, params, rows = _problem(plan, c, settings, plan.final_time_s, lyapunov=lyap)
        m, status, diag = _run(cfg, params, _batch(plan, params, rows, {}, 1))
        m = {k: np.asarray(v).tolist() for k, v in m.items()}
        out[c] = {"experiments": plan.experiments, "metrics": m, "status": np.asarray(status).tolist(),
                  "passes_spec": passes(plan, c, {k: np.asarray(v) for k, v in m.items()}, status).tolist(),
                  "spec": plan.specs[c]}
        if lyap:
            out[c]["lyapunov"] = {k: np.asarray(v).tolist() for k, v in diag.items()}
    return out


def linear_margins(plan: MarginsPlan) -> dict:
    """Classical margins of the linear comparators at 5, 12.5 and 20 deg."""
    out = {}
    for c in plan.controllers:
        if c in linear.LINEAR_CONTROLLERS:
            params = schema.apply_fixed("base.set", experiments.build("tracking_step", c)[1], plan.fixed.get(c, {}))
            out[c] = linear.comparator_margins(c, params.gains, params.plant)
    return out


# ----------------------------------------------------------------------------- check and outputs

def baseline_from(results: dict, tolerance: float) -> dict:
    """The baseline file's content: every margin that exists, with the tolerance."""
    floors = {}
    for c, table in results["empirical"].items():
        floors[c] = {name: r["margin"] for name, r in table.items() if r.get("margin") is not None}
    return {"tolerance": tolerance, "margins": floors,
            "note": "margins may fall by this relative tolerance (rise, for lower margins) before --check fails"}


def check(results: dict, baseline: dict) -> list[str]:
    """Margins that fell below their floor: 'controller margin: value < floor'."""
    tol = float(baseline.get("tolerance", 0.1))
    failures = []
    for c, table in baseline["margins"].items():
        for name, base in table.items():
            r = results["empirical"].get(c, {}).get(name)
            if r is None:
                continue
            value = r.get("margin")
            direction = BY_NAME[name].direction
            if value is None:
                failures.append(f"{c} {name}: fails at nominal (baseline {base:.4g})")
            elif direction > 0 and value < base * (1 - tol):
                failures.append(f"{c} {name}: {value:.4g} below the floor {base * (1 - tol):.4g} (baseline {base:.4g})")
            elif direction < 0 and value > base * (1 + tol):
                failures.append(f"{c} {name}: {value:.4g} above the ceiling {base * (1 + tol):.4g} (baseline {base:.4g})")
    return failures


def run(plan: MarginsPlan, progress: bool = True) -> dict:
    """Everything margins.json holds."""
    start = time.perf_counter()
    results = {"definition": plan.definition, "experiments": plan.experiments, "final_time_s": plan.final_time_s,
               "specs": plan.specs, "search": {"points": plan.points, "rounds": plan.rounds},
               "nominal": nominal(plan), "empirical": empirical(plan, progress), "linear": linear_margins(plan)}
    results["wall_time_s"] = time.perf_counter() - start
    return results


def report_markdown(results: dict) -> str:
    """report.md: the margins table, the nominal verdicts, Lyapunov diagnostics, linear margins."""
    lines = ["# Stability margins", "",
             f"Set: {', '.join(results['experiments'])}, tf = {results['final_time_s']:g} s. Search: "
             f"{results['search']['points']} candidates x {results['search']['rounds']} rounds.", "",
             "## Specification and nominal verdict", ""]
    for c, n in results["nominal"].items():
        spec = ", ".join(f"{k} <= {v:g}" for k, v in n["spec"].items() if v < 1e8) or "valid rollouts only"
        verdict = "meets it" if all(n["passes_spec"]) else "does NOT meet it"
        lines.append(f"- `{c}` ({spec}): {verdict} at nominal; " + "; ".join(
            f"{e}: settling {n['metrics']['settling_time_s'][i]:.3g} s, final error {n['metrics']['final_error_deg'][i]:.3g} deg"
            for i, e in enumerate(n["experiments"])))
    lines += ["", "## Empirical margins (last passing value; first failing value in brackets)", "",
              "| margin | " + " | ".join(results["empirical"]) + " |", "|---|" + "---|" * len(results["empirical"])]
    names = list(next(iter(results["empirical"].values())))
    for name in names:
        cells = []
        for c, table in results["empirical"].items():
            r = table[name]
            if r.get("not_applicable"):
                cells.append("n/a")
            elif r["fails_at_nominal"]:
                cells.append("fails at nominal")
            else:
                cells.append(f"{r['margin']:.4g}" + (" (beyond range)" if r["beyond_limit"] else f" [{r['first_fail']:.4g}]"))
        lines.append(f"| {BY_NAME[name].description} [{BY_NAME[name].unit}] | " + " | ".join(cells) + " |")
    lyap = {c: n["lyapunov"] for c, n in results["nominal"].items() if "lyapunov" in n}
    if lyap:
        lines += ["", "## Lyapunov diagnostics along the nominal trajectories (empirical)", "",
                  "Fraction of samples outside the boundary layer |s| > Delta that violate the reaching condition "
                  "s s_dot <= -eta |s|, and the slack b - (max |P - theta^T phi| + max |F_f - F_hat|) of the sufficient "
                  "condition b >= |eps| + rho (after the fuzzy weights have had time to converge). Empirical: taken "
                  "on the simulated trajectories, not a proof.", "",
                  "| controller | experiment | outside layer | reaching violations | max fuzzy residual [N] | max TDE error [N] | slack [N] |",
                  "|---|---|---|---|---|---|---|"]
        for c, d in lyap.items():
            for i, e in enumerate(results["nominal"][c]["experiments"]):
                lines.append(f"| {c} | {e} | {d['outside_layer_fraction'][i]:.3g} | {d['reaching_violation_fraction'][i]:.3g} | "
                             f"{d['max_fuzzy_residual_N'][i]:.3g} | {d['max_tde_error_after_N'][i]:.3g} | "
                             f"{d['sufficient_condition_slack_N'][i]:.3g} |")
    if results["linear"]:
        lines += ["", "## Linear margins of the comparators (plant linearised at rest)", "",
                  "| controller | angle [deg] | gain margin down / up | phase margin [deg] | crossover [rad/s] | delay margin [s] | disk margin alpha | disk gain interval |",
                  "|---|---|---|---|---|---|---|---|"]
        for c, table in results["linear"].items():
            for angle, m in table.items():
                fmt = lambda v: f"{v:.3g}" if isinstance(v, (int, float)) else str(v)
                lines.append(f"| {c} | {angle} | {fmt(m['gain_margin_lower'])} / {fmt(m['gain_margin_upper'])} | "
                             f"{fmt(m['phase_margin_deg'])} | {fmt(m['gain_crossover_rad_s'])} | {fmt(m['delay_margin_s'])} | "
                             f"{fmt(m['disk_margin_alpha'])} | [{fmt(m['disk_gain_interval'][0])}, {fmt(m['disk_gain_interval'][1])}] |")
    lines += ["", f"Computed in {results['wall_time_s']:.0f} s."]
    return "\n".join(lines) + "\n"


def write_outputs(out_dir: Path, results: dict) -> list[str]:
    """margins.json, report.md and one figure per margin (staged, then moved into place)."""
    from tabjax.report import figures, files

    names = []
    with files.staged_output(out_dir) as stage:
        files.write_json(stage / "margins.json", results)
        files.write_text(stage / "report.md", report_markdown(results))
        for margin in next(iter(results["empirical"].values())):
            name = f"margin_{margin}.png"
            figures.margin_figure(stage / name, margin, BY_NAME[margin].description, BY_NAME[margin].unit,
                                {c: t[margin] for c, t in results["empirical"].items()})
            names.append(name)
    return names


def main(argv=None):
    """Entry point of ``python -m tabjax.margins``."""
    parser = argparse.ArgumentParser(prog=cli.prog("margins"), description=__doc__.splitlines()[0])
    cli.add_common(parser, str(DEFAULT_OUT))
    parser.add_argument("--definition", default=str(DEFINITION), metavar="TOML", help="the margins definition")
    parser.add_argument("--check", action="store_true",
                        help=f"compare with the committed baseline ({BASELINE}); exit 1 naming each margin below its floor")
    parser.add_argument("--baseline", default=str(BASELINE), metavar="JSON", help="baseline for --check")
    parser.add_argument("--write-baseline", action="store_true", help="write the baseline from this run")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a key of the definition, e.g. set.afsmc.gains.boundary_layer=0.02")
    args = parser.parse_args(argv)
    quick = args.quick or cli.quick_from_env()
    plan = resolve(Path(args.definition), quick=quick, overrides=reading.parse_set(args.set))
    out_dir = Path(args.out or DEFAULT_OUT)
    baseline = None
    if args.check:
        try:
            baseline = json.loads(Path(args.baseline).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise cli.UsageError(f"--baseline: cannot read {args.baseline}: {exc}") from None
    if not args.check or args.out:
        files.check_writable(out_dir)
    results = run(plan)
    if not args.check or args.out:
        write_outputs(out_dir, results)
        print(f"wrote {out_dir}/margins.json, report.md and figures in {results['wall_time_s']:.0f} s")
    if args.write_baseline:
        files.write_json(Path(args.baseline), baseline_from(results, plan.tolerance))
        print(f"wrote {args.baseline}")
    if args.check:
        failures = check(results, baseline)
        if failures:
            for f in failures:
                print(f"margin check failed: {f}", file=sys.stderr)
            raise SystemExit(1)
        print(f"margin check passed: every margin within {baseline.get('tolerance', 0.1):.0%} of the baseline "
              f"({results['wall_time_s']:.0f} s)")


if __name__ == "__main__":
    sys.exit(cli.main_wrapper(main))
