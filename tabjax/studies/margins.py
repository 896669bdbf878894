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
(:mod:`tabjax.studies.margins_check`); ``--check --full`` searches and compares (:func:`check`).
report.md is :mod:`tabjax.report.margins_report`'s.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from tabjax import cli, registry
from tabjax.report import files
from tabjax.report import progress as report_progress
from tabjax.sim import experiments
from tabjax.model import linear
from tabjax.definitions import reading, schema
from tabjax.definitions.margins import (  # noqa: F401  (the study's public names)
    BY_NAME, CHANNEL, CHANNEL_NEUTRAL, DEFINITION, MARGINS, PROBE_DEFAULTS, STAGES, Margin, MarginsPlan, applies,
    fixed_stages, resolve, stages_for, swept_fixed,
)
from tabjax.model import channel as channel_models
from tabjax.report.margins_report import (  # noqa: F401  (the study's public names)
    RUN_ENDS, decided_text, non_monotone_markdown, report_markdown,
)
from tabjax.sim import batch
from tabjax.sim.channel import lines_for
from tabjax.sim.loop import get_leaf, set_leaf

DEFAULT_OUT = Path("results") / "margins"
BASELINE = DEFAULT_OUT / "baseline.json"


# ----------------------------------------------------------------------------- evaluation

PERTURBED = ("plant.m", "plant.E", "friction.amplitude", "actuator.gain", "actuator.delay_steps",
             "timing.control_period_s")


def _problem(plan: MarginsPlan, controller: str, settings, tf: float, max_delay: int = 0, lyapunov: bool = False,
             stages: tuple = (), max_latency: int = 0, fixed: dict | None = None):
    """(cfg, params, experiment rows) of one margin's rollouts: ``stages`` on (with those that
    the fixed leaves set), the fixed leaves applied (``fixed``, default [base.set]'s), and delay
    and latency lines at least ``max_delay`` and ``max_latency`` long and as long as the fixed
    values need."""
    fixed = plan.fixed.get(controller, {}) if fixed is None else fixed
    stages = tuple(n for n in STAGES if n in stages or n in fixed_stages(fixed))
    structure = experiments.batch_structure(plan.experiments)
    cfg, params = experiments.build(structure, controller, settings, final_time_s=tf, channel=stages or None)
    cfg = dataclasses.replace(cfg, max_delay_steps=max_delay, lyapunov=lyapunov,
                              max_latency_steps=max_latency if "sensing" in stages else 0)
    kinds = {channel_models.get(n).kind for n in stages}
    for leaf, value in CHANNEL_NEUTRAL.items():  # a stage on is neutral but in its fixed leaves
        if leaf.split(".")[1] in kinds:
            params = set_leaf(params, leaf, type(value)(value))
    params = schema.apply_fixed("base.set", params, fixed)
    cfg = lines_for(cfg, params)  # a fixed delay or latency runs on a line of its length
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


BINDING = 1e8  # bounds at or above this are stability-only specifications, never binding


def decisions(plan: MarginsPlan, controller: str, metrics: dict, status, n_values: int) -> list[dict]:
    """What decided each candidate's verdict (rows: value x experiment): an invalid rollout
    (``metric: status``), else the bound exceeded most, or for a pass come closest to (value /
    bound; ``status ok`` under a stability-only specification)."""
    from tabjax.sim.metrics import STATUS_NAMES

    exps, spec = plan.experiments, plan.specs[controller]
    status = np.asarray(status).reshape(n_values, len(exps))
    out = []
    for i in range(n_values):
        bad = np.nonzero(status[i] != 0)[0]
        if len(bad):
            j = int(bad[0])
            out.append({"experiment": exps[j], "metric": "status", "value": STATUS_NAMES[int(status[i, j])]})
            continue
        best = None
        for name, bound in spec.items():
            if name not in metrics or bound >= BINDING:
                continue
            values = np.asarray(metrics[name], float).reshape(n_values, len(exps))[i]
            ratio = values / bound if bound > 0 else values - bound + 1.0
            j = int(np.argmax(ratio))
            if best is None or ratio[j] > best[0]:
                best = (float(ratio[j]), {"experiment": exps[j], "metric": name, "value": float(values[j]),
                                          "bound": float(bound)})
        out.append(best[1] if best else {"experiment": None, "metric": "status", "value": "ok"})
    return out


def run_rows(cfg, params, rows: dict):
    """(metrics, status, diagnostics) of a batch of leaf values on ``params``: one compiled program
    per config (tabjax.sim.batch.run_batch), so every margin of a controller that keeps the config
    reuses it."""
    paths = tuple(sorted(rows))
    return batch.run_batch(params, tuple(rows[k] for k in paths), cfg=cfg, paths=paths, outputs=batch.with_diagnostics)


