"""The one schema every definition file kind shares: typed key checks, ``[base]`` (the
experiment, dtype, horizon, friction and reference families, per-controller settings and fixed
leaves) and the units of leaf paths. Axes and samplers are in :mod:`tabjax.definitions.axes`;
each file kind (sweep, tune, worst, margins) adds its own tables on top.

Allowed keys come from dataclasses (:func:`keys_of`): ``[base]`` from :class:`BaseTable`, the
settings tables from :class:`tabjax.sim.experiments.Settings`, so a new field is a new key.
Errors locate the key (``base.settings.afsmc.plant_step_s``, ``axis[1].logspace``).
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import typing
from typing import Any, Optional

import numpy as np

from tabjax.errors import DefinitionError
from tabjax.model import controllers, frictions, references, sensors
from tabjax.model.frictions import mixture as friction_mixture
from tabjax.sim import channel_presets, experiments, integrators
from tabjax.sim.channel import lines_for
from tabjax.sim.loop import DTYPES, LOOPS, LoopConfig, Params, get_leaf, set_leaf
from tabjax.model.units import DEG


# categorical leaves: set by name, stored as the index of the name
CATEGORICAL = {
    "friction.family": friction_mixture.FAMILIES,
    "reference.kind": references.KINDS,
    "sensor.accel_measurement": sensors.ACCEL_MODES,
    "experiment": tuple(experiments.EXPERIMENTS),
}


# caps on sizes: a definition that asks for more is refused when it is read, before anything is
# drawn, allocated or run (the runs it would start could not end, or would not fit in memory)
MAX_POINTS = 10**7          # points of one axis; draws of one random axis, set or search
MAX_ROLLOUTS = 10**8        # rollouts of one definition (a sweep over every part and controller)
MAX_ITERATIONS = 10**6      # optimizer steps, search steps
MAX_ROLLOUT_STEPS = 10**9   # samples x plant steps per sample of one rollout (int32 step counters)


# ----------------------------------------------------------------------------- typed keys

_TYPES = {float: (int, float), int: int, str: str, bool: bool, dict: dict, list: list}


def keys_of(cls, exclude=()) -> dict:
    """{field: allowed Python types} of a dataclass, from its annotations (Optional[X] is X;
    a float field also takes an integer)."""
    hints = typing.get_type_hints(cls)
    out = {}
    for field in dataclasses.fields(cls):
        if field.name in exclude:
            continue
        kind = hints[field.name]
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if typing.get_origin(kind) is typing.Union:
            kind = args[0]
        kind = typing.get_origin(kind) or kind
        out[field.name] = _TYPES.get(kind, kind)
    return out


def check_keys(where: str, table: dict, allowed: dict) -> None:
    """DefinitionError for an unknown key (with the nearest allowed one) or a value of the wrong
    type; ``allowed`` maps key -> type or tuple of types (booleans are never numbers)."""
    if not isinstance(table, dict):
        raise DefinitionError(f"{where}: must be a table, got {type(table).__name__} {table!r}")
    for key, value in table.items():
        if key not in allowed:
            hint = difflib.get_close_matches(key, list(allowed), n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise DefinitionError(f"{where}: unknown key {key!r}{extra}; allowed: {', '.join(allowed)}")
        kinds = allowed[key]
        kinds = kinds if isinstance(kinds, tuple) else (kinds,)
        if isinstance(value, bool) and bool not in kinds:
            raise DefinitionError(f"{where}.{key}: must be {' or '.join(k.__name__ for k in kinds)}, got a boolean")
        if not isinstance(value, kinds):
            raise DefinitionError(f"{where}.{key}: must be {' or '.join(k.__name__ for k in kinds)}, "
                                  f"got {type(value).__name__} {value!r}")


def section(d: dict, name: str, allowed: dict) -> dict:
    """The table ``d[name]`` (empty if absent), its keys checked."""
    table = d.get(name, {})
    check_keys(name, table, allowed)
    return table


def choice(where: str, value, allowed) -> None:
    """DefinitionError unless ``value`` is one of ``allowed`` (with the nearest one as a hint)."""
    if value not in allowed:
        hint = difflib.get_close_matches(str(value), [str(a) for a in allowed], n=1)
        extra = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise DefinitionError(f"{where}: must be one of {', '.join(map(str, allowed))}; got {value!r}{extra}")


def finite(value) -> bool:
    """True for a number (not a boolean) that is finite as a float: an integer too large for a
    float (TOML integers have any size) is not."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def shown(value) -> str:
    """``repr(value)`` for a one-line message, an integer too large for a float by its size."""
    if isinstance(value, int) and not isinstance(value, bool) and not finite(value):
        return f"{'-' if value < 0 else ''}an integer of {int(value.bit_length() * math.log10(2)) + 1} digits"
    return repr(value)


