"""``python -m tabjax.sweep [NAME]``: thousands of rollouts of a named sweep, with statistics.

NAME is a shipped sweep (``--list``) or the path of a TOML file; the default is friction_grid.
Writes metrics.csv (or metrics.parquet: --format), summary.json, manifest.json, figures and
report.md into results/<NAME>/ (or --out DIR).

This module holds the plan (a mixture job split into one unit per friction family:
:func:`split_plan`), :func:`run` and the command line. The chunk engine is
:mod:`tabjax.studies._chunks`: one compiled program per (part, controller), except that
continuous-time comparators with the same structure share one whose law is a leaf, vmapped over
a chunk of rollouts on every local device, the chunks persisted as they finish (a killed run
resumes); ``--executor dask`` runs the chunks on the workers of a Dask cluster instead
(:mod:`tabjax.studies._cluster`) and this process writes the same files.
"""
from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import time
from pathlib import Path

import jax
import numpy as np

from tabjax import cli
from tabjax.report import results, _sweep_report as sweep_report, _sweep_tables as sweep_tables
from tabjax._util import files
from tabjax._util import text
from tabjax.definitions import _reading as reading
from tabjax.definitions import _sweep as sweepdef
from tabjax.definitions._sweep import resolve  # noqa: F401  (the study's public names: a sweep's plan)
from tabjax.studies import _chunks as chunks, _job_units as job_units, _run_state as run_state
from tabjax.model.frictions import mixture
from tabjax.studies import _cluster as cluster

DEFAULT_SWEEP = "friction_grid"
DEFAULT_CHUNK = 2048
SPLIT_MIN_ROWS = 512   # a mixture job this large runs one program per friction family


def split_plan(plan, split: bool = True, min_rows: int = SPLIT_MIN_ROWS):
    """The plan a run executes: each job whose friction is the mixture and whose rows carry
    ``friction.family`` (and that has at least ``min_rows`` rows: below that, compiling a
    program per family costs more than evaluating every family) becomes one unit per family
    present, on a program that computes only that family's force
    (``LoopConfig.friction_family``); other jobs stay whole. Each is a
    :class:`tabjax.studies._job_units.Unit`: a Job with ``source`` (the job's index) and
    ``source_rows`` (its rows in it, None for all); :func:`tabjax.studies._chunks.collect` puts
    the rows back in the job's order. The split depends on the plan alone."""

    units = []
    for job in plan.jobs:
        family = dict(job.assignments).get("friction.family")
        if not split or job.cfg.friction != "mixture" or family is None or job.size < min_rows:
            units.append(job_units.unit_of(job, job.index, index=len(units)))
            continue
        family = np.asarray(family)
        for name in mixture.FAMILIES:
            rows = np.nonzero(family == mixture.family_index(name))[0]
            if rows.size:
                units.append(_unit(job, rows, name, len(units)))
    return dataclasses.replace(plan, jobs=units)


def _unit(job, rows: np.ndarray, family: str, index: int):
    return job_units.unit_of(
        job, job.index, rows, index=index, cfg=dataclasses.replace(job.cfg, friction_family=family), size=int(rows.size),
        coords={c: np.asarray(v)[rows] for c, v in job.coords.items()},
        assignments=[(leaf, jax.tree_util.tree_map(lambda a: np.asarray(a)[rows], values)) for leaf, values in job.assignments])


def run(plan, out_dir: Path, chunk: int = DEFAULT_CHUNK, n_devices: int | None = None, fresh: bool = False,
        progress: bool = True, share: bool = True, fmt: str = "csv", split: bool = True,
        split_min_rows: int = SPLIT_MIN_ROWS, bar: bool | None = None, executor=None) -> dict:
    """Run a resolved plan end to end; returns the manifest.
    share=False compiles one program per job (see :func:`tabjax.studies._chunks.programs`); split=False runs a mixture
    job on one program that evaluates every friction family (see :func:`split_plan`); ``fmt``:
    the metrics file's format, "csv", "parquet" or "both"; ``bar``: draw a progress bar (True,
    False, or None: tabjax._util.progress.enabled decides) in place of the lines per chunk.
    ``executor``: None computes the chunks here (:class:`tabjax.studies._chunks.Local`); a
    :class:`tabjax.studies._cluster.Cluster` computes them on a Dask cluster's workers (this
    process writes the same files)."""
    start = time.perf_counter()
    source_plan, plan = plan, split_plan(plan, split, split_min_rows)
    if executor is None:
        n_devices = n_devices or len(jax.local_devices())
        if n_devices > 1:
            chunks.device_mesh(n_devices)  # fails before anything is written
    chunk = chunks.chunk_size_for(plan, chunk)
    files.check_writable(out_dir)
    if fmt != "csv":
        results.check_format("parquet")   # before hours of work, not after
    with run_state.lock(out_dir):
        removed = run_state.remove_temporaries(out_dir)
        if removed and progress:
            text.say(f"{out_dir}: removed {removed} temporary file(s) of an interrupted run")
        state = chunks.prepare_state(plan, out_dir, chunk, fresh)
        executor = executor or chunks.Local(n_devices)
        if progress:
            _header(plan, chunk, executor)
        timing, where = executor.run_chunks(plan, state, chunk, n_devices, progress, share, bar)
        columns = chunks.collect(source_plan, state, chunk, plan)
        info = sweep_tables.manifest(source_plan, timing, time.perf_counter() - start, chunk, n_devices or 0, where)
        info["rows_per_device"] = chunks.rows_per_device(plan)  # the per-device program's shape (any device count)
        info["programs"] = chunks.program_rates(plan, timing, share)
        sweep_tables.write_results(source_plan, out_dir, columns, info, fmt)
        shutil.rmtree(state, ignore_errors=True)
        return info


