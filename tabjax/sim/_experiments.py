"""The paper's section-5 experiments and the settings each controller runs them at.

``build(experiment, controller)`` returns the (LoopConfig, Params) pair of one rollout, validated.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Optional

import jax
import numpy as np

from tabjax.model import controllers, frictions, _references as references, _sensors as sensors
from tabjax.sim._metrics import MetricSettings
from tabjax.model.plant import PlantParams
from tabjax.model._references import SineParams, StepParams, TriangleParams
from tabjax.sim import _channel_presets as channel_presets
from tabjax.sim._loop import Actuator, InitialState, Limits, LoopConfig, Params, Pulse, Timing, startup_duration
from tabjax.model._sensors import SensorParams
from tabjax.sim._validation import require, validate_params
from tabjax.model.frictions import mixture as friction_mixture



@dataclasses.dataclass(frozen=True)
class Experiment:
    """A reference, a friction profile (and optional disturbance pulse), a horizon and alpha(0)."""

    name: str
    description: str
    reference: str
    reference_params: Any
    friction: str = "sinusoid"
    friction_params: Any = None
    disturbance: bool = False
    disturbance_params: Pulse = Pulse()
    final_time_s: float = 20.0
    initial: InitialState = InitialState()
    figure: str = ""


@dataclasses.dataclass(frozen=True)
class Settings:
    """How a controller runs an experiment: control period T [s], plant step [s] (must divide T),
    integrator, loop kind (sampled or continuous), dtype, acceleration measurement and, for
    continuous loops, the number of graded start-up steps and their growth factor (see
    loop.sample_time)."""

    control_period_s: float
    plant_step_s: float
    integrator: str = "semi_implicit_euler"
    loop: str = "sampled"
    dtype: str = "float64"
    accel_measurement: str = "ideal"
    startup_steps: int = 0
    startup_growth: float = 1.1

    def as_dict(self) -> dict:
        """The fields as a plain dict (for manifests)."""
        return dataclasses.asdict(self)


_triangle = TriangleParams()
EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment("tracking_step", "20 deg step from 5 deg, F_f = sin t", "step", StepParams(),
                   figure="fig4_step.png"),
        Experiment("tracking_sine", "5 sin(t) + 15 deg, F_f = sin t", "sine", SineParams(),
                   figure="fig5_sine.png"),
        Experiment("tracking_triangle", "0.1 Hz triangle 10..25 deg, F_f = sin t", "triangle", _triangle,
                   figure="fig6_triangle.png"),
        Experiment("varying_friction", "triangle reference, friction of eq. 37", "triangle", _triangle,
                   friction="piecewise_sinusoid", figure="fig7_varying_friction.png"),
        Experiment("disturbance", "20 deg step, F_f = sin t + 1 N on [10, 11) s", "step", StepParams(),
                   disturbance=True, figure="fig8_disturbance.png"),
    )
}

# Converged settings (tests/sim/test_convergence.py halves T and the plant step and compares every
# metric): the proposed controller is sampled-data; the comparators, continuous-time laws whose
# fast poles (M/Kd ~ 3e-6 s for PID) make sampled versions unstable at realistic rates, are
# integrated with the plant by the L-stable ROS2 method, with a graded start that resolves the
# initial input transient.
_CONTINUOUS = dict(integrator="rosenbrock2", loop="continuous", startup_steps=72)
PAPER_SETTINGS: dict[str, Settings] = {
    "afsmc": Settings(control_period_s=1e-5, plant_step_s=1e-5),
    "pid": Settings(control_period_s=1e-4, plant_step_s=1e-4, **_CONTINUOUS),
    "smpi": Settings(control_period_s=1e-4, plant_step_s=1e-4, **_CONTINUOUS),
    "lqr": Settings(control_period_s=1e-4, plant_step_s=1e-4, **_CONTINUOUS),
}


# A controller without its own settings (Controller.settings) runs as a sampled law at the
# proposed controller's converged period.
DEFAULT_SETTINGS = Settings(control_period_s=1e-5, plant_step_s=1e-5)


def settings_for(controller) -> Settings:
    """The settings ``controller`` (a name or a reference) runs at by default: the paper's
    converged ones for its four controllers, else the law's own ``settings`` over
    DEFAULT_SETTINGS (the plant step defaults to the control period); ValueError naming a field
    that Settings does not have."""
    name = controllers.resolve(controller)
    if name in PAPER_SETTINGS:
        return PAPER_SETTINGS[name]
    own = controllers.get(name).settings
    if not own:
        return DEFAULT_SETTINGS
    fields = {f.name for f in dataclasses.fields(Settings)}
    unknown = sorted(set(own) - fields)
    if unknown:
        raise ValueError(f"controller {name!r}: settings has no field {unknown[0]!r}; fields: {', '.join(sorted(fields))}")
    period = own.get("control_period_s", DEFAULT_SETTINGS.control_period_s)
    merged = {**dataclasses.asdict(DEFAULT_SETTINGS), "control_period_s": period, "plant_step_s": period, **own}
    try:
        settings = Settings(**merged)
        substeps_for(float(settings.control_period_s), float(settings.plant_step_s))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"controller {name!r}: settings: {exc}") from None
    return settings


def get(name: str) -> Experiment:
    """The experiment called ``name``; ValueError listing the known ones otherwise."""
    try:
        return EXPERIMENTS[name]
    except KeyError:
        raise ValueError(f"experiment: unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}") from None


def reference_centre_rad(reference: str, params) -> float:
    """The reference's operating point: the step target, or the sine/triangle offset [rad]."""
    if reference == "mixture":
        name = references.KINDS[int(params.kind)]
        return reference_centre_rad(name, getattr(params, name))
    return params.target_rad if references.get(reference).is_step else params.offset_rad


