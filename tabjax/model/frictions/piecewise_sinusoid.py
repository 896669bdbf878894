"""Piecewise sinusoidal friction: a different sinusoid on each time segment (paper eq. 37).

On segment i (switch_times_s[i-1] <= t < switch_times_s[i]):
    F_f = amplitude[i] sin(frequency_rad_s[i] t + phase_rad[i]) + offset[i]   [N]
The defaults are eq. 37: sin t, then sin(t + pi/2) - 1 from 6.28 s, then sin(t - pi/2) + 1 from
12.56 s (three working conditions with the same amplitude and different offsets).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from tabjax.model.arrays import sin_once
from tabjax.model.frictions import FrictionModel, no_rate, no_state


class PiecewiseSinusoidParams(NamedTuple):
    """switch_times_s [s] (K-1 increasing values) and per-segment arrays of length K:
    amplitude [N], frequency_rad_s [rad/s], phase_rad [rad], offset [N]."""

    switch_times_s: tuple = (6.28, 12.56)
    amplitude: tuple = (1.0, 1.0, 1.0)
    frequency_rad_s: tuple = (1.0, 1.0, 1.0)
    phase_rad: tuple = (0.0, math.pi / 2, -math.pi / 2)
    offset: tuple = (0.0, -1.0, 1.0)


def force(p: PiecewiseSinusoidParams, state, t, alpha, alpha_dot):
    """F_f(t) [N] of the segment that contains t."""
    segment = jnp.sum(t >= jnp.asarray(p.switch_times_s))
    pick = lambda values: jnp.asarray(values)[segment]
    return pick(p.amplitude) * sin_once(pick(p.frequency_rad_s) * t + pick(p.phase_rad)) + pick(p.offset)


MODEL = FrictionModel(
    name="piecewise_sinusoid",
    description="a different A sin(w t + phase) + offset [N] on each time segment (eq. 37)",
    params_type=PiecewiseSinusoidParams,
    init=no_state,
    force=force,
    rate=no_rate,
)
