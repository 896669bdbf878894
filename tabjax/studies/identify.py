"""``python -m tabjax.identify LOG --fit LEAF ...`` (or ``DEFINITION.toml``): the model that
explains a robot's log, with its uncertainty.

The logged command is replayed open loop through the channel and the plant at the plant step,
held over each sampling period (the control period, inferred from ``t_s``); the residuals are
the measured minus the predicted angle. Multiple shooting cuts the log into segments, each
started from its own fitted state, with continuity terms between them; optimistix's
Levenberg-Marquardt fits the leaves (positive ones in log space), the delay is profiled over
its integer range, several starts run as one vmapped batch (tabjax.studies._identify_run).

Writes into ``results/identify/<log name>/`` (or ``--out DIR``): ``identified.json`` (each
leaf's value, standard error and 95 % interval, the residual RMS, the starts, the log),
``identified.toml`` (a ``[base.set]`` fragment and the intervals as ``[[axis]]`` ranges),
``report.md`` with the overlay and residual figures and the identifiability table.
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from tabjax import cli
from tabjax.definitions import _identify as spec_mod
from tabjax.definitions import _reading as reading
from tabjax.errors import DefinitionError
from tabjax._util import files
from tabjax._util import progress as report_progress
from tabjax._util import text
from tabjax.report import _identify_report as identify_report
from tabjax.studies import _identify_fit as identify_fit, _identify_log as identify_log, _identify_run as identify_run
from tabjax.sim import _replay as replay

DEFAULT_OUT = Path("results") / "identify"
QUICK_DURATION_S = 3.0   # --quick fits the log's first seconds, from two starts


def problem_of(spec: spec_mod.Spec, log: identify_log.Log) -> identify_fit.Problem:
    """The fit problem of a resolved spec on a checked log (DefinitionError for bad leaves)."""
    duration = log.rows * log.period_s
    cfg, params = spec_mod.build_base(spec, log.period_s, duration)

    try:
        replay.check_replayable(cfg)
    except ValueError as exc:
        raise DefinitionError(f"{spec.source}: {exc}") from None
    leaves = spec_mod.resolve_leaves(spec, cfg, params, log.rows)
    segment = max(2, int(round(float(spec.options["segment_s"]) / log.period_s)))
    cfg = dataclasses.replace(cfg, max_delay_steps=0)
    problem = identify_fit.Problem(cfg=cfg, params=params, leaves=leaves["leaves"], log_space=leaves["log_space"],
                                   initial=leaves["initial"], lower=leaves["lower"], upper=leaves["upper"],
                                   delays=leaves["delays"], command=log.command_N, angle_deg=log.angle_deg,
                                   period_s=log.period_s, segment_samples=segment,
                                   weight=float(spec.options["continuity_weight"]))
    unknowns = problem.n_unknowns
    if log.rows < 10 * unknowns:
        raise DefinitionError(f"{log.path}: {log.rows} rows; fitting {unknowns} unknowns ({len(leaves['leaves'])} "
                              f"leaves and {problem.segments} segments' initial states) needs at least {10 * unknowns}")
    return problem


def read_log(spec: spec_mod.Spec) -> identify_log.Log:
    """The spec's log, checked (with the file's column names mapped, for a definition file)."""
    return identify_log.read(spec.log_path, columns=spec.columns)


def payload(spec: spec_mod.Spec, log: identify_log.Log, result: dict) -> dict:
    """identified.json's content."""
    cov = result["covariance"]
    problem = result["problem"]
    leaves = {leaf: {k: v for k, v in row.items() if k in ("value", "se", "ci95", "identifiable", "log_space",
                                                            "bootstrap", "profiled")}
              for leaf, row in result["leaves"].items()}
    return {"leaves": leaves, "residual_rms_deg": cov["residual_rms_deg"],
            "starts": result["starts"], "log": log.record(),
            "delay_profile": result["profile"], "flags": result["flags"],
            "correlation": {"leaves": list(problem.leaves), "matrix": np.asarray(cov["corr"]).tolist()},
            "singular_values": np.asarray(cov["singular_values"]).tolist(),
            "method": {"solver": "optimistix.LevenbergMarquardt", "segment_samples": problem.segment_samples,
                       "segments": problem.segments, "continuity_weight": problem.weight,
                       "plant_step_s": problem.period_s / problem.cfg.substeps, "friction": problem.cfg.friction,
                       "channel": list(problem.cfg.channel), "source": spec.source},
            "wall_s": result["wall_s"]}


