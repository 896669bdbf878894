"""Reference trajectories alpha_d(t) with analytic first and second derivatives.

Each family is a :class:`ReferenceModel`: a params pytree type and ``evaluate(params, t)`` that
returns a :class:`ReferenceSample` (alpha_d [rad], alpha_d_dot [rad/s], alpha_d_ddot [rad/s^2])
at time t [s]. Parameters are SI (radians); the defaults are the paper's section-5 references.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax.numpy as jnp

from tabjax.model._arrays import select_by_index
from tabjax._util.units import DEG



class ReferenceSample(NamedTuple):
    """alpha [rad], alpha_dot [rad/s], alpha_ddot [rad/s^2] of the reference at one time."""

    alpha: Any
    alpha_dot: Any
    alpha_ddot: Any


class ReferenceModel(NamedTuple):
    """A reference family: ``evaluate(params, t) -> ReferenceSample``. ``set_point(params)`` gives
    the target angle [rad] of set-point references (overshoot is measured against it), or is None."""

    name: str
    description: str
    params_type: type
    evaluate: Callable[[Any, Any], ReferenceSample]
    set_point: Any = None

    @property
    def is_step(self) -> bool:
        """True for set-point references (overshoot applies)."""
        return self.set_point is not None


class StepParams(NamedTuple):
    """target_rad [rad]: the set-point held from t = 0 (the paper: 20 deg, from alpha(0) = 5 deg)."""

    target_rad: float = 20.0 * DEG


def step(p: StepParams, t) -> ReferenceSample:
    """alpha_d = target for t >= 0; derivatives zero (the jump is at t = 0, before the first sample)."""
    zero = jnp.zeros_like(t)
    return ReferenceSample(p.target_rad + zero, zero, zero)


class SineParams(NamedTuple):
    """alpha_d = amplitude_rad sin(frequency_rad_s t + phase_rad) + offset_rad (paper: 5 sin t + 15 deg)."""

    amplitude_rad: float = 5.0 * DEG
    frequency_rad_s: float = 1.0
    phase_rad: float = 0.0
    offset_rad: float = 15.0 * DEG


def sine(p: SineParams, t) -> ReferenceSample:
    """Sinusoidal reference and its exact derivatives."""
    arg = p.frequency_rad_s * t + p.phase_rad
    w = p.frequency_rad_s
    return ReferenceSample(
        p.amplitude_rad * jnp.sin(arg) + p.offset_rad,
        p.amplitude_rad * w * jnp.cos(arg),
        -p.amplitude_rad * w**2 * jnp.sin(arg),
    )


class TriangleParams(NamedTuple):
    """Triangle wave of frequency_hz [Hz] between offset_rad -/+ amplitude_rad, starting at its
    minimum when phase_cycles = 0 (paper: 0.1 Hz, 7.5 deg about 17.5 deg, so 10 deg to 25 deg)."""

    amplitude_rad: float = 7.5 * DEG
    frequency_hz: float = 0.1
    offset_rad: float = 17.5 * DEG
    phase_cycles: float = 0.0


def triangle(p: TriangleParams, t) -> ReferenceSample:
    """Triangle wave; its second derivative is zero between the corners (impulses at the corners)."""
    u = jnp.mod(p.frequency_hz * t + p.phase_cycles, 1.0)  # position in the cycle, [0, 1)
    rising = u < 0.5
    shape = jnp.where(rising, 4.0 * u - 1.0, 3.0 - 4.0 * u)  # -1 at u = 0, +1 at u = 0.5
    slope = jnp.where(rising, 4.0, -4.0) * p.frequency_hz * p.amplitude_rad
    return ReferenceSample(p.offset_rad + p.amplitude_rad * shape, slope, jnp.zeros_like(slope))


_FAMILIES = {
    "step": ReferenceModel("step", "constant set-point from t = 0", StepParams, step,
                           set_point=lambda p: p.target_rad),
    "sine": ReferenceModel("sine", "A sin(w t + phase) + offset", SineParams, sine),
    "triangle": ReferenceModel("triangle", "triangle wave starting at its minimum", TriangleParams, triangle),
}
KINDS = tuple(_FAMILIES)


class MixtureParams(NamedTuple):
    """kind: index into KINDS (step, sine, triangle) of the active family; one params per family."""

    kind: int = 0
    step: StepParams = StepParams()
    sine: SineParams = SineParams()
    triangle: TriangleParams = TriangleParams()


def mixture(p: MixtureParams, t) -> ReferenceSample:
    """The active family's sample (all are evaluated, the active one is selected)."""
    samples = [_FAMILIES[name].evaluate(getattr(p, name), t) for name in KINDS]
    return select_by_index(p.kind, samples)


def kind_index(name: str) -> int:
    """Index of a reference family in KINDS; ValueError listing them otherwise."""
    if name not in KINDS:
        raise ValueError(f"reference.kind: unknown family {name!r}; known: {', '.join(KINDS)}")
    return KINDS.index(name)


MODELS: dict[str, ReferenceModel] = {
    **_FAMILIES,
    "mixture": ReferenceModel("mixture", "any of the families, chosen per rollout by reference.kind",
                              MixtureParams, mixture, set_point=lambda p: p.step.target_rad),
}


def get(name: str) -> ReferenceModel:
    """The reference family called ``name``; ValueError listing the known ones otherwise."""
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"reference: unknown family {name!r}; known: {', '.join(MODELS)}") from None
