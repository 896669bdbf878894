"""``python -m tabjax.margins``: empirical stability margins, Lyapunov diagnostics, linear margins,
and the CI check against a committed baseline.

An empirical margin is the perturbation beyond which no tested value keeps every rollout of the
declared set (sweeps/margins.toml: experiments, horizon) valid and within the declared
specification. It is found by batched grid refinement: ``points`` candidates between the last
passing and the first failing value are simulated in one vmapped batch, ``rounds`` times, so the
bracket shrinks by points^rounds (log-spaced for continuous perturbations, integers for delays).
Pass/fail need not be monotone along an axis (a chattering sampled loop can miss the final-error
bound at one mass ratio and meet it at a smaller one), so the search then probes beyond the first
failure, on a lattice that does not depend on the grid, up to ``probe_span`` times the failing
value or the limit; a pass there moves the bracket, which is refined and probed beyond again.
The margin is the value beyond which every tested point fails; margins.json also keeps the first
failing value beyond it, flags the axis ``non_monotone`` where a pass lies beyond a failure, and
lists every tested point with the metric that decided it.

Perturbations: the control period T (sampled-data implementations: the comparators run their
sampled form here), the plant/nominal mass ratio (down and up), the modulus ratio (up), a scale
of the friction amplitude, the gain scale k at the actuator (the plant receives k mu while the
controller's estimate uses mu; down and up), and an added actuator delay (samples of the
sampled form's period). Every leaf fixed in ``[base.set]`` applies to every margin: a fixed delay
or channel leaf runs on its line or stage (docs/margins.md, "Margins given fixed leaves").

``--check`` reruns the committed baseline's deciding points instead of searching again
(:mod:`tabjax.studies._margins_check`); ``--check --full`` searches and compares
(:func:`tabjax.studies._margins_check.check`). The candidates are evaluated in
:mod:`tabjax.studies._margins_eval` and searched in :mod:`tabjax.studies._margins_search`; report.md
is :mod:`tabjax.report._margins_report`'s.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from tabjax import cli, _registry as registry
from tabjax._util import text
from tabjax.report import figures
from tabjax._util import files
from tabjax._util import progress as report_progress
from tabjax.sim import _experiments as experiments
from tabjax.model import _linear as linear
from tabjax.definitions import _reading as reading, _schema as schema
from tabjax.definitions._margins import (  # noqa: F401  (the study's public names)
    BY_NAME, CHANNEL, CHANNEL_NEUTRAL, DEFINITION, MARGINS, PROBE_DEFAULTS, STAGES, Margin, MarginsPlan, applies,
    fixed_stages, resolve, stages_for, swept_fixed,
)
from tabjax.report._margins_report import (  # noqa: F401  (the study's public names)
    RUN_ENDS, decided_text, non_monotone_markdown, report_markdown,
)
from tabjax.studies._margins_check import baseline_from, check, check_points, stable_to  # noqa: F401
from tabjax.studies._margins_eval import (  # noqa: F401  (the study's public names)
    BINDING, PERTURBED, batched_evaluate, candidate_rows, decisions, passes, prepare, problem, run_rows,
)
from tabjax.studies._margins_search import PROBE_ROUNDS, Bracket, along_axis, search  # noqa: F401
from tabjax.definitions._margins import check_baseline

DEFAULT_OUT = Path("results") / "margins"
BASELINE = DEFAULT_OUT / "baseline.json"


def empirical(plan: MarginsPlan, progress: bool = True, bar: bool | None = None) -> dict:
    """Every declared margin of every controller (``bar``: a progress bar over them, or not)."""
    out = {c: {} for c in plan.controllers}  # [only]: a controller searched on some margins only
    pairs = [(c, m) for c in plan.controllers for m in plan.margins
             if (c not in plan.only or m.name in plan.only[c]) and applies(m, c)]
    with report_progress.Progress(len(pairs), unit="margin", desc="margins",
                                  enabled=progress and report_progress.enabled(bar)) as meter:
        for c, margin in meter.iterate(pairs):
            if margin.sampled and c not in plan.sampled:
                out[c][margin.name] = {"margin": None, "not_applicable": f"{c} has no sampled form declared in [sampled.{c}]"}
                continue
            if (why := swept_fixed(margin, plan.fixed_for(c, margin.name))) is not None:
                out[c][margin.name] = {"margin": None, "not_applicable": why}
                if progress:
                    meter.write(f"{c} {margin.name}: {why}")
                continue
            t0 = time.perf_counter()
            limit = float(plan.limits.get(margin.name, margin.limit))
            start = margin.start if margin.start is not None else (0.0 if margin.integer else 1.0)
            period = ((plan.sampled.get(c) if margin.sampled else None) or plan.settings[c]).control_period_s
            if margin.name == "control_period_s":
                start = period
            evaluate = batched_evaluate(plan, c, margin, meter)
            probe = {"probe_span": plan.probe_span, "probe_step": plan.probe_step}
            if margin.direction < 0:  # search downwards on the reciprocal
                res = search(lambda v: evaluate(v, lambda x: 1.0 / x), 1.0 / start, 1.0 / limit,
                             plan.points, plan.rounds, **probe)
                res = along_axis(res, lambda x: 1.0 / x)
            else:
                res = search(lambda v: evaluate(v, lambda x: x), start, limit, plan.points, plan.rounds,
                             margin.integer, **probe)
                res = along_axis(res, float)
            if margin.integer:  # report seconds
                res = {**along_axis(res, lambda x: x * period)._asdict(), "samples": res.margin, "period_s": period}
            else:
                res = res._asdict()   # the record written to margins.json
            res["unit"], res["description"], res["direction"] = margin.unit, margin.description, margin.direction
            res["seconds"] = time.perf_counter() - t0
            out[c][margin.name] = res
            if progress:
                shown = "fails at nominal" if res["fails_at_nominal"] else (
                    f"{res['margin']:.4g}" + (" (beyond the searched range)" if res["beyond_limit"] else
                                              f" (fails at {res['first_fail']:.4g})")
                    + (f", NOT monotone: fails first at {res['earliest_fail']:.4g}" if res["non_monotone"] else ""))
                meter.write(f"{c} {margin.name}: {shown}  ({res['seconds']:.1f} s)")
    return out


def nominal(plan: MarginsPlan) -> dict:
    """Each controller's metrics on the declared set at its nominal settings, the verdict
    against its specification, and (AFSMC) the Lyapunov diagnostics."""
    out = {}
    for c in plan.controllers:
        settings = plan.settings[c]
        lyap = experiments.controllers.get(c).diagnostics is not None and settings.loop == "sampled"
        cfg, params, rows = problem(plan, c, settings, plan.final_time_s, lyapunov=lyap)
        m, status, diag = run_rows(cfg, params, candidate_rows(plan, params, rows, {}, 1, plan.fixed.get(c, {})))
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
            fixed = plan.fixed.get(c, {})  # (the linear model has neither the channel nor the delay)
            params = schema.apply_fixed("base.set", experiments.build("tracking_step", c, channel=fixed_stages(fixed) or None)[1],
                                        fixed)
            out[c] = linear.comparator_margins(c, params.gains, params.plant)
    return out


def run(plan: MarginsPlan, progress: bool = True, bar: bool | None = None) -> dict:
    """Everything margins.json holds (``bar``: see :func:`empirical`)."""
    start = time.perf_counter()
    results = {"definition": plan.definition, "experiments": plan.experiments, "final_time_s": plan.final_time_s,
               "specs": plan.specs, "search": {"points": plan.points, "rounds": plan.rounds,
                                               "probe_span": plan.probe_span, "probe_step": plan.probe_step},
               "nominal": nominal(plan), "empirical": empirical(plan, progress, bar), "linear": linear_margins(plan)}
    results["wall_time_s"] = time.perf_counter() - start
    results["components"] = registry.provenance()
    return results


def write_outputs(out_dir: Path, results: dict) -> list[str]:
    """margins.json, report.md and one figure per margin (staged, then moved into place)."""
    names = []
    with files.staged_output(out_dir) as stage:
        files.write_json(stage / "margins.json", results)
        files.write_text(stage / "report.md", report_markdown(results))
        for margin in dict.fromkeys(m for t in results["empirical"].values() for m in t):
            name = f"margin_{margin}.png"
            figures.margin_figure(stage / name, margin, BY_NAME[margin].description, BY_NAME[margin].unit,
                                {c: t[margin] for c, t in results["empirical"].items() if margin in t})
            names.append(name)
    return names


def main(argv=None):
    """Entry point of ``python -m tabjax.margins``."""
    parser = argparse.ArgumentParser(prog=cli.prog("margins"), description=__doc__.splitlines()[0])
    cli.add_common(parser, str(DEFAULT_OUT))
    parser.add_argument("--definition", default=str(DEFINITION), metavar="TOML", help="the margins definition")
    parser.add_argument("--check", action="store_true",
                        help=f"rerun the committed baseline's deciding points ({BASELINE}): each margin must pass "
                             "at its value (else at a point within the tolerance), its first failure should fail; "
                             "exit 1 naming each margin that shrank by more than the tolerance")
    parser.add_argument("--full", action="store_true",
                        help="with --check: search every margin again and compare it with the baseline's value")
    parser.add_argument("--baseline", default=None, metavar="JSON",
                        help=f"baseline for --check and --write-baseline (default {BASELINE})")
    parser.add_argument("--write-baseline", action="store_true",
                        help="write the baseline (margins, tolerance, deciding points) from this run's full search")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a key of the definition, e.g. base.set.afsmc.gains.boundary_layer=0.02")

    def usage_error(message):  # one line, like every other bad input (argparse would add its usage)
        raise cli.UsageError(f"{message} (see {cli.prog('margins')} --help)")

    cli.add_progress(parser)
    parser.error = usage_error
    args = parser.parse_args(argv)
    quick = args.quick or cli.quick_from_env()
    if args.full and not args.check:
        raise cli.UsageError(f"--full: only with --check (see {cli.prog('margins')} --help)")
    if quick and (args.full or args.write_baseline):  # (--check alone runs no search for --quick to shrink)
        raise cli.UsageError(f"--quick: the baseline holds the full search's margins; --check --full and "
                             "--write-baseline run that search, without --quick (or TABJAX_QUICK)")
    if args.baseline is None:
        args.baseline = str(BASELINE)
    if "\0" in (args.out or "") + args.baseline or not args.baseline:
        raise cli.UsageError(f"--out, --baseline: must be paths, got {args.out!r}, {args.baseline!r}")
    plan = resolve(Path(args.definition), quick=quick and not args.check, overrides=reading.parse_set(args.set))
    out_dir = Path(args.out or DEFAULT_OUT)
    baseline = None
    points_check = args.check and not args.full
    if args.check:
        try:
            baseline = json.loads(Path(args.baseline).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:  # (a JSONDecodeError or UnicodeDecodeError is a ValueError)
            raise cli.UsageError(f"--baseline: cannot read {args.baseline}: {text.one_line(exc)}") from None

        check_baseline(f"--baseline: {args.baseline}", baseline, points=points_check)
    if points_check:
        if args.out or args.write_baseline:
            raise cli.UsageError("--check reruns the baseline's points and writes nothing: --out and --write-baseline "
                                 "need a search (--check --full, or no --check)")
        report = check_points(plan, baseline, bar=args.progress)
        for note in report["notes"]:
            print(f"margin check: {note}")
        for f in report["failures"]:
            print(f"margin check failed: {f}", file=sys.stderr)
        if report["failures"]:
            raise SystemExit(1)
        print(f"margin check passed: {report['checked']} margins at their committed points, none shrank by more "
              f"than {baseline.get('tolerance', 0.1):.0%} ({report['rollouts']} rollouts in {report['batches']} "
              f"batches, {report['wall_time_s']:.0f} s)")
        return
    if not args.check or args.out:
        files.check_writable(out_dir)
    if args.write_baseline:  # refused now, not after the run
        try:
            files.check_writable(Path(args.baseline).parent)
        except cli.OutputError as exc:
            raise cli.OutputError(f"--baseline: {args.baseline}: {str(exc).removeprefix('--out: ')}") from None
    results = run(plan, bar=args.progress)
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


if __name__ == "__main__":   # the same as `tabjax margins`: the process configured first
    sys.exit(cli.run_command("margins", sys.argv[1:]))