def run(spec: spec_mod.Spec, out_dir: Path | None, bar=None, quick: bool = False) -> tuple[dict, Path]:
    """Read, fit, write; returns (identified.json's content, the output directory). ``quick``:
    the log's first QUICK_DURATION_S seconds only."""
    log = read_log(spec)
    if quick:
        log = log.head(QUICK_DURATION_S)
    try:
        problem = problem_of(spec, log)
    except DefinitionError as exc:
        if spec.source == "command line" or str(exc).startswith(spec.source):
            raise
        raise DefinitionError(f"{spec.source}: {exc}") from None
    out_dir = Path(out_dir) if out_dir else DEFAULT_OUT / Path(log.path).stem
    files.check_writable(out_dir)
    on = report_progress.enabled(bar)
    say = text.say if on else (lambda text: None)
    result = identify_run.run(problem, starts=int(spec.options["starts"]), bootstrap=int(spec.options["bootstrap"]),
                              seed=int(spec.options["seed"]), say=say)
    record = payload(spec, log, result)
    predicted = identify_fit.predicted_deg(problem, result["z"], result["delay"])
    with files.staged_output(out_dir) as stage:
        files.write_json(stage / "identified.json", record)
        files.write_text(stage / "identified.toml", identify_report.toml_fragment(record))
        figures = identify_report.figures(stage, log, predicted)
        files.write_text(stage / "report.md", identify_report.markdown(record, figures))
    return record, out_dir


def main(argv=None):
    """Entry point of ``python -m tabjax.identify``."""
    parser = argparse.ArgumentParser(prog=cli.prog("identify"), description=cli.COMMANDS["identify"][1])
    parser.add_argument("log", nargs="?", help="the log (CSV or Parquet: t_s, command_N, angle_deg) or a TOML definition")
    parser.add_argument("--fit", nargs="+", default=[], metavar="LEAF", help="leaves to fit: LEAF, LEAF=INITIAL or LEAF=LO:HI")
    parser.add_argument("--friction", default=None, metavar="FAMILY", help="the friction family (default stribeck)")
    parser.add_argument("--channel", default=None, metavar="STAGES|PRESET",
                        help="the channel: stages separated by commas (actuator,play) or a preset")
    parser.add_argument("--set", action="append", default=[], metavar="LEAF=VALUE", help="fix a leaf of the base model")
    parser.add_argument("--plant-step", type=float, default=None, metavar="S", help="the plant's step [s] (divides the period)")
    parser.add_argument("--segment", type=float, default=None, metavar="S", help="multiple-shooting segment [s] (0.25)")
    parser.add_argument("--starts", type=int, default=None, metavar="N", help="starts fitted side by side (4)")
    parser.add_argument("--bootstrap", type=int, default=None, metavar="N", help="parametric bootstrap refits (0)")
    parser.add_argument("--seed", type=int, default=None, metavar="S", help="seed of the starts and the bootstrap")
    cli.add_common(parser, "results/identify/<log name>")
    cli.add_progress(parser)
    args = parser.parse_args(argv)
    if not args.log:
        raise cli.UsageError("LOG: missing; give a log file (CSV or Parquet) or a TOML definition")
    for name in ("starts", "bootstrap", "seed"):
        value = getattr(args, name)
        if value is not None and value < (1 if name == "starts" else 0):
            raise cli.UsageError(f"--{name}: must be an integer >= {1 if name == 'starts' else 0}, got {value}")
    quick = args.quick or cli.quick_from_env()
    if quick:
        args.starts = args.starts or 2
    path = Path(args.log)
    if path.suffix.lower() == ".toml":
        source, definition = reading.read(path, reading.parse_set(args.set))
        spec = reading.in_source(source, spec_mod.from_file, path, definition)
        if args.starts or args.bootstrap is not None or args.plant_step:
            spec.options.update({k: v for k, v in (("starts", args.starts), ("bootstrap", args.bootstrap),
                                                   ("plant_step_s", args.plant_step)) if v is not None})
    else:
        spec = spec_mod.from_args(args.log, args.fit, args.friction, args.channel, reading.parse_set(args.set),
                                  args.plant_step, args.segment, args.starts, args.bootstrap, args.seed)
    record, out_dir = run(spec, args.out, bar=args.progress, quick=quick)
    rms = record["residual_rms_deg"]
    print(f"wrote {out_dir}/identified.json, identified.toml and report.md: residual RMS {rms:.4g} deg, "
          f"{record['starts']['reached_best']}/{record['starts']['count']} starts reached the best fit, "
          f"{record['wall_s']:.0f} s" + (f"; {len(record['flags'])} identifiability flags" if record["flags"] else ""))

