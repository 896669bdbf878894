"""The margins' candidates evaluated: a margin's rollouts built (:func:`prepare`: the declared
experiments at the perturbed leaf values, the fixed leaves of [base.set] applied), run in one
batch (:func:`run_rows`), judged against the controller's specification (:func:`passes`) and
explained (:func:`decisions`); :func:`batched_evaluate` is what the search calls."""
from __future__ import annotations

import dataclasses

import jax
import numpy as np

from tabjax.definitions import _schema as schema
from tabjax.definitions._margins import BY_NAME, CHANNEL_NEUTRAL, STAGES, Margin, MarginsPlan, fixed_stages, stages_for
from tabjax.model import channel as channel_models
from tabjax._util import progress as report_progress
from tabjax.sim import _batch as batch, _experiments as experiments
from tabjax.sim._channel import lines_for
from tabjax.sim._loop import get_leaf, set_leaf
from tabjax.sim._metrics import STATUS_NAMES


PERTURBED = ("plant.m", "plant.E", "friction.amplitude", "actuator.gain", "actuator.delay_steps",
             "timing.control_period_s")


def problem(plan: MarginsPlan, controller: str, settings, tf: float, max_delay: int = 0, lyapunov: bool = False,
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
    per config (tabjax.sim._batch.run_batch), so every margin of a controller that keeps the config
    reuses it."""
    paths = tuple(sorted(rows))
    return batch.run_batch(params, tuple(rows[k] for k in paths), cfg=cfg, paths=paths, outputs=batch.with_diagnostics)


def candidate_rows(plan: MarginsPlan, params, rows, overrides: dict, n_values: int, fixed: dict | None = None) -> dict:
    """Rows: every candidate value x every experiment. Perturbed leaves take their base value
    unless ``overrides`` gives per-candidate values; a leaf fixed in [base.set] (``fixed``) that
    lies under an experiment's rows (its reference, friction, the LQR's linearisation angle)
    keeps its fixed value in every row."""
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
    cfg, params, rows = problem(plan, controller, settings, tf, max_delay=max_delay, stages=stages,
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
    return cfg, params, candidate_rows(plan, params, rows, overrides, len(values), fixed)


def _evaluate(plan: MarginsPlan, controller: str, margin: Margin, values: np.ndarray, horizon_period=None):
    """(pass per candidate value, per-rollout metrics, status) for candidate values of a margin
    (:func:`decisions` of the metrics and status: what decided each). On the control-period axis
    every candidate runs the step count of ``horizon_period`` (default: the smallest candidate)."""
    cfg, params, rows = prepare(plan, controller, margin, values, horizon_period)
    m, status, _ = run_rows(cfg, params, rows)
    m = {k: np.asarray(v) for k, v in m.items()}
    ok = passes(plan, controller, m, status).reshape(len(values), len(plan.experiments)).all(axis=1)
    return ok, m, np.asarray(status)


def batched_evaluate(plan: MarginsPlan, controller: str, margin: Margin, meter=None):
    """``evaluate(values, to_axis) -> (passes, decisions)`` for one margin, in batches of ``points``
    (the last padded) so that every call reuses one compiled program; on the control-period axis
    the step count is its smallest period's, or beyond the first failure found that failure's
    (a candidate of period T runs n T >= tf: metrics over [0, tf], validity over the whole run);
    ``meter``, a tabjax._util.progress.Progress, shows each batch."""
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