def cap(n: int) -> str:
    """A cap as a reader writes it: 10^7, not 10000000."""
    exponent = round(math.log10(n))
    return f"10^{exponent}" if 10**exponent == n else f"{n:,}"


def number(where: str, value, lo=None, hi=None, lo_open: bool = False) -> float:
    """A finite number, optionally >= lo (> lo when lo_open) and <= hi."""
    if not finite(value):
        raise DefinitionError(f"{where}: must be a finite number, got {shown(value)}")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise DefinitionError(f"{where}: must be {'>' if lo_open else '>='} {lo:g}, got {value:g}")
    if hi is not None and value > hi:
        raise DefinitionError(f"{where}: must be <= {hi:g}, got {value:g}")
    return float(value)


def positive(where: str, value) -> float:
    """A finite number > 0."""
    if not finite(value) or value <= 0:
        raise DefinitionError(f"{where}: must be a finite number > 0, got {shown(value)}")
    return float(value)


SPEC_METRICS = ("settling_time_s", "overshoot_deg", "final_error_deg", "itae", "iae", "max_error_after_3s_deg")


def spec_table(d: dict) -> dict:
    """The ``[spec]`` of a comparison or a sweep: metric -> upper bound, each metric one of
    SPEC_METRICS and each bound a finite number > 0 (a DefinitionError line naming
    ``spec.<key>`` otherwise). A rollout meets it when it is valid and within every bound
    (:func:`tabjax.report.stats.meets_spec`)."""
    table = d.get("spec", {})
    if not isinstance(table, dict):
        raise DefinitionError(f"spec: must be a table of metric = upper bound; metrics: {', '.join(SPEC_METRICS)}")
    out = {}
    for key, value in table.items():
        if key not in SPEC_METRICS:
            hint = difflib.get_close_matches(key, SPEC_METRICS, n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise DefinitionError(f"spec.{key}: unknown metric{extra}; allowed: {', '.join(SPEC_METRICS)}")
        if not finite(value) or value <= 0:
            raise DefinitionError(f"spec.{key}: must be a finite number > 0 (the metric's upper bound), "
                                  f"got {shown(value)}")
        out[key] = float(value)
    return out


def integer(where: str, value, lo: int = 1, hi: Optional[int] = None, what: str = "") -> int:
    """An integer >= lo (and <= hi: ``what`` says what the cap bounds)."""
    if not isinstance(value, int) or isinstance(value, bool) or value < lo:
        raise DefinitionError(f"{where}: must be an integer >= {lo}, got {shown(value)}")
    if hi is not None and value > hi:
        raise DefinitionError(f"{where}: must be at most {cap(hi)} ({what or 'the maximum'}), got {shown(value)}")
    return value


def seed_of(d: dict) -> int:
    """The top-level ``seed`` (default 0), an integer >= 0."""
    return integer("seed", d.get("seed", 0), 0)


def names_list(where: str, names, allowed, what: str) -> list:
    """A non-empty list of distinct names out of ``allowed``."""
    if not isinstance(names, list) or not names:
        raise DefinitionError(f"{where}: must name at least one {what}; allowed: {', '.join(map(str, allowed))}")
    for name in names:
        choice(where, name, list(allowed))
    for name in names:
        if names.count(name) > 1:
            raise DefinitionError(f"{where}: {name!r} is named twice")
    return names


def controller_ref(where: str, ref) -> str:
    """The registered name of one controller reference (a name, ``file.py:ATTR`` relative to the
    definition file, ``module:ATTR``): :mod:`tabjax.model.components`."""
    if not isinstance(ref, str):
        raise DefinitionError(f"{where}: must be a controller name or a 'file.py:ATTR' / 'module:ATTR' reference, "
                              f"got {shown(ref)}")
    try:
        return controllers.resolve(ref)
    except ValueError as exc:
        raise DefinitionError(f"{where}: {exc}") from None


def controller_names(d: dict, key: str = "controllers", default=None) -> list:
    """The controllers a definition names (a non-empty list of distinct references), as their
    registered names."""
    names = d.get(key, list(default if default is not None else controllers.PAPER_ORDER))
    if not isinstance(names, list) or not names:
        raise DefinitionError(f"{key}: must name at least one controller; allowed: {', '.join(controllers.CONTROLLERS)} "
                              "or 'file.py:ATTR' / 'module:ATTR' references")
    resolved = [controller_ref(f"{key}[{i}]", ref) for i, ref in enumerate(names)]
    for name in resolved:
        if resolved.count(name) > 1:
            raise DefinitionError(f"{key}: {name!r} is named twice")
    return resolved


def quick_table(d: dict, defaults: dict, zero_allowed=()) -> dict:
    """The ``[quick]`` table over its defaults (its keys are the defaults' keys): integers >= 1
    and numbers > 0 (>= 0 for the keys in ``zero_allowed``)."""
    allowed = {k: ((int, float) if isinstance(v, float) else type(v)) for k, v in defaults.items()}
    table = section(d, "quick", allowed)
    for key, value in table.items():
        if isinstance(defaults[key], float):
            number(f"quick.{key}", value, 0, lo_open=key not in zero_allowed)
        elif isinstance(defaults[key], int):
            integer(f"quick.{key}", value, 0 if key in zero_allowed else 1)
    return {**defaults, **table}


# ----------------------------------------------------------------------------- units of leaves

def internal_path(leaf: str, params=None) -> str:
    """Degree aliases: ``*_deg`` -> ``*_rad`` and ``*_deg_s`` -> ``*_rad_s`` (values converted),
    only where the path as written is not a leaf of ``params`` itself (the fuzzy sets' own leaves
    are in degrees: ``gains.fuzzy.alpha_sigma_deg`` is that leaf, not an alias)."""
    if params is not None and _exists(params, leaf):
        return leaf
    if leaf.endswith("_deg_s"):
        return leaf[: -len("_deg_s")] + "_rad_s"
    if leaf.endswith("_deg"):
        return leaf[: -len("_deg")] + "_rad"
    return leaf


# units of leaves whose names do not end in one (the rest follow their suffix, LEAF_SUFFIX_UNITS)
LEAF_UNITS = {
    "plant.m": "kg", "plant.E": "Pa", "plant.D": "m", "plant.L": "m", "nominal.m": "kg", "nominal.E": "Pa",
    "nominal.D": "m", "nominal.L": "m", "friction.amplitude": "N", "friction.offset": "N",
    "disturbance.magnitude": "N", "friction.scale": "1", "channel.sheath.friction_coefficient": "1",
    "actuator.gain": "1", "actuator.delay_steps": "control periods",
}
LEAF_SUFFIX_UNITS = (("_deg_s", "deg/s"), ("_rad_s", "rad/s"), ("_N_s", "N/s"), ("_1_s", "1/s"), ("_deg", "deg"),
                     ("_rad", "rad"), ("_N", "N"), ("_s", "s"), ("_ratio", "1"), ("_samples", "samples"),
                     ("_steps", "steps"))


def leaf_unit(leaf: str) -> str | None:
    """The unit of a leaf path as reported in outputs ("1" for a ratio; None when unknown, e.g.
    a categorical leaf, a PRNG key or a user component's leaf without a unit suffix)."""
    if leaf in LEAF_UNITS:
        return LEAF_UNITS[leaf]
    for suffix, unit in LEAF_SUFFIX_UNITS:
        if leaf.endswith(suffix):
            return unit
    return None


def _exists(params, leaf: str) -> bool:
    try:
        get_leaf(params, leaf)
    except ValueError:
        return False
    return True


def to_internal(leaf: str, values: np.ndarray, params=None) -> np.ndarray:
    """Values of ``leaf`` in internal units (degrees -> radians for the degree aliases)."""
    return values * DEG if internal_path(leaf, params) != leaf else values


def check_leaf(where: str, params: Params, leaf: str, scalar: bool = False):
    """The value of ``leaf`` in ``params`` (None for a categorical leaf); DefinitionError unless
    it names a leaf (with ``scalar``, one that holds one number, not a list of them)."""
    if leaf == "experiment":
        return None
    if not leaf.isprintable():
        raise DefinitionError(f"{where}: {leaf!r} is not a parameter path")
    try:
        node = get_leaf(params, internal_path(leaf, params))
    except ValueError as exc:
        raise DefinitionError(f"{where}: {exc}") from None
    if leaf in CATEGORICAL:
        return None
    if hasattr(node, "_fields"):
        raise DefinitionError(f"{where}: {leaf!r} is a group of parameters ({', '.join(node._fields)}), not a leaf")
    if scalar and isinstance(node, (tuple, list)) and not leaf.endswith("key"):  # (a PRNG key is one leaf)
        raise DefinitionError(f"{where}: {leaf!r} holds a list of {len(node)} values, not one number; "
                              "set the whole list in [base.set]")
    return node


def check_scalar(where: str, leaf: str, value) -> None:
    """DefinitionError unless ``value`` is a valid value of ``leaf`` (a name of a categorical
    leaf, a finite number otherwise)."""
    if leaf in CATEGORICAL:
        choice(where, value, CATEGORICAL[leaf])
    elif not finite(value):
        raise DefinitionError(f"{where}: must be a finite number, got {shown(value)}")


def flatten(table: dict, prefix: str = "") -> dict:
    """{"gains": {"a": 1}} and {"gains.a": 1} both -> {"gains.a": 1} (--set writes nested keys)."""
    out = {}
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, path + "."))
        else:
            out[path] = value
    return out


