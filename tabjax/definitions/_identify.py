"""``tabjax identify``'s inputs: a log and the leaves to fit, from the command line or a
definition file, resolved into a fit problem's pieces (tabjax.studies._identify_fit.Problem).

A definition file::

    [log]
    path = "example_log.csv"                 # relative to the file
    columns = {angle_deg = "theta"}          # optional: a column of the file under another name

    [base]                                   # as in every kind (friction, channel, set, ...)
    friction = "stribeck"
    channel = ["actuator", "play"]

    [fit]                                    # leaf = {initial = v, bounds = [lo, hi]}, either optional
    "plant.m" = {initial = 0.01, bounds = [0.002, 0.05]}
    "actuator.delay_steps" = {bounds = [0, 5]}   # profiled over the integers of the range

    [identify]                               # optional
    plant_step_s = 1e-4
    segment_s = 0.25
    starts = 4
    bootstrap = 0
    seed = 0

On the command line, ``--fit LEAF`` or ``--fit LEAF=LO:HI`` (initial value: the base's, or
``--set``'s). Without bounds a positive leaf's starts are drawn within [v / 4, 4 v] and the delay
is profiled over 0..5 samples.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from tabjax.definitions import _schema as schema
from tabjax.errors import DefinitionError
from tabjax.sim import _experiments as experiments

DELAY = "actuator.delay_steps"
IDENTIFY_KEYS = {"plant_step_s": (int, float), "segment_s": (int, float), "starts": int, "bootstrap": int,
                 "seed": int, "continuity_weight": (int, float), "integrator": str}
DEFAULTS = {"segment_s": 0.25, "starts": 4, "bootstrap": 0, "seed": 0, "continuity_weight": 1.0,
            "integrator": "semi_implicit_euler"}
DEFAULT_DELAYS = (0, 5)
CONTROLLER = "afsmc"   # any sampled law: its gains are not used, only the plant, friction and channel


@dataclasses.dataclass(frozen=True)
class Spec:
    """What to identify: the log's path and column names, the base definition, the fitted
    leaves {leaf: {"initial": v or None, "bounds": [lo, hi] or None}}, and the options."""

    source: str
    log_path: Path
    columns: dict
    definition: dict
    fit: dict
    options: dict


def parse_fit_arg(item: str) -> tuple[str, dict]:
    """``LEAF`` or ``LEAF=LO:HI`` -> (leaf, {"bounds": [lo, hi] or None})."""
    leaf, sep, rng = item.partition("=")
    if not sep:
        return leaf.strip(), {}
    lo, colon, hi = rng.partition(":")
    try:
        return leaf.strip(), {"bounds": [float(lo), float(hi)]} if colon else {"initial": float(rng)}
    except ValueError:
        raise DefinitionError(f"--fit {item}: expected LEAF, LEAF=VALUE or LEAF=LO:HI") from None


def from_args(log: str, fit: list, friction: str | None, channel: str | None, sets: list, plant_step: float | None,
              segment_s: float | None, starts: int | None, bootstrap: int | None, seed: int | None) -> Spec:
    """The Spec of a command line (``tabjax identify LOG --fit ...``)."""
    base = {"friction": friction or "stribeck"}
    if channel:
        base["channel"] = channel if "," not in channel and channel in ("ideal", "hardware") else \
            [s.strip() for s in channel.split(",") if s.strip()]
    definition = {"base": base}
    for key, value in sets:
        key = key.removeprefix("base.set.")
        definition["base"].setdefault("set", {})[key] = value
    options = {k: v for k, v in (("plant_step_s", plant_step), ("segment_s", segment_s), ("starts", starts),
                                 ("bootstrap", bootstrap), ("seed", seed)) if v is not None}
    fits = dict(parse_fit_arg(item) for item in fit)
    if not fits:
        raise DefinitionError("--fit: name at least one leaf to fit (e.g. --fit plant.m)")
    return Spec("command line", Path(log), {}, definition, fits, {**DEFAULTS, **options})


def from_file(path: Path, definition: dict) -> Spec:
    """The Spec of a definition file (its [log], [base], [fit] and [identify] tables)."""
    schema.check_keys("(top level)", definition, {"log": dict, "base": dict, "fit": dict, "identify": dict,
                                                  "name": str, "description": str})
    log = schema.section(definition, "log", {"path": str, "columns": dict})
    if "path" not in log:
        raise DefinitionError("log.path: missing (the CSV or Parquet file of the log)")
    fits = definition.get("fit", {})
    if not fits:
        raise DefinitionError("fit: name at least one leaf to fit")
    for leaf, table in fits.items():
        if not isinstance(table, dict):
            raise DefinitionError(f"fit.{leaf}: must be a table {{initial = v, bounds = [lo, hi]}}, got {schema.shown(table)}")
        schema.check_keys(f"fit.{leaf}", table, {"initial": (int, float), "bounds": list})
    options = schema.section(definition, "identify", IDENTIFY_KEYS)
    base = dict(definition.get("base", {}))
    base.setdefault("friction", "stribeck")
    return Spec(str(path), path.parent / log["path"], dict(log.get("columns", {})), {"base": base}, dict(fits),
                {**DEFAULTS, **options})


def build_base(spec: Spec, period_s: float, duration_s: float):
    """(LoopConfig, Params) of the base at the log's period and the plant step."""
    base = schema.parse_base(spec.definition)
    step = spec.options.get("plant_step_s")
    if step is None:
        step = period_s / max(1, math.ceil(period_s / 1e-4 - 1e-9))
    step = schema.positive("identify.plant_step_s", step)
    ratio = period_s / step
    if step > period_s * (1 + 1e-9) or abs(ratio - round(ratio)) > 1e-6 * ratio:
        raise DefinitionError(f"--plant-step: {step:g} s must divide the log's sampling period {period_s:g} s")
    settings = experiments.Settings(control_period_s=period_s, plant_step_s=period_s / round(ratio), loop="sampled",
                                    integrator=spec.options.get("integrator", "semi_implicit_euler"))
    if base.channel is not None:
        base = dataclasses.replace(base, channel=dataclasses.replace(base.channel, control_period_s=None))
    return base.build(CONTROLLER, settings=settings, final_time_s=duration_s)


