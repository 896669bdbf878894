"""Named input channels: ``ideal`` (the paper: no stage) and ``hardware`` (a tendon-sheath
endoscope as built, every stage on at values from the literature; docs/channel.md gives the
source or the reasoning of each value). A preset fixes the stages, their parameters, the
computation delay and the control rate it assumes."""
from __future__ import annotations

import dataclasses
import math
from typing import Optional

from tabjax.model import channel
from tabjax.model.channel import ChannelParams
from tabjax.model.channel.actuator import ActuatorParams
from tabjax.model.channel.capstan import CapstanParams
from tabjax.model.channel.play import PlayParams
from tabjax.model.channel.sensing import SensingParams


@dataclasses.dataclass(frozen=True)
class ChannelPreset:
    """stages: stage names in order; params: their parameters; delay_steps: the computation
    delay [control periods]; control_period_s: the control period it assumes [s] (None: the
    controller's own)."""

    name: str
    description: str
    stages: tuple
    params: ChannelParams
    delay_steps: int = 0
    control_period_s: Optional[float] = None


HARDWARE = ChannelPreset(
    name="hardware",
    description="a tendon-sheath endoscope as built: 10 kHz control, one sample of computation delay, a 1 ms drive "
                "limited to 10 N, a sheath of mu_s = 0.1 wrapped by pi, 0.05 N of backlash, tip sensing at 10 kHz "
                "with one sample of latency",
    stages=("actuator", "capstan", "play", "sensing"),
    params=ChannelParams(
        actuator=ActuatorParams(time_constant_s=1e-3, force_limit_N=10.0, rate_limit_N_s=0.0),
        sheath=CapstanParams(friction_coefficient=0.1, wrap_rad=math.pi, smoothing_rate_rad_s=0.05),
        transmission=PlayParams(half_width_N=0.05),
        sensing=SensingParams(period_samples=1, latency_samples=1),
    ),
    delay_steps=1,
    control_period_s=1e-4,
)

IDEAL = ChannelPreset(name="ideal", description="the paper's input: mu applied exactly and at once, the state measured "
                      "at every sample", stages=(), params=channel.default_params())

PRESETS: dict[str, ChannelPreset] = {p.name: p for p in (IDEAL, HARDWARE)}


def checked(preset: ChannelPreset) -> ChannelPreset:
    """``preset`` with its stages' defaults in empty slots; ValueError naming the slot whose
    parameters are another stage's, or a delay or latency that is not a whole number >= 0."""
    params = preset.params
    channel.ordered(preset.stages)  # known names, one stage per kind
    for name in preset.stages:
        stage = channel.get(name)
        slot = getattr(params, stage.kind)
        if slot is None or (isinstance(slot, tuple) and not slot):
            params = params._replace(**{stage.kind: stage.params_type()})
        elif not isinstance(slot, stage.params_type):
            raise ValueError(f"channel.{stage.kind}: the {name} stage takes {stage.params_type.__name__}, "
                             f"got {type(slot).__name__}")
    values = [("actuator.delay_steps", preset.delay_steps)]
    if "sensing" in preset.stages:
        values.append(("channel.sensing.latency_samples", params.sensing.latency_samples))
    for leaf, value in values:
        if isinstance(value, bool) or not float(value) == round(float(value)) or float(value) < 0:
            raise ValueError(f"{leaf}: must be a whole number >= 0, got {value!r}")
    return dataclasses.replace(preset, params=params) if params is not preset.params else preset


def resolve(spec) -> ChannelPreset:
    """A ChannelPreset from a preset name, a preset, or a sequence of stage references (names,
    ``file.py:ATTR``, ``module:ATTR``, ChannelStage objects; defaults for their parameters);
    ValueError naming what is allowed otherwise."""
    if spec is None:
        return IDEAL
    if isinstance(spec, ChannelPreset):
        return checked(spec)
    if isinstance(spec, channel.ChannelStage):
        spec = (spec,)
    if isinstance(spec, str):
        if spec in PRESETS:
            return PRESETS[spec]
        if spec in channel.STAGES or ":" in spec:
            spec = (spec,)
        else:
            raise ValueError(f"channel: unknown preset or stage {spec!r}; presets: {', '.join(PRESETS)}; "
                             f"stages: {', '.join(channel.STAGES)} (or a 'file.py:ATTR' / 'module:ATTR' stage)")
    names = channel.ordered(tuple(channel.resolve(s) if isinstance(s, (str, channel.ChannelStage)) else s
                                  for s in spec))
    return ChannelPreset(name="+".join(names) or "ideal", description="stages " + ", ".join(names), stages=names,
                         params=channel.with_stage_params(channel.default_params(), names))
