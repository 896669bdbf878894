"""A sweep's outputs: metrics.csv and/or metrics.parquet (one row per rollout, empty cells or
NaN where a metric does not apply or a failed rollout never reached it), summary.json (per
controller, part and declared group: the valid rate, and with a ``[spec]`` the rate meeting it,
each with its interval; median, p95 and CVaR95 of each metric over the valid rollouts), manifest.json (definition and digest, seed,
versions, devices, timings), the figures and report.md, staged and moved into place together."""
from __future__ import annotations

import csv
import io
import platform
import subprocess
from pathlib import Path

import jax
import jaxlib
import numpy as np

import tabjax
from tabjax import _registry as registry
from tabjax.model import _references as references
from tabjax.report import figures, results, stats, _sweep_report as sweep_report
from tabjax._util import files
from tabjax.sim import _metrics as metrics


def applicable(job, name: str) -> np.ndarray:
    """Per-rollout applicability of a metric for mixture structures (overshoot needs a step
    reference, disturbance metrics a non-zero disturbance)."""
    mask = np.ones(job.size, bool)
    values = dict(job.assignments)
    if name == "overshoot_deg" and job.cfg.reference == "mixture":
        kind = values.get("reference")
        kinds = np.asarray(kind.kind) if kind is not None else np.full(job.size, int(job.params.reference.kind))
        mask &= kinds == references.kind_index("step")
    if name in ("disturbance_peak_deg", "disturbance_recovery_s"):
        magnitude = values.get("disturbance.magnitude", np.full(job.size, float(job.params.disturbance.magnitude)))
        mask &= np.asarray(magnitude, float) != 0
    return mask


def columns(plan, per_job: list) -> dict:
    """All rows of a sweep, columns -> arrays in plan order, from each job's outputs
    ({metric or "status": per-rollout array})."""
    coord_cols = []
    for job in plan.jobs:
        coord_cols += [c for c in job.coords if c not in coord_cols]
    metric_cols = [m for m in metrics.METRIC_NAMES if any(m in job.cfg.metric_names for job in plan.jobs)]
    has_parts = any(job.part for job in plan.jobs)
    columns = {"index": [], "controller": []}
    if has_parts:
        columns["part"] = []
    for c in coord_cols:
        columns[c] = []
    for m in metric_cols:
        columns[m] = []
    columns["status"] = []
    for job, data in zip(plan.jobs, per_job):
        n = job.size
        columns["index"].append(np.arange(n))
        columns["controller"].append(np.full(n, job.controller, dtype=object))
        if has_parts:
            columns["part"].append(np.full(n, job.part, dtype=object))
        for c in coord_cols:
            columns[c].append(np.asarray(job.coords[c], dtype=object) if c in job.coords else np.full(n, None, dtype=object))
        for m in metric_cols:
            if m in data:
                values = data[m].astype(float).astype(object)
                values[~applicable(job, m)] = None
            else:
                values = np.full(n, None, dtype=object)
            columns[m].append(values)
        columns["status"].append(np.array([metrics.STATUS_NAMES[int(s)] for s in data["status"]], dtype=object))
    return {k: np.concatenate(v) for k, v in columns.items()}


def format_value(value) -> str:
    if value is None or (isinstance(value, (float, np.floating)) and np.isnan(value)):
        return ""   # a metric that does not apply, or that a failed rollout never reached
    if isinstance(value, (float, np.floating)):
        return format(float(value), ".17g")
    return str(value)