def apply_fixed(where: str, params: Params, fixed: dict) -> Params:
    """``params`` with the leaves of ``fixed`` ({leaf: number, list of numbers or category}) set:
    a number for a leaf that holds one, a list of as many numbers for a leaf that holds a list."""
    for leaf, value in fixed.items():
        key = f"{where}.{leaf}" if leaf.isprintable() else f"{where}: {leaf!r}"
        if leaf == "experiment":
            raise DefinitionError(f"{key}: the experiment is [base] experiment (or an axis), not a fixed leaf")
        if leaf in CATEGORICAL:
            choice(key, value, CATEGORICAL[leaf])
            value = CATEGORICAL[leaf].index(value)
        node = check_leaf(where, params, leaf)
        if isinstance(node, (tuple, list)):
            if not isinstance(value, list) or len(value) != len(node) or not all(map(finite, value)):
                raise DefinitionError(f"{key}: must be a list of {len(node)} finite numbers, got {shown(value)}")
        elif not finite(value):
            raise DefinitionError(f"{key}: must be a finite number, got {shown(value)}")
        values = np.asarray(value, float)
        params = set_leaf(params, internal_path(leaf, params), to_internal(leaf, values, params) if values.ndim == 0
                          else tuple(to_internal(leaf, values, params)))
    return params