def _batch(plan: MarginsPlan, params, rows, overrides: dict, n_values: int, fixed: dict | None = None) -> dict:
    """Rows: every candidate value x every experiment. Perturbed leaves take their base value
    unless ``overrides`` gives per-candidate values; a leaf fixed in [base.set] (``fixed``) that
    lies under an experiment's rows (its reference, friction, the LQR's linearisation angle)
    keeps its fixed value in every row."""
    import jax

    n_exp = len(plan.experiments)
    out = {k: jax.tree_util.tree_map(lambda a: np.tile(a, (n_values,) + (1,) * (np.ndim(a) - 1)), v)
           for k, v in rows.items()}
    for leaf in PERTURBED + tuple(k for k in overrides if k not in PERTURBED):
        values = overrides.get(leaf)
        if values is None:
            values = np.full(n_values, np.asarray(get_leaf(params, leaf)))
        out[leaf] = np.repeat(np.asarray(values), n_exp)
    for leaf in map(schema.internal_path, fixed or {}):
        if leaf not in overrides and leaf not in PERTURBED and any(leaf == k or leaf.startswith(k + ".") for k in rows):
            # (the more specific path is set after the row's subtree: batch paths run sorted)
            out[leaf] = jax.tree_util.tree_map(lambda a: np.repeat(np.asarray(a)[None], n_values * n_exp, axis=0),
                                               get_leaf(params, leaf))
    out["actuator.delay_steps"] = out["actuator.delay_steps"].astype(np.int64)
    return out


def prepare(plan: MarginsPlan, controller: str, margin: Margin, values: np.ndarray, horizon_period=None):
    """(cfg, params, batch rows) of candidate values of a margin: see :func:`_evaluate`."""
    settings = plan.sampled.get(controller) if margin.sampled else plan.settings[controller]
    if margin.fine_step:
        settings = plan.channel_settings.get(controller, settings)
    if margin.name == "control_period_s":  # the horizon needs tf / T_min samples; larger T stop at tf
        period = float(np.min(values) if horizon_period is None else min(horizon_period, np.min(values)))
        settings = dataclasses.replace(settings, control_period_s=period, plant_step_s=period)
    max_delay = int(plan.limits.get("delay_s", BY_NAME["delay_s"].limit)) if margin.name == "delay_s" else 0
    max_latency = (int(plan.limits.get("sensing_latency_s", BY_NAME["sensing_latency_s"].limit))
                   if "sensing" in margin.stages else 0)
    tf = plan.sampled_tf.get(controller, plan.final_time_s) if margin.sampled else plan.final_time_s
    if margin.stages:
        tf = plan.channel_tf.get(controller, tf)
    fixed = plan.fixed_for(controller, margin.name)
    stages = stages_for(margin, fixed)
    cfg, params, rows = _problem(plan, controller, settings, tf, max_delay=max_delay, stages=stages,
                                 max_latency=max_latency, fixed=fixed)
    if margin.name == "control_period_s":
        cfg = dataclasses.replace(cfg, substeps=1)  # the plant step follows each candidate T
    base_value = float(np.asarray(get_leaf(params, margin.leaf), float)) if margin.relative else 1.0
    overrides = {margin.leaf: np.asarray(values, float) * base_value}
    if stages:  # every channel leaf of the stages on in the rows, neutral but this margin's and the
        # fixed ones: the channel margins of a controller share one program per plant step and stages
        kinds = {channel_models.get(n).kind for n in stages}
        neutral = {k: v for k, v in CHANNEL_NEUTRAL.items() if k.split(".")[1] in kinds and k not in fixed}
        overrides = {**{k: np.full(len(values), float(v)) for k, v in neutral.items()}, **overrides}
    return cfg, params, _batch(plan, params, rows, overrides, len(values), fixed)


def _evaluate(plan: MarginsPlan, controller: str, margin: Margin, values: np.ndarray, horizon_period=None):
    """(pass per candidate value, per-rollout metrics, status) for candidate values of a margin
    (:func:`decisions` of the metrics and status: what decided each). On the control-period axis
    every candidate runs the step count of ``horizon_period`` (default: the smallest candidate)."""
    cfg, params, rows = prepare(plan, controller, margin, values, horizon_period)
    m, status, _ = run_rows(cfg, params, rows)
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


