"""Input validation outside jit: a bad value raises ValueError naming the field and its range."""
from __future__ import annotations

import numpy as np
import jax

from tabjax.model.frictions import mixture
from tabjax.model import channel as channel_models, controllers
from tabjax.model import channel
from tabjax.model import frictions


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _values(x):
    return np.asarray(x, dtype=float)


def _paths(tree, prefix=""):
    """(dotted path, leaf) for every leaf of a tree of NamedTuples (tuple fields are one leaf)."""
    if hasattr(tree, "_fields"):
        for name in tree._fields:
            yield from _paths(getattr(tree, name), f"{prefix}{name}." )
    elif isinstance(tree, dict):
        for name, value in tree.items():
            yield from _paths(value, f"{prefix}{name}.")
    else:
        yield prefix[:-1], tree


def require(field: str, value, *, gt=None, ge=None, lt=None, unit: str = ""):
    """Raise ValueError unless every element of ``value`` is finite and within the bounds."""
    if not _is_concrete(value):
        return
    v = _values(value)
    suffix = f" {unit}" if unit else ""
    shown = f"{v.item():g}" if v.size == 1 else f"values from {np.nanmin(v):g} to {np.nanmax(v):g}"
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{field}: must be finite, got {shown}")
    bounds = []
    if gt is not None:
        bounds.append((np.all(v > gt), f"> {gt:g}"))
    if ge is not None:
        bounds.append((np.all(v >= ge), f">= {ge:g}"))
    if lt is not None:
        bounds.append((np.all(v < lt), f"< {lt:g}"))
    for ok, text in bounds:
        if not ok:
            allowed = " and ".join(t for _, t in bounds)
            raise ValueError(f"{field}: must be {allowed}{suffix}, got {shown}")


def validate_params(params, cfg=None) -> None:
    """Check a Params pytree: positive physical parameters, alpha(0) inside the valid range,
    positive period and horizon, finite values everywhere (only concrete values are checked);
    with the LoopConfig ``cfg``, also what only the structure decides (the actuator delay fits
    the delay line)."""
    for path, leaf in _paths(params):
        if path.endswith("key") or leaf is None or (isinstance(leaf, tuple) and not leaf):
            continue
        require(path, leaf)
    units = {"m": "kg", "E": "Pa", "D": "m", "L": "m"}
    for model in ("plant", "nominal"):
        for name, unit in units.items():
            require(f"{model}.{name}", getattr(getattr(params, model), name), gt=0.0, unit=unit)
    lim = params.limits
    require("limits.alpha_min_rad", lim.alpha_min_rad, gt=0.0, unit="rad")
    if _is_concrete(lim.alpha_min_rad) and _is_concrete(params.initial.alpha_rad):
        amin = float(np.max(_values(lim.alpha_min_rad)))
        amax = float(np.min(_values(lim.alpha_max_rad)))
        require("initial.alpha_rad", params.initial.alpha_rad, gt=amin, lt=amax,
                unit=f"rad (alpha_min = {np.degrees(amin):g} deg)")
    require("timing.control_period_s", params.timing.control_period_s, gt=0.0, unit="s")
    require("timing.final_time_s", params.timing.final_time_s, gt=0.0, unit="s")
    require("actuator.gain", params.actuator.gain, gt=0.0, unit="(dimensionless)")
    require("actuator.delay_steps", params.actuator.delay_steps, ge=0.0, unit="samples")
    delay = params.actuator.delay_steps
    if _is_concrete(delay):
        values = _values(delay)
        if not np.all(values == np.round(values)):
            raise ValueError(f"actuator.delay_steps: must be a whole number of samples, got {values.tolist()}")
        longest = getattr(cfg, "max_delay_steps", None)
        if longest is not None and np.any(values > longest):
            raise ValueError(f"actuator.delay_steps: must be <= LoopConfig.max_delay_steps = {longest} (the length of "
                             f"the delay line; 0 has none), got {values.max():g}: tabjax.simulate sizes the line from "
                             f"the values; for rollout, build(..., max_delay_steps={int(values.max())})")
    acc = params.sensor.accel_measurement
    if _is_concrete(acc) and not np.all(np.isin(_values(acc), (0, 1))):
        raise ValueError("sensor.accel_measurement: must be 0 (ideal) or 1 (backward_difference)")
    if hasattr(params.gains, "boundary_layer"):
        require("gains.boundary_layer", params.gains.boundary_layer, gt=0.0, unit="rad/s")
    if hasattr(params.gains, "law"):  # a switch between laws (tabjax.model.controllers.switch)
        law, count = params.gains.law, len(params.gains._fields) - 1
        if _is_concrete(law) and not np.all(np.isin(np.asarray(law), np.arange(count))):
            raise ValueError(f"gains.law: must be an integer in [0, {count - 1}] (index into "
                             f"{', '.join(params.gains._fields[1:])}), got {np.asarray(law).tolist()}")
    for name, unit in (("drive_time_constant_s", "s"), ("drive_force_limit_N", "N")):  # a drive model's beliefs
        if hasattr(params.gains, name):
            require(f"gains.{name}", getattr(params.gains, name), ge=0.0, unit=unit)
    if hasattr(params.gains, "r"):
        require("gains.r", params.gains.r, gt=0.0, unit="1/N^2")
    _check_friction("friction", params.friction)
    family = getattr(cfg, "friction_family", "")
    if family and _is_concrete(params.friction.family):
        found = set(np.unique(_values(params.friction.family)).astype(int).tolist()) - {mixture.family_index(family)}
        if found:  # the program computes one family's force: rows of another would be silently wrong
            raise ValueError(f"friction.family: a program restricted to {family!r} (LoopConfig.friction_family) "
                             f"got rows of {', '.join(mixture.FAMILIES[i] for i in sorted(found) if 0 <= i < len(mixture.FAMILIES))}")
    _check_channel(params.channel, cfg)
    _check_requires(cfg)