def default_gains(controller: str, experiment: Optional[Experiment] = None):
    """The paper's gains; LQR is linearised about the experiment's reference centre."""
    ctrl = controllers.get(controller)
    gains = ctrl.gains_type()
    if controller == "lqr" and experiment is not None:
        gains = gains._replace(linearization_angle_rad=reference_centre_rad(experiment.reference,
                                                                            experiment.reference_params))
    return gains


def substeps_for(control_period_s: float, plant_step_s: float) -> int:
    """Number of plant steps per control period; ValueError unless the plant step divides T."""
    require("control_period_s", control_period_s, gt=0.0, unit="s")
    require("plant_step_s", plant_step_s, gt=0.0, unit="s")
    ratio = control_period_s / plant_step_s
    n = round(ratio)
    if n < 1 or abs(ratio - n) > 1e-9 * max(1.0, ratio):
        raise ValueError(f"plant_step_s: must divide control_period_s = {control_period_s:g} s "
                         f"(T / step must be an integer >= 1), got {plant_step_s:g} s")
    return n


def with_control_period(settings: Settings, control_period_s: Optional[float]) -> Settings:
    """``settings`` at the control period ``control_period_s`` [s] (None: unchanged); the plant
    step is kept where it divides the new period, else it becomes the period."""
    if control_period_s is None or control_period_s == settings.control_period_s:
        return settings
    ratio = control_period_s / settings.plant_step_s
    keeps = settings.plant_step_s <= control_period_s and abs(ratio - round(ratio)) <= 1e-9 * ratio
    return dataclasses.replace(settings, control_period_s=control_period_s,
                               plant_step_s=settings.plant_step_s if keeps else control_period_s)


def steps_for(final_time_s: float, control_period_s: float, startup_steps: int = 0, startup_growth: float = 1.1) -> int:
    """Number of samples covering [0, tf), including a graded start of ``startup_steps``."""
    require("final_time_s", final_time_s, gt=0.0, unit="s")
    rest = final_time_s - float(startup_duration(startup_steps, startup_growth, control_period_s))
    return max(1, startup_steps + math.ceil(rest / control_period_s - 1e-9))