def _lattice(start: float, limit: float, after: float, until: float, step: float, integer: bool, log: bool):
    """The probe's candidates in (after, until]: start (1 + step)^j on log axes, every integer on
    integer axes, start + j step (limit - start) otherwise; the same whatever the grid."""
    if integer:
        return np.arange(int(np.floor(after)) + 1, int(np.floor(until + 1e-9)) + 1).astype(float)
    if log:
        r = np.log1p(step)
        j = np.arange(int(np.floor(np.log(after / start) / r)), int(np.ceil(np.log(until / start) / r)) + 1)
        vals = start * np.exp(r * j)
    else:
        width = step * (limit - start)
        j = np.arange(int(np.floor((after - start) / width)), int(np.ceil((until - start) / width)) + 1)
        vals = start + width * j
    return vals[(vals > after * (1 + 1e-12)) & (vals <= until * (1 + 1e-12))]


def _call(evaluate, values):
    """``evaluate(values)``: a bool array, or (bools, one decision per value)."""
    out = evaluate(values)
    ok, info = out if isinstance(out, tuple) else (out, None)
    ok = np.asarray(ok, bool)
    return ok, list(info) if info is not None else [None] * len(ok)


PROBE_ROUNDS = 64  # at most this many probes (each moves the bracket outwards, so a few suffice)


def search(evaluate, start: float, limit: float, points: int, rounds: int, integer: bool = False,
           probe_span: float = PROBE_DEFAULTS["probe_span"], probe_step: float = PROBE_DEFAULTS["probe_step"]) -> dict:
    """Grid refinement from ``start`` (must pass) towards ``limit``: ``rounds`` grids of ``points``
    candidates between the largest pass and the first failure beyond it, then (``probe_span`` > 1)
    the :func:`_lattice` beyond that failure up to ``probe_span`` times it; a pass there moves the
    bracket (narrowed to one lattice step if wider than ``points`` of them, then refined by
    max(1, rounds - 1) grids) and the probe goes on, until it finds no pass. ``evaluate(values)``
    gives bools, or (bools, what decided each). Returns ``margin`` (the largest pass: every tested
    point beyond it fails), ``first_fail`` beyond it (None: ``beyond_limit``), ``earliest_fail``,
    ``non_monotone`` (a pass beyond a failure), ``probed_to``, ``limit``, ``tested`` ((value,
    passes) as evaluated) and ``points`` (in order along the axis: value, passes, phase,
    decided_by). Where pass/fail is monotone this is the plain grid refinement's answer."""
    tested = []  # (value, passes, decided_by, phase)

    def run(cands, phase):
        ok, info = _call(evaluate, np.asarray(cands))
        tested.extend(zip(map(float, cands), map(bool, ok), info, [phase] * len(ok)))
        return ok

    def bracket():
        lo = max(x for x, ok, *_ in tested if ok)
        fails = [x for x, ok, *_ in tested if not ok and x > lo]
        return lo, (min(fails) if fails else None)

    def untested(cands):
        seen = np.array([x for x, *_ in tested])
        return np.array([c for c in cands if not np.any(np.abs(seen - c) <= 1e-12 * max(abs(c), 1e-300))])

    def result(probed_to=None):
        ok_any = any(ok for _, ok, *_ in tested)
        lo, hi = bracket() if ok_any else (None, float(start))
        fails = [x for x, ok, *_ in tested if not ok]
        earliest = min(fails) if fails else None
        pts = sorted(tested, key=lambda t: t[0])
        return {"margin": lo, "first_fail": hi, "earliest_fail": earliest, "fails_at_nominal": not ok_any,
                "beyond_limit": ok_any and hi is None,
                "non_monotone": bool(ok_any and earliest is not None and earliest < lo),
                "probed_to": probed_to, "limit": float(limit), "tested": [(x, ok) for x, ok, *_ in tested],
                "points": [{"value": x, "passes": ok, "phase": ph, "decided_by": info} for x, ok, info, ph in pts]}

    if not run(np.array([start]), "nominal")[0]:
        return result()
    log = not integer and start > 0
    lo, hi = float(start), float(limit)
    for _ in range(rounds):
        cands = _grid(lo, hi, points, integer, log)
        if len(cands) == 0:
            break
        run(cands, "bracket")
        lo, first = bracket()
        if first is None:
            break
        hi = first
        if integer and hi - lo <= 1:
            break
    lattice = lambda after, until: untested(_lattice(start, limit, after, until, probe_step, integer, log))
    grow = lambda x, f: x * f if log else start + f * (x - start)  # f times as far out

    def wider(lo, hi, steps):  # the bracket spans more than ``steps`` steps of the lattice
        if log:
            return hi > lo * (1 + probe_step) ** steps
        return hi - lo > steps * (1 if integer else probe_step * (limit - start))

    probed_to = None
    for _ in range(PROBE_ROUNDS if probe_span > 1 else 0):
        lo, hi = bracket()
        if hi is None:
            break
        if any(x < lo for x, ok, *_ in tested if not ok):
            # not monotone: narrow a bracket wider than points lattice steps to one step, then
            # refine it, so that the margin's resolution does not depend on where the grid landed
            while wider(lo, hi, points) and len(inner := lattice(lo, hi * (1 - 1e-9))):
                run(inner, "probe")
                lo, hi = bracket()
            for _ in range(max(1, rounds - 1)):
                lo, hi = bracket()
                if hi is None or (integer and hi - lo <= 1):
                    break
                cands = untested(_grid(lo, hi, points, integer, log))
                if len(cands) == 0:
                    break
                run(cands, "refine")
            lo, hi = bracket()
            if hi is None:
                break
        # the lattice up to span x the failure beyond the margin (not the earliest failure, which
        # a grid may or may not have found): islands within that span of each other are all found
        until = min(float(limit), grow(hi, probe_span))
        probed_to = until if probed_to is None else max(probed_to, until)
        beyond = lattice(hi, until)
        if len(beyond) == 0 or not run(beyond, "probe").any():
            break
    return result(probed_to)