# ----------------------------------------------------------------------------- [base]

@dataclasses.dataclass(frozen=True)
class BaseTable:
    """The keys of ``[base]``: what every rollout of a definition shares.

    experiment: one of the paper's experiments (its reference, friction, horizon, disturbance);
    final_time_s: the horizon [s]; dtype: float32 or float64; accel_measurement: how the
    controller's acceleration is measured (sampled loops); reference, friction: the families,
    if not the experiment's (``mixture`` selects one per rollout by a leaf); sensor_noise: add
    the sensor's noise (sampled loops); disturbance: include the disturbance pulse; settings:
    per controller, a table of Settings fields (control_period_s, plant_step_s, integrator,
    loop, startup_steps, startup_growth); channel: the input channel, a preset (``"ideal"``,
    ``"hardware"``) or a list of stage names (``["actuator", "play"]``); set: fixed leaf values, ``"plant.m" = 0.012``, or for
    one controller only under its name, ``afsmc."gains.a" = 3``."""

    experiment: str = "tracking_step"
    final_time_s: Optional[float] = None
    dtype: str = "float64"
    accel_measurement: str = "ideal"
    reference: Optional[str] = None
    friction: Optional[str] = None
    sensor_noise: bool = False
    disturbance: Optional[bool] = None
    channel: Optional[str] = None
    settings: dict = dataclasses.field(default_factory=dict)
    set: dict = dataclasses.field(default_factory=dict)


BASE_KEYS = {**keys_of(BaseTable), "channel": (str, list)}  # a preset's name or a list of stage names
SETTINGS_KEYS = keys_of(experiments.Settings, exclude=("dtype", "accel_measurement"))


