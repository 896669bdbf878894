"""``tabjax margins --check``: the committed baseline (:func:`baseline_from`) and its check:
rerun the points that decide each margin (:func:`check_points`), or with ``--check --full``
compare a new search's margins with it (:func:`check`). See docs/margins.md, "The CI check"."""
from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np

from tabjax.definitions._margins import BY_NAME, Margin, MarginsPlan, swept_fixed
from tabjax._util import progress as report_progress
from tabjax.studies._margins_eval import decisions, passes, prepare, run_rows
from tabjax.report._margins_report import decided_text


def leaf_values(margin: Margin, values, period_s=None) -> np.ndarray:
    """Values in the margin's units -> the values :func:`tabjax.studies._margins_eval.prepare` takes
    (samples for the margins counted in samples)."""
    values = np.asarray(values, float)
    return np.round(values / period_s) if margin.integer else values


def band(margin: Margin, value: float, tolerance: float, points: int, period_s=None) -> np.ndarray:
    """Leaf values from the floor (value (1 - tolerance); for a lower margin the ceiling value
    (1 + tolerance)) up to, not including, the committed margin: every sample on the margins
    counted in samples, else ``points`` spaced geometrically (linearly from 0)."""
    bound = value * (1 - tolerance) if margin.direction > 0 else value * (1 + tolerance)
    if margin.integer:
        a, b = sorted((bound / period_s, value / period_s))
        samples = np.arange(int(np.ceil(a - 1e-9)), int(np.round(b)) + 1).astype(float)
        return samples[samples != np.round(value / period_s)]
    if bound == value:
        return np.array([])
    spaced = np.geomspace(bound, value, points + 1) if bound > 0 and value > 0 else np.linspace(bound, value, points + 1)
    return spaced[:-1]


CHECK_THREADS = max(2, os.cpu_count() or 1)  # programs of the check compiled and run at once


def run_tasks(plan: MarginsPlan, tasks: list, progress: bool = False, bar: bool | None = None) -> tuple[list, int]:
    """Run ``tasks`` ((controller, margin, leaf values, horizon period)), every task whose
    rollouts share one compiled program (the same config, batch paths and base parameters) in one
    batch; returns (passes, decisions) per task and the number of batches run."""
    groups = {}
    for i, (c, margin, values, horizon) in enumerate(tasks):
        cfg, params, rows = prepare(plan, c, margin, values, horizon)
        digest = tuple(np.asarray(x).tobytes() for x in jax.tree_util.tree_leaves(params))
        groups.setdefault((c, cfg, tuple(sorted(rows)), digest), []).append((i, params, rows))
    out = [None] * len(tasks)

    def run_group(key, members):
        c, cfg, paths, _ = key
        rows = {k: jax.tree_util.tree_map(lambda *a: np.concatenate(a), *[r[k] for _, _, r in members]) for k in paths}
        m, status, _ = run_rows(cfg, members[0][1], rows)
        m, status = {k: np.asarray(v) for k, v in m.items()}, np.asarray(status)
        start = 0
        for i, _, r in members:
            size = len(r["actuator.delay_steps"])
            part, st = {k: v[start:start + size] for k, v in m.items()}, status[start:start + size]
            n_values = len(tasks[i][2])
            ok = passes(plan, c, part, st).reshape(n_values, len(plan.experiments)).all(axis=1)
            out[i] = (ok, decisions(plan, c, part, st, n_values))
            start += size

    # the programs in threads: XLA compiles and runs them outside the GIL, so a program compiles
    # while another runs (each batch is a few rows: one program alone leaves cores idle)
    with report_progress.Progress(len(groups), unit="program", desc="margin points",
                                  enabled=progress and report_progress.enabled(bar)) as meter, \
            ThreadPoolExecutor(max_workers=max(1, min(len(groups), CHECK_THREADS))) as pool:
        for future in [pool.submit(run_group, key, members) for key, members in groups.items()]:
            future.result()
            meter.update(1)
    return out, len(groups)


