"""The one schema every definition file kind shares: ``[base]`` (the experiment, dtype,
horizon, friction and reference families, per-controller settings and fixed leaves), on the
validator kit (:mod:`tabjax.definitions._validators`) and the leaf paths and their units
(:mod:`tabjax.definitions._leaves`), whose names it re-exports: ``schema.integer``,
``schema.check_leaf`` and the rest. Axes and samplers are in :mod:`tabjax.definitions._axes`;
each file kind (sweep, tune, worst, margins) adds its own tables on top.

Allowed keys come from dataclasses (:func:`keys_of`): ``[base]`` from :class:`BaseTable`, the
settings tables from :class:`tabjax.sim._experiments.Settings`, so a new field is a new key.
Errors locate the key (``base.settings.afsmc.plant_step_s``, ``axis[1].logspace``).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Optional

from tabjax.errors import DefinitionError
from tabjax.model import controllers, frictions, _references as references, _sensors as sensors
from tabjax.model.frictions import mixture as friction_mixture
from tabjax.sim import _channel_presets as channel_presets, _experiments as experiments, _integrators as integrators
from tabjax.sim._channel import lines_for
from tabjax.sim._loop import DTYPES, LOOPS, LoopConfig, Params
from tabjax.definitions._validators import (  # noqa: F401  (re-exported: the schema's kit)
    MAX_POINTS, MAX_ROLLOUTS, MAX_ITERATIONS, MAX_ROLLOUT_STEPS, keys_of, check_keys, section, choice, finite,
    shown, cap, number, positive, SPEC_METRICS, spec_table, integer, seed_of, names_list, controller_ref,
    controller_names, quick_table,
)
from tabjax.definitions._leaves import (  # noqa: F401  (re-exported)
    CATEGORICAL, internal_path, LEAF_UNITS, LEAF_SUFFIX_UNITS, leaf_unit, to_internal, check_leaf,
    check_scalar, flatten, apply_fixed,
)
from tabjax.model import channel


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
    channel: Any = None             # a ChannelPreset (tabjax.sim._channel_presets)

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