@dataclasses.dataclass(frozen=True)
class Base:
    """A resolved ``[base]``: the experiment structure every rollout is built on, and how each
    controller runs it."""

    experiment: str                 # the experiment named in the file
    structure: experiments.Experiment
    dtype: str
    accel_measurement: str
    final_time_s: float
    sensor_noise: bool
    settings_table: dict            # controller -> {Settings field: value}
    fixed: dict                     # flattened base.set: leaf -> value, or "<controller>.<leaf>"
    channel: Any = None             # a ChannelPreset (tabjax.sim.channel_presets)

    def settings(self, controller: str, dtype: Optional[str] = None) -> experiments.Settings:
        """The controller's converged settings with the file's overrides."""
        table = self.settings_table.get(controller, {})
        paper = experiments.settings_for(controller)
        if self.channel is not None:  # the channel's control rate, under the file's own settings
            paper = experiments.with_control_period(paper, self.channel.control_period_s)
        return dataclasses.replace(
            paper, dtype=dtype or self.dtype, accel_measurement=self.accel_measurement,
            **{k: (float(v) if SETTINGS_KEYS[k] == (int, float) else v) for k, v in table.items()})

    def fixed_for(self, controller: str) -> dict:
        """The fixed leaves that apply to ``controller``: the common ones, then its own."""
        names = set(controllers.CONTROLLERS)
        common = {k: v for k, v in self.fixed.items() if k.split(".")[0] not in names}
        own = {k.split(".", 1)[1]: v for k, v in self.fixed.items() if k.split(".")[0] == controller}
        return {**common, **own}

    def build(self, controller: str, *, settings: Optional[experiments.Settings] = None,
              structure: Optional[experiments.Experiment] = None,
              final_time_s: Optional[float] = None) -> tuple[LoopConfig, Params]:
        """(LoopConfig, Params) of ``controller`` on the base, with the fixed leaves set. Sensor
        noise is a sampled-data notion: continuous-time laws see the exact state."""
        settings = settings or self.settings(controller)
        noisy = self.sensor_noise and settings.loop == "sampled"
        tf = self.final_time_s if final_time_s is None else final_time_s
        check_steps(f"base.settings.{controller}", tf, settings)
        try:
            cfg, params = experiments.build(structure or self.structure, controller, settings, final_time_s=tf,
                                            sensor_noise=noisy, channel=self.plain_channel())
        except ValueError as exc:  # (the settings: a plant step that does not divide the period, a loop)
            raise DefinitionError(f"base.settings.{controller}: {exc}") from None
        fixed = self.fixed_for(controller)
        check_channel_leaves("base.set", cfg, fixed)
        params = apply_fixed("base.set", params, fixed)
        return lines_for(cfg, params), params

    def plain_channel(self):
        """The channel preset without its control rate (the settings already carry it)."""
        return None if self.channel is None else dataclasses.replace(self.channel, control_period_s=None)


def check_channel_leaves(where: str, cfg: LoopConfig, leaves) -> None:
    """DefinitionError for a ``channel.<kind>.*`` leaf whose kind of stage the channel does not
    run (its value would change nothing)."""
    from tabjax.model import channel

    kinds = {channel.get(n).kind for n in cfg.channel}
    for leaf in leaves:
        parts = leaf.split(".")
        if parts[0] == "channel" and len(parts) > 1 and parts[1] not in kinds:
            raise DefinitionError(f"{where}: {leaf!r} sets the {parts[1]} stage, which this channel does not run "
                                  f"(stages: {', '.join(cfg.channel) or 'none'}); name one in [base] channel")


def check_steps(where: str, final_time_s: float, settings: experiments.Settings) -> None:
    """DefinitionError if one rollout would take more than MAX_ROLLOUT_STEPS plant steps (checked
    before anything counts them: the count may not even fit a float)."""
    per_period = settings.control_period_s / settings.plant_step_s
    if not per_period <= MAX_ROLLOUT_STEPS:
        raise DefinitionError(f"{where}: control_period_s / plant_step_s = {settings.control_period_s:g} s / "
                              f"{settings.plant_step_s:g} s is {per_period:.3g} plant steps per period; at most "
                              f"{cap(MAX_ROLLOUT_STEPS)}")
    steps = final_time_s / settings.plant_step_s + settings.startup_steps
    if not steps <= MAX_ROLLOUT_STEPS:
        raise DefinitionError(f"{where}: final_time_s = {final_time_s:g} s in plant steps of {settings.plant_step_s:g} s "
                              f"is {steps:.3g} steps per rollout; at most {cap(MAX_ROLLOUT_STEPS)} (shorten the "
                              "horizon or lengthen the steps)")


def check_settings(where: str, table: dict) -> None:
    """The values of a settings table (its keys and types already checked): periods > 0, a known
    integrator and loop, startup_steps >= 0 and startup_growth in (1, 2]."""
    for key in ("control_period_s", "plant_step_s"):
        if key in table:
            positive(f"{where}.{key}", table[key])
    if "integrator" in table:
        choice(f"{where}.integrator", table["integrator"], list(integrators.INTEGRATORS))
    if "loop" in table:
        choice(f"{where}.loop", table["loop"], list(LOOPS))
    if "startup_steps" in table:
        integer(f"{where}.startup_steps", table["startup_steps"], 0, MAX_ROLLOUT_STEPS, "steps per rollout")
    if "startup_growth" in table:
        number(f"{where}.startup_growth", table["startup_growth"], 1, 2, lo_open=True)