def build(experiment: str | Experiment, controller: str | controllers.Controller,
          settings: Optional[Settings] = None, *,
          plant: Optional[PlantParams] = None, nominal: Optional[PlantParams] = None, gains: Any = None,
          friction_params: Any = None, sensor: SensorParams = SensorParams(), sensor_noise: bool = False,
          limits: Limits = Limits(), metric_settings: MetricSettings = MetricSettings(),
          initial: Optional[InitialState] = None, final_time_s: Optional[float] = None,
          record_every: int = 0, channel: str | channel_presets.ChannelPreset | tuple | list | None = None,
          max_delay_steps: Optional[int] = None,
          max_latency_steps: Optional[int] = None) -> tuple[LoopConfig, Params]:
    """The static configuration and the parameters of one closed loop; every default is the
    paper's (eq. 33-35 and the converged PAPER_SETTINGS).

    Args:
        experiment: a name of ``EXPERIMENTS`` (``"tracking_step"``, ...) or an Experiment.
        controller: a name, a reference (``"my_laws.py:PD_TDE"``, ``"mypkg.laws:STA"``) or a
            :class:`tabjax.Controller`.
        settings: how the law runs (control period, plant step, integrator, loop, dtype); by
            default the law's own (:func:`settings_for`).
        plant: the true plant (default: the paper's).
        nominal: the controller's model of the plant (default: the paper's).
        gains: the law's gains (default: its defaults for this experiment).
        friction_params: the friction family's parameters (default: the experiment's).
        sensor: noise, quantisation and the acceleration measurement.
        sensor_noise: draw the sensor noise (``sensor.key`` seeds it).
        limits: the valid range of the angle [rad] and rate [rad/s]; beyond it a rollout is flagged.
        metric_settings: settling band, windows and thresholds of the metrics.
        initial: the initial state (default: the experiment's).
        final_time_s: the horizon [s] (default: the experiment's).
        record_every: keep every N-th sample as a trajectory (0: metrics only).
        channel: the input channel: a preset name (``"ideal"``, ``"hardware"``:
            :data:`tabjax.CHANNEL_PRESETS`), a ChannelPreset, or stage names
            (:mod:`tabjax.model.channel`); a preset with a control rate sets the control period
            (the plant step stays where it divides it).
        max_delay_steps: lengthen the computation delay's line for larger values set later
            and run by the jitted :func:`tabjax.rollout` (:func:`tabjax.simulate` and
            :func:`tabjax.simulate_batch` size the lines from the values they get).
        max_latency_steps: the same for the sensing latency's line.

    Returns:
        ``(cfg, params)``: the LoopConfig (static) and the Params pytree (every number a leaf).

    Raises:
        ValueError: one line naming the invalid field and its range.
    """
    exp = get(experiment) if isinstance(experiment, str) else experiment
    controller = controllers.resolve(controller)
    settings = settings or settings_for(controller)
    preset = channel_presets.resolve(channel)
    settings = with_control_period(settings, preset.control_period_s)
    tf = exp.final_time_s if final_time_s is None else final_time_s
    substeps = substeps_for(settings.control_period_s, settings.plant_step_s)
    n_steps = steps_for(tf, settings.control_period_s, settings.startup_steps, settings.startup_growth)
    fmodel = frictions.get(exp.friction)
    cfg = LoopConfig(
        controller=controller, n_steps=n_steps, reference=exp.reference, friction=exp.friction,
        loop=settings.loop, substeps=substeps, integrator=settings.integrator,
        sensor_noise=sensor_noise,
        disturbance=exp.disturbance, record_every=record_every, dtype=settings.dtype,
        startup_steps=settings.startup_steps, startup_growth=float(settings.startup_growth),
        channel=preset.stages, max_delay_steps=max(int(preset.delay_steps), _line("max_delay_steps", max_delay_steps)),
        max_latency_steps=max(int(getattr(preset.params.sensing, "latency_samples", 0)) if "sensing" in preset.stages else 0,
                              int(getattr(preset.params.force_sensing, "latency_samples", 0))
                              if "force_sensing" in preset.stages else 0,
                              _line("max_latency_steps", max_latency_steps)),
    )
    params = Params(
        plant=plant or PlantParams(),
        nominal=nominal or PlantParams(),
        friction=friction_params or exp.friction_params or fmodel.params_type(),
        disturbance=exp.disturbance_params,
        reference=exp.reference_params,
        gains=gains if gains is not None else default_gains(controller, exp),
        sensor=sensor._replace(accel_measurement=sensors.accel_mode_index(settings.accel_measurement)),
        initial=initial or exp.initial,
        timing=Timing(settings.control_period_s, tf),
        limits=limits,
        metrics=metric_settings,
        actuator=Actuator(delay_steps=preset.delay_steps),
        channel=preset.params,
    )
    validate_params(params, cfg)
    return cfg, params