def resolve_leaves(spec: Spec, cfg, params, rows: int) -> dict:
    """{"leaves", "log_space", "initial", "lower", "upper", "delays"} for the fit; DefinitionError
    naming a leaf that does not exist or is not numeric, a bound that excludes the initial
    value, or a delay range beyond the log."""
    where = "--fit" if spec.source == "command line" else "fit"
    schema.check_channel_leaves(where, cfg, [leaf for leaf in spec.fit if leaf != DELAY])
    leaves, log_space, initial, lower, upper = [], [], [], [], []
    delays = None
    for leaf, table in spec.fit.items():
        node = schema.check_leaf(where, params, leaf, scalar=True)
        if node is None or not _numeric(node):
            raise DefinitionError(f"{where} {leaf}: not a numeric leaf (got {schema.shown(node)})")
        bounds = table.get("bounds")
        if bounds is not None and (len(bounds) != 2 or not all(map(schema.finite, bounds)) or bounds[0] >= bounds[1]):
            raise DefinitionError(f"{where} {leaf}: bounds must be [lo, hi] with lo < hi, got {schema.shown(bounds)}")
        if leaf == DELAY:
            lo, hi = (int(bounds[0]), int(bounds[1])) if bounds else DEFAULT_DELAYS
            if lo < 0 or (bounds and (lo != bounds[0] or hi != bounds[1])):
                raise DefinitionError(f"{where} {leaf}: the delay's range must be integers >= 0, got {schema.shown(bounds)}")
            if hi >= rows // 2:
                raise DefinitionError(f"{where} {leaf}: the range {lo}..{hi} samples reaches beyond the log "
                                      f"({rows} rows; at most {rows // 2 - 1})")
            delays = tuple(range(lo, hi + 1))
            continue
        value = float(table.get("initial", float(np.asarray(node))))
        if bounds is not None and not bounds[0] <= value <= bounds[1]:
            raise DefinitionError(f"{where} {leaf}: the bounds [{bounds[0]:g}, {bounds[1]:g}] exclude the initial "
                                  f"value {value:g}")
        if value == 0 and bounds is None:
            # [v / 4, 4 v] is empty, and a zero time constant, play or level is usually one that
            # must stay positive: the fit needs to be told where to look
            how = (f"{leaf}=INITIAL, --set {leaf}=V or {leaf}=LO:HI" if where == "--fit"
                   else "{ initial = V } or { bounds = [LO, HI] }")
            raise DefinitionError(f"{where} {leaf}: the initial value is 0 (the base model's); give an initial "
                                  f"value or bounds ({how})")
        positive = value > 0 and (bounds is None or bounds[0] >= 0)
        lo, hi = bounds if bounds is not None else ((value / 4, value * 4) if positive else (value - 1, value + 1))
        if positive and lo <= 0:
            lo = min(value / 4, hi / 16)
        leaves.append(leaf)
        log_space.append(positive)
        initial.append(value)
        lower.append(float(lo))
        upper.append(float(hi))
    if not leaves:
        raise DefinitionError(f"{where}: besides the delay, name at least one continuous leaf to fit")
    if delays is None:
        d = float(np.asarray(params.actuator.delay_steps))
        delays = (int(round(d)),)
    return {"leaves": tuple(leaves), "log_space": tuple(log_space), "initial": np.asarray(initial),
            "lower": np.asarray(lower), "upper": np.asarray(upper), "delays": delays}


def _numeric(node) -> bool:
    try:
        arr = np.asarray(node)
    except Exception:  # noqa: BLE001
        return False
    return arr.shape == () and arr.dtype.kind in "fiu" and arr.dtype.kind != "b"