def family_params(reference: str, exp: experiments.Experiment) -> Any:
    """The reference parameters of ``exp`` in the family ``reference`` (the mixture holds them)."""
    if reference == exp.reference:
        return exp.reference_params
    if reference == "mixture":
        return references.MixtureParams(kind=references.kind_index(exp.reference),
                                        **{exp.reference: exp.reference_params})
    return references.get(reference).params_type()


def friction_params(friction: str, exp: experiments.Experiment) -> Any:
    """The friction parameters of ``exp`` in the family ``friction`` (defaults for another one)."""
    if friction == exp.friction:
        return exp.friction_params
    if friction == "mixture":
        extra = {exp.friction: exp.friction_params} if exp.friction_params is not None else {}
        return friction_mixture.MixtureParams(family=friction_mixture.family_index(exp.friction), **extra)
    return None


def parse_base(d: dict, *, quick_final_time_s: Optional[float] = None, swept_experiments: Optional[list] = None,
               families: Optional[list] = None, exclude=()) -> Base:
    """Resolve ``[base]``. ``swept_experiments``: the experiments an ``experiment`` axis takes
    (the reference becomes the mixture, the friction their common family); ``families``: the
    friction families this file kind allows; ``exclude``: keys this file kind does not take."""
    allowed = {k: v for k, v in BASE_KEYS.items() if k not in exclude}
    base = section(d, "base", allowed)
    name = base.get("experiment", "tracking_step")
    choice("base.experiment", name, list(experiments.EXPERIMENTS))
    exp = experiments.get(name)
    dtype = base.get("dtype", "float64")
    choice("base.dtype", dtype, DTYPES)
    accel = base.get("accel_measurement", "ideal")
    choice("base.accel_measurement", accel, sensors.ACCEL_MODES)
    tf = positive("base.final_time_s", base.get("final_time_s", exp.final_time_s))
    if quick_final_time_s is not None:
        tf = min(tf, float(quick_final_time_s))
    uses_experiment = swept_experiments is not None
    common = experiments.common_friction(swept_experiments) if swept_experiments else "mixture"
    reference = base.get("reference", "mixture" if uses_experiment else exp.reference)
    friction = base.get("friction", common if uses_experiment else exp.friction)
    choice("base.reference", reference, list(references.MODELS))
    if isinstance(friction, str) and ":" in friction and families is None:  # a user's friction family
        try:
            friction = frictions.resolve(friction)
        except ValueError as exc:
            raise DefinitionError(f"base.friction: {exc}") from None
    choice("base.friction", friction, list(families if families is not None else frictions.MODELS))
    if uses_experiment and (reference != "mixture" or friction not in ("mixture", common)):
        raise DefinitionError(f"base: an 'experiment' axis needs reference = 'mixture' and friction = "
                              f"'mixture'{f' or {common!r}' if common != 'mixture' else ''}")
    disturbance = bool(base.get("disturbance", exp.disturbance or uses_experiment))
    structure = dataclasses.replace(exp, reference=reference, friction=friction, disturbance=disturbance,
                                    reference_params=family_params(reference, exp),
                                    friction_params=friction_params(friction, exp))
    settings = base.get("settings", {})
    for key, table in settings.items():
        choice("base.settings", key, list(controllers.CONTROLLERS))
        check_keys(f"base.settings.{key}", table, SETTINGS_KEYS)
        check_settings(f"base.settings.{key}", table)
    fixed = flatten(base.get("set", {}))
    for key in fixed:
        if key in controllers.CONTROLLERS:
            raise DefinitionError(f"base.set.{key}: must be a table of leaf = value (the fixed leaves of {key}), "
                                  f"got {shown(fixed[key])}")
    channel = None
    if "channel" in base:
        spec = base["channel"]
        if isinstance(spec, list) and not all(isinstance(x, str) for x in spec):
            raise DefinitionError(f"base.channel: must be a preset name or a list of stage names, got {shown(spec)}")
        try:
            channel = channel_presets.resolve(spec)
        except ValueError as exc:
            raise DefinitionError(f"base.{exc}") from None
    return Base(name, structure, dtype, accel, tf, bool(base.get("sensor_noise", False)), settings, fixed, channel)