def _line(name: str, value) -> int:
    if value is None:
        return 0
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise ValueError(f"{name}: must be an integer >= 0, got {value!r}")
    return value


def common_friction(names) -> str:
    """The friction family that can run every experiment in ``names``: their own if they share
    one; ``piecewise_sinusoid`` if they mix it with ``sinusoid`` (a sinusoid is a piecewise
    sinusoid with equal segments, evaluated by the same arithmetic); else the data-selected
    ``mixture``, which evaluates every family (dynamic ones included) at every step."""
    families = {get(n).friction for n in names}
    if len(families) == 1:
        return families.pop()
    if families <= {"sinusoid", "piecewise_sinusoid"}:
        return "piecewise_sinusoid"
    return "mixture"


def friction_params_in(exp: Experiment, family: str):
    """The friction parameters of experiment ``exp`` expressed in ``family`` (see common_friction)."""
    if family == exp.friction:
        return exp.friction_params if exp.friction_params is not None else frictions.get(family).params_type()
    if family == "piecewise_sinusoid" and exp.friction == "sinusoid":
        p = exp.friction_params if exp.friction_params is not None else frictions.get("sinusoid").params_type()
        model = frictions.get("piecewise_sinusoid").params_type()
        k = len(model.amplitude)
        return model._replace(amplitude=(p.amplitude,) * k, frequency_rad_s=(p.frequency_rad_s,) * k,
                              phase_rad=(p.phase_rad,) * k, offset=(p.offset,) * k)
    if family == "mixture":
        return friction_mixture.MixtureParams(
            family=friction_mixture.family_index(exp.friction),
            **({exp.friction: exp.friction_params} if exp.friction_params is not None else {}))
    raise ValueError(f"friction: experiment {exp.name!r} ({exp.friction}) cannot run as {family!r}")


def batch_structure(names) -> Experiment:
    """One Experiment whose static families can run every experiment in ``names`` side by side:
    the shared reference family or the data-selected mixture where they differ, the common
    friction family (common_friction), and the disturbance pulse if any of them has one (its
    magnitude is 0 for the others)."""
    exps = [get(n) for n in names]
    first = exps[0]
    reference = first.reference if len({e.reference for e in exps}) == 1 else "mixture"
    friction = common_friction(names)
    ref_params = first.reference_params if reference != "mixture" else references.MixtureParams(
        kind=references.kind_index(first.reference), **{first.reference: first.reference_params})
    fric_params = first.friction_params if friction == first.friction else friction_params_in(first, friction)
    return dataclasses.replace(first, name="+".join(names), reference=reference, friction=friction,
                               disturbance=any(e.disturbance for e in exps), reference_params=ref_params,
                               friction_params=fric_params)


def batch_rows(names, structure: Experiment, controller: str) -> dict:
    """Per-experiment leaf values (leading axis: the experiments in ``names``) that make each row
    of a batch built on ``structure`` one of the experiments."""
    rows = []
    for name in names:
        exp = get(name)
        row = {}
        if structure.reference == "mixture":
            row["reference"] = references.MixtureParams(kind=references.kind_index(exp.reference),
                                                        **{exp.reference: exp.reference_params})
        else:
            row["reference"] = exp.reference_params
        if len({get(n).friction for n in names}) > 1:
            row["friction"] = friction_params_in(exp, structure.friction)
        if structure.disturbance:
            row["disturbance.magnitude"] = float(exp.disturbance_params.magnitude) if exp.disturbance else 0.0
        if controller == "lqr":
            row["gains.linearization_angle_rad"] = reference_centre_rad(exp.reference, exp.reference_params)
        rows.append(row)
    return {k: jax.tree_util.tree_map(lambda *xs: np.asarray(xs), *[r[k] for r in rows]) for k in rows[0]}