def _check_requires(cfg) -> None:
    """ValueError where the loop lacks a stage whose measurement the controller reads."""
    if cfg is None or not getattr(cfg, "controller", None):
        return
    ctrl = controllers.get(cfg.controller)
    kinds = {channel_models.get(n).kind for n in getattr(cfg, "channel", ())}
    for kind in ctrl.requires:
        if kind not in kinds or cfg.loop != "sampled":
            raise ValueError(f"controller {ctrl.name}: reads the {kind} stage's measurement (Measurement.drive_force): "
                             f"it needs a sampled loop whose channel names the {kind} stage "
                             f"(e.g. channel = \"hardware\" or [\"{kind}\"]), got "
                             f"{', '.join(cfg.channel) or 'no stage'} in a {cfg.loop} loop")


def _whole(field: str, value, lo: int, hi=None, hi_name: str = "") -> None:
    """ValueError unless every value is a whole number >= lo (and <= hi)."""
    if not _is_concrete(value):
        return
    v = _values(value)
    if not np.all(np.isfinite(v)) or not np.all(v == np.round(v)) or np.any(v < lo):
        bad = v[~(np.isfinite(v) & (v == np.round(v)) & (v >= lo))]
        raise ValueError(f"{field}: must be a whole number >= {lo}, got {bad.flat[0]:g}"
                         + (f" (and {bad.size - 1} more)" if bad.size > 1 else ""))
    if hi is not None and np.any(v > hi):
        raise ValueError(f"{field}: must be <= {hi_name} = {hi}, got {v.max():g}"
                         + (f": tabjax.simulate sizes the line from the values; for rollout, "
                            f"build(..., max_latency_steps={int(v.max())})" if "latency" in field else ""))


def _check_channel(node, cfg=None) -> None:
    """Each channel slot's ranges (every slot whose params are a stage's, used or not), and what
    only the structure decides: the latency fits the latency line."""
    for kind in channel.KINDS:
        slot = getattr(node, kind)
        for stage in channel.STAGES.values():
            if stage.kind != kind or not isinstance(slot, stage.params_type):
                continue
            for field in stage.positive:
                require(f"channel.{kind}.{field}", getattr(slot, field), gt=0.0)
            for field in stage.nonnegative:
                require(f"channel.{kind}.{field}", getattr(slot, field), ge=0.0)
            if stage.name == "actuator" and _is_concrete(slot.rate_limit_N_s) and _is_concrete(slot.time_constant_s):
                if np.any((_values(slot.rate_limit_N_s) > 0) & (_values(slot.time_constant_s) <= 0)):
                    raise ValueError("channel.actuator.rate_limit_N_s: a rate limit acts through the lag; it needs "
                                     "channel.actuator.time_constant_s > 0")
            if stage.name == "backlash_like" and _is_concrete(slot.c_h) and _is_concrete(slot.b_h):
                if np.any(_values(slot.c_h) <= _values(slot.b_h)):
                    raise ValueError(f"channel.transmission.c_h: must be > b_h (c_h > b_h > 0), got c_h = "
                                     f"{np.min(_values(slot.c_h)):g}, b_h = {np.max(_values(slot.b_h)):g}")
            if stage.name == "bouc_wen":
                require("channel.transmission.n", slot.n, ge=1.0)
                require("channel.transmission.alpha_bw", slot.alpha_bw, ge=0.0)
                if _is_concrete(slot.alpha_bw) and np.any(_values(slot.alpha_bw) > 1):
                    raise ValueError(f"channel.transmission.alpha_bw: must be in [0, 1], got {np.max(_values(slot.alpha_bw)):g}")
            if stage.name == "sensing":
                _whole("channel.sensing.period_samples", slot.period_samples, 1)
                uses = cfg is not None and "sensing" in getattr(cfg, "channel", ())
                longest = cfg.max_latency_steps if uses else None
                _whole("channel.sensing.latency_samples", slot.latency_samples, 0, longest,
                       "LoopConfig.max_latency_steps (the length of the latency line)")
            if stage.name == "force_sensing":
                uses = cfg is not None and "force_sensing" in getattr(cfg, "channel", ())
                for field, lo in (("period_samples", 1), ("latency_samples", 0)):
                    value = getattr(slot, field)
                    if _is_concrete(value):  # -1: the tip sensing's
                        value = np.where(_values(value) == -1, lo, _values(value))
                    _whole(f"channel.force_sensing.{field} (or -1: the tip sensing's)", value, lo,
                           cfg.max_latency_steps if uses and field == "latency_samples" else None,
                           "LoopConfig.max_latency_steps (the length of the latency line)")


def _check_friction(prefix: str, node) -> None:
    """The friction family's ``positive`` fields (the mixture's families, each under its name)."""
    for model in frictions.MODELS.values():
        if model.positive and isinstance(node, model.params_type):
            for field in model.positive:
                require(f"{prefix}.{field}", getattr(node, field), gt=0.0)
            return
    for field in getattr(node, "_fields", ()):
        child = getattr(node, field)
        if hasattr(child, "_fields"):
            _check_friction(f"{prefix}.{field}", child)