def to_csv(columns: dict) -> str:
    """metrics.csv text: one row per rollout; empty cells for metrics that do not apply or that
    a failed rollout never reached (NaN)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    names = list(columns)
    writer.writerow(names)
    n = len(columns[names[0]])
    for i in range(n):
        writer.writerow([format_value(columns[name][i]) for name in names])
    return buffer.getvalue()


def meets_spec(plan, columns: dict):
    """Per row: valid (status ok) and within every bound of the sweep's ``[spec]``
    (:func:`tabjax.report.stats.meets_spec`; a bound does not bind a row its metric does not apply
    to, and a failed row's unreached metric is NaN, never within it); None without a ``[spec]``."""
    spec = getattr(plan, "spec", None) or {}
    if not spec:
        return None
    values = {m: np.array([np.nan if v is None else v for v in columns[m]], float) for m in spec if m in columns}
    applies = {m: np.array([v is not None for v in columns[m]], bool) for m in values}
    return stats.meets_spec(columns["status"] == "ok", values, spec, applies)


def summary(plan, columns: dict) -> dict:
    """summary.json: per controller, per part and per declared group (with the ``[spec]`` it
    counts rollouts against, if the sweep declares one)."""
    metric_cols = [m for m in metrics.METRIC_NAMES if m in columns]
    meets = meets_spec(plan, columns)

    def block(mask):
        out = {}
        for ctrl in dict.fromkeys(columns["controller"]):
            sel = mask & (columns["controller"] == ctrl)
            if not sel.any():
                continue
            values = {m: np.array([np.nan if v is None else v for v in columns[m][sel]], float) for m in metric_cols}
            # a metric is left out where it applies to no row (None), not where only failed rows
            # (NaN: never reached) are selected
            values = {m: v for m, v in values.items() if any(x is not None for x in columns[m][sel])}
            out[ctrl] = stats.summarize(columns["status"][sel], values, None if meets is None else meets[sel])
        return out

    everything = np.ones(len(columns["controller"]), bool)
    result = {"sweep": plan.name, "digest": plan.digest}
    if meets is not None:
        result["spec"] = dict(plan.spec)
    result["by_controller"] = block(everything)
    if "part" in columns:
        result["by_part"] = {p: block(columns["part"] == p) for p in dict.fromkeys(columns["part"])}
    if plan.groups:
        result["by_group"] = {}
        for g in plan.groups:
            col = columns[g]
            result["by_group"][g] = {format_value(v): block(col == v) for v in dict.fromkeys(col.tolist())}
    return result


def git_commit() -> str | None:
    try:
        root = Path(__file__).resolve().parents[2]
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def manifest(plan, timing, wall_s: float, chunk: int, n_devices: int, executor: dict | None = None) -> dict:
    """manifest.json: definition and hash, seed, versions, devices, timings and throughput.
    ``timing``: what the executor measured (:class:`tabjax.studies._chunks.RunTiming`);
    ``executor``: where the chunks ran (None: this process, on ``n_devices`` devices)."""
    run_s = timing.run_s or float("nan")
    return {
        "sweep": plan.name,
        "source": plan.source,
        "digest": plan.digest,
        "definition": plan.definition,
        "quick": plan.quick,
        "seed": plan.seed,
        "rollouts": plan.total,
        "jobs": [{"part": j.part, "controller": j.controller, "rollouts": j.size, "n_steps": j.cfg.n_steps,
                  "loop": j.cfg.loop, "settings": j.settings} for j in plan.jobs],
        "components": registry.provenance(),  # the user's controllers, frictions, stages: file and hash
        "versions": {"tabjax": tabjax.__version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__,
                     "numpy": np.__version__, "python": platform.python_version()},
        "git_commit": git_commit(),
        "devices": [str(d) for d in jax.local_devices()[:n_devices]] if executor is None else executor["devices"],
        "executor": executor or {"kind": "local"},
        "chunk_size": chunk,
        "dtype": sorted({j.settings["dtype"] for j in plan.jobs}),
        "wall_time_s": wall_s,
        "compile_time_s": timing.compile_wall_s,  # wall, concurrent
        "compile_time_per_program_s": timing.compile_s,  # part/controller; "pid|smpi|lqr": one shared program
        "run_time_s": timing.run_s,
        "chunks_run": timing.chunks_run,
        "chunks_reused": timing.chunks_reused,
        "rollouts_per_s": timing.rollouts / run_s if timing.rollouts else None,
        "rollout_steps_per_s": timing.rollout_steps / run_s if timing.rollouts else None,
    }


def write_results(plan, out_dir: Path, columns: dict, info: dict, fmt: str = "csv") -> list[str]:
    """The metrics (metrics.csv, metrics.parquet or both: ``fmt`` is "csv", "parquet" or
    "both"), summary.json, manifest.json, the figures and report.md, staged then moved into
    out_dir; a metrics file of the other format left by an earlier run is removed."""
    formats = results.FORMATS if fmt == "both" else (fmt,)
    info["format"] = formats[0]   # the one tabjax.report.results.load reads
    table = to_csv(columns)
    sums = summary(plan, columns)
    with files.staged_output(out_dir) as stage:
        if "csv" in formats:
            files.write_text(stage / "metrics.csv", table)
        files.write_json(stage / "summary.json", sums)
        drawn = figures.sweep_figures(stage, plan, columns, meets_spec(plan, columns))
        info["figures"] = drawn
        if "parquet" in formats:
            files.write_bytes(stage / "metrics.parquet", results.parquet_bytes(table, info))
        files.write_json(stage / "manifest.json", info)
        files.write_text(stage / sweep_report.REPORT_FILE, sweep_report.render(files.jsonable(sums), files.jsonable(info)))
    for other in set(results.FORMATS) - set(formats):
        (Path(out_dir) / results.METRICS_FILES[other]).unlink(missing_ok=True)
    return drawn