def _header(plan, chunk, executor) -> None:
    split = f" ({len(plan.jobs)} programs' units, split by friction family)" if job_units.is_split(plan) else ""
    where = f"on {executor.describe()}"
    print(f"{plan.name}: {plan.total} rollouts in {len(plan.jobs)} jobs{split}, chunks of {chunk} {where}",
          file=sys.stderr, flush=True)


def rewrite_report(directory: Path) -> Path:
    """Rewrite a sweep output directory's report.md from its summary.json and manifest.json
    (UsageError naming the directory or file when they are missing or unreadable)."""
    loaded = results.load(directory)   # the same one-line errors as a reader gets
    if loaded.summary is None:
        raise cli.UsageError(f"{directory}: no summary.json")
    return sweep_report.write(loaded.directory)


def list_sweeps() -> str:
    """The shipped sweeps, one per line with its description."""
    return reading.listing("sweep")


def main(argv=None):
    """Entry point of ``python -m tabjax.sweep``."""
    parser = argparse.ArgumentParser(prog=cli.prog("sweep"), description=__doc__.splitlines()[0],
                                     epilog="Sweep files are documented in docs/sweeps.md.")
    parser.add_argument("name", nargs="?", default=DEFAULT_SWEEP,
                        help=f"a shipped sweep (see --list) or a TOML file (default: {DEFAULT_SWEEP})")
    cli.add_common(parser, "results/<NAME>")
    parser.add_argument("--list", action="store_true", help="list the shipped sweeps and exit")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a key of the definition, e.g. base.final_time_s=5 or axis.friction.amplitude.linspace=[0,2,8]")
    parser.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK, metavar="N",
                        help=f"rollouts per compiled call (default {DEFAULT_CHUNK}); memory grows with it, not with the sweep")
    parser.add_argument("--dtype", choices=("float32", "float64"), default=None, help="override base.dtype")
    parser.add_argument("--devices", type=int, default=None, metavar="N", help="local devices to run on (default: all)")
    parser.add_argument("--fresh", action="store_true", help="discard chunks of an interrupted run")
    parser.add_argument("--executor", choices=("local", "dask"), default="local",
                        help="where the chunks run: this process (default) or the workers of a Dask cluster")
    parser.add_argument("--address", default=None, metavar="HOST:PORT",
                        help="--executor dask: the scheduler's address (default: start a cluster of --workers "
                             "processes on this machine)")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="--executor dask without --address: worker processes to start (default 2)")
    parser.add_argument("--worker-timeout", type=float, default=chunks.WORKER_TIMEOUT_S, metavar="S",
                        help=f"--executor dask: stop (resumably) when no chunk finished for S seconds "
                             f"(default {chunks.WORKER_TIMEOUT_S:g})")
    parser.add_argument("--format", choices=("csv", "parquet", "both"), default="csv",
                        help="the metrics file: metrics.csv (default), metrics.parquet (typed, compressed; needs the "
                             "analysis extra) or both")
    parser.add_argument("--report", default=None, metavar="DIR",
                        help="rewrite DIR/report.md from the sweep outputs in DIR (summary.json, manifest.json) and exit")
    cli.add_progress(parser)
    args = parser.parse_args(argv)
    if args.list:
        print(list_sweeps())
        return
    if args.report:
        print(f"wrote {rewrite_report(Path(args.report))}")
        return
    if args.chunk_size < 1:
        raise cli.UsageError(f"--chunk-size: must be an integer >= 1, got {args.chunk_size}")
    if args.devices is not None and args.devices < 1:
        raise cli.UsageError(f"--devices: must be an integer >= 1, got {args.devices}")
    if not args.worker_timeout > 0:
        raise cli.UsageError(f"--worker-timeout: must be a number of seconds > 0, got {args.worker_timeout:g}")
    if args.workers is not None and args.workers < 1:
        raise cli.UsageError(f"--workers: must be an integer >= 1, got {args.workers}")
    if args.executor == "local" and (args.address or args.workers):
        raise cli.UsageError("--address and --workers need --executor dask")
    quick = args.quick or cli.quick_from_env()
    plan = sweepdef.resolve(args.name, quick=quick, overrides=reading.parse_set(args.set), dtype=args.dtype)
    out_dir = Path(args.out or Path("results") / plan.name)
    files.check_writable(out_dir)
    if args.executor == "dask":
        with cluster.Cluster.connect(args.address, args.workers, args.worker_timeout, args.devices) as executor:
            info = run(plan, out_dir, args.chunk_size, args.devices, args.fresh, fmt=args.format, bar=args.progress,
                       executor=executor)
    else:
        info = run(plan, out_dir, args.chunk_size, args.devices, args.fresh, fmt=args.format, bar=args.progress)
    metrics_files = "metrics.csv, metrics.parquet" if args.format == "both" else f"metrics.{args.format}"
    print(f"wrote {out_dir}/{metrics_files}, summary.json, manifest.json, report.md and {len(info['figures'])} figures: "
          f"{plan.total} rollouts in {info['wall_time_s']:.1f} s (compile {info['compile_time_s']:.1f} s, "
          f"{info['rollout_steps_per_s'] or 0:.3g} rollout-steps/s)")


if __name__ == "__main__":   # the same as `tabjax sweep`: the process configured first
    sys.exit(cli.run_command("sweep", sys.argv[1:]))