def check_points(plan: MarginsPlan, baseline: dict, progress: bool = True, bar: bool | None = None) -> dict:
    """The baseline's deciding points rerun (``baseline["points"]``, for the controllers and
    margins of ``plan``): each margin must pass at its committed value (and, on an axis that is
    not monotone, at ``stable_to``, the last pass before the first failure), and is expected to
    fail at the committed first failure beyond it. A point that must pass and fails is rerun
    between it and its floor (value (1 - tolerance); the ceiling (1 + tolerance) for a lower
    margin): it shrank by more than the tolerance, and fails the check, when no point there
    passes. A first failure that now passes grew the margin: a note, not a failure. Returns
    ``failures`` and ``notes`` (lines), ``checked`` (margins), ``rollouts``, ``batches`` and
    ``wall_time_s``."""
    t0 = time.perf_counter()
    tol = float(baseline.get("tolerance", 0.1))
    tasks, where = [], []
    for c in plan.controllers:
        table = baseline["points"].get(c, {})
        for margin in plan.margins:
            entry = table.get(margin.name)
            if entry is None or (c in plan.only and margin.name not in plan.only[c]):
                continue
            if (margin.sampled and c not in plan.sampled) or swept_fixed(margin, plan.fixed_for(c, margin.name)):
                continue
            must = [("the committed margin", entry["margin"])]
            if entry.get("stable_to") is not None:
                must.append(("the last pass before the first failure (not monotone)", entry["stable_to"]))
            values = [v for _, v in must] + ([entry["first_fail"]] if entry.get("first_fail") is not None else [])
            leaf = leaf_values(margin, values, entry.get("period_s"))
            tasks.append((c, margin, leaf, float(np.min(leaf)) if margin.name == "control_period_s" else None))
            where.append((entry, must))
    results, batches = run_tasks(plan, tasks, progress, bar)
    failures, notes, shrunk = [], [], []
    for (c, margin, leaf, _), (entry, must), (ok, info) in zip(tasks, where, results):
        if len(ok) > len(must) and ok[-1]:
            notes.append(f"{c} {margin.name}: passes at the committed first failure {entry['first_fail']:.4g} "
                         f"{margin.unit} ({decided_text(info[-1])}): margin grew: regenerate the baseline")
        for k, (what, value) in enumerate(must):
            if not ok[k]:
                shrunk.append((c, margin, entry, what, value, info[k],
                               band(margin, value, tol, plan.points, entry.get("period_s"))))
    if shrunk:  # only where a point fails that must pass: the points down to its floor, one batch per program
        runs = [(c, margin, span, float(np.min(span)) if margin.name == "control_period_s" else None)
                for c, margin, *_, span in shrunk if len(span)]
        band_results, more = run_tasks(plan, runs, progress, bar)
        batches += more
        by_task = iter(band_results)
        for c, margin, entry, what, m, decided, span in shrunk:
            ok = next(by_task)[0] if len(span) else np.array([], bool)
            unit = margin.unit
            bound = m * (1 - tol) if margin.direction > 0 else m * (1 + tol)
            word = "floor" if margin.direction > 0 else "ceiling"
            if ok.any():
                best = span[ok].max() if margin.direction > 0 else span[ok].min()
                best = best * entry["period_s"] if margin.integer else best
                notes.append(f"{c} {margin.name}: fails at {what} {m:.4g} {unit} ({decided_text(decided)}) "
                             f"but passes at {best:.4g} {unit}, within the {tol:.0%} tolerance")
            else:
                failures.append(f"{c} {margin.name}: fails at {what} {m:.4g} {unit}, decided by "
                                f"{decided_text(decided)}, and at every point tested from there to the {word} "
                                f"{bound:.4g} {unit}: the margin shrank by more than {tol:.0%}")
    return {"failures": failures, "notes": notes, "checked": len(tasks), "batches": batches,
            "rollouts": sum(len(t[2]) for t in tasks) * len(plan.experiments),
            "wall_time_s": time.perf_counter() - t0}


def baseline_from(results: dict, tolerance: float) -> dict:
    """The baseline file's content: every margin that exists, with the tolerance, and the points
    that decide it (``points``: the margin and the first failure beyond it, in the margin's units;
    on an axis that is not monotone ``stable_to``, the last pass before the earliest failure; for
    the margins counted in samples, the period that converts them), which ``--check`` reruns."""
    floors, points = {}, {}
    for c, table in results["empirical"].items():
        floors[c] = {name: r["margin"] for name, r in table.items() if r.get("margin") is not None}
        points[c] = {name: {"margin": r["margin"], "first_fail": r.get("first_fail"),
                            **({"stable_to": stable_to(r)} if r.get("non_monotone") else {}),
                            **({"period_s": r["period_s"]} if "period_s" in r else {})}
                     for name, r in table.items() if r.get("margin") is not None}
    return {"tolerance": tolerance, "margins": floors, "points": points,
            "note": "margins may fall by this relative tolerance (rise, for lower margins) before --check fails; "
                    "--check reruns the points: the margin must pass (else a point between it and the floor), "
                    "the first failure beyond it is expected to fail"}


def stable_to(r: dict):
    """On an axis that is not monotone: the last passing point before the earliest failure (the
    stretch the law keeps its specification over, from the nominal value on), or None."""
    d = r.get("direction", +1)
    before = [p["value"] for p in r.get("points", []) if p["passes"] and (p["value"] - r["earliest_fail"]) * d < 0]
    return (max(before) if d > 0 else min(before)) if before else None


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
