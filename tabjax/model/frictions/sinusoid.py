"""Sinusoidal friction F_f = amplitude sin(frequency_rad_s t + phase_rad) + offset [N].

The paper's tracking experiments use amplitude 1 N, 1 rad/s, no phase, no offset (F_f = sin t).
"""
from __future__ import annotations

from typing import NamedTuple


from tabjax.model._arrays import sin_once
from tabjax.model.frictions import FrictionModel, no_rate, no_state


class SinusoidParams(NamedTuple):
    """amplitude [N], frequency_rad_s [rad/s], phase_rad [rad], offset [N]."""

    amplitude: float = 1.0
    frequency_rad_s: float = 1.0
    phase_rad: float = 0.0
    offset: float = 0.0


def force(p: SinusoidParams, state, t, alpha, alpha_dot):
    """F_f(t) [N]; independent of the state."""
    return p.amplitude * sin_once(p.frequency_rad_s * t + p.phase_rad) + p.offset


MODEL = FrictionModel(
    name="sinusoid",
    description="A sin(w t + phase) + offset [N], a function of time only",
    params_type=SinusoidParams,
    init=no_state,
    force=force,
    rate=no_rate,
)