def along_axis(res: dict, f) -> dict:
    """``res`` with every value mapped by ``f`` (search coordinate -> the margin's units; the
    points stay in order from the nominal value outwards)."""
    g = lambda v: None if v is None else f(v)
    points = [{**p, "value": f(p["value"])} for p in res["points"]]
    return {**res, "margin": g(res["margin"]), "first_fail": g(res["first_fail"]),
            "earliest_fail": g(res["earliest_fail"]), "probed_to": g(res["probed_to"]), "limit": g(res["limit"]),
            "tested": [(f(v), ok) for v, ok in res["tested"]], "points": points}


def _batched_evaluate(plan: MarginsPlan, controller: str, margin: Margin, meter=None):
    """``evaluate(values, to_axis) -> (passes, decisions)`` for one margin, in batches of ``points``
    (the last padded) so that every call reuses one compiled program; on the control-period axis
    the step count is its smallest period's, or beyond the first failure found that failure's
    (a candidate of period T runs n T >= tf: metrics over [0, tf], validity over the whole run);
    ``meter``, a tabjax.report.progress.Progress, shows each batch."""
    first_fail, meter = [], meter or report_progress.Progress(0, enabled=False)

    def evaluate(v, to_axis):
        values = to_axis(np.asarray(v, float))
        horizon = min(first_fail) if first_fail and margin.name == "control_period_s" else None
        ok, info = [], []
        for i in range(0, len(values), plan.points):
            chunk = values[i:i + plan.points]
            size = plan.points if len(values) > 1 else 1
            padded = np.concatenate([chunk, np.full(size - len(chunk), chunk[-1])])
            meter.begin(size, f"{controller} {margin.name} {size}",
                        f"{controller} {margin.name}, {len(chunk)} candidate(s)")
            k, m, status = _evaluate(plan, controller, margin, padded, horizon)
            meter.end()
            ok += list(k[:len(chunk)])
            info += decisions(plan, controller, m, status, len(padded))[:len(chunk)]
        ok = np.array(ok, bool)
        first_fail.extend(values[~ok].tolist())
        return ok, info

    return evaluate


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
            evaluate = _batched_evaluate(plan, c, margin, meter)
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
                res = {**along_axis(res, lambda x: x * period), "samples": res["margin"], "period_s": period}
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
        cfg, params, rows = _problem(plan, c, settings, plan.final_time_s, lyapunov=lyap)
        m, status, diag = run_rows(cfg, params, _batch(plan, params, rows, {}, 1, plan.fixed.get(c, {})))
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


# ----------------------------------------------------------------------------- check and outputs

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
    from tabjax.report import figures, files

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
            raise cli.UsageError(f"--baseline: cannot read {args.baseline}: {reading.one_line(exc)}") from None
        from tabjax.definitions.margins import check_baseline

        check_baseline(f"--baseline: {args.baseline}", baseline, points=points_check)
    if points_check:
        if args.out or args.write_baseline:
            raise cli.UsageError("--check reruns the baseline's points and writes nothing: --out and --write-baseline "
                                 "need a search (--check --full, or no --check)")
        from tabjax.studies.margins_check import check_points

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
