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

from tabjax.model._arrays import select_by_index, sin_once
from tabjax.model.frictions import FrictionModel, no_rate, no_state


class PiecewiseSinusoidParams(NamedTuple):
    """switch_times_s [s] (K-1 increasing values) and per-segment arrays of length K:
    amplitude [N], frequency_rad_s [rad/s], phase_rad [rad], offset [N]."""

    switch_times_s: tuple = (6.28, 12.56)
    amplitude: tuple = (1.0, 1.0, 1.0)
    frequency_rad_s: tuple = (1.0, 1.0, 1.0)
    phase_rad: tuple = (0.0, math.pi / 2, -math.pi / 2)
    offset: tuple = (0.0, -1.0, 1.0)


def _scalars(values) -> list:
    """A tuple of scalars, or an array's entries along its last axis, as a list of scalars."""
    if isinstance(values, (tuple, list)):
        return list(values)
    values = jnp.asarray(values)
    return [values[..., i] for i in range(values.shape[-1])]


def force(p: PiecewiseSinusoidParams, state, t, alpha, alpha_dot):
    """F_f(t) [N] of the segment that contains t, elementwise: a sum of comparisons and a chain of
    selects (a sum over an axis of switch times and an index into the segments' arrays are a
    reduction and gathers, each ending XLA's fusions, so each a kernel of its own in the step;
    the values are the same)."""
    segment = sum(jnp.asarray(t >= s).astype(jnp.int32) for s in _scalars(p.switch_times_s))
    pick = lambda values: select_by_index(segment, _scalars(values))
    return pick(p.amplitude) * sin_once(pick(p.frequency_rad_s) * t + pick(p.phase_rad)) + pick(p.offset)


MODEL = FrictionModel(
    name="piecewise_sinusoid",
    description="a different A sin(w t + phase) + offset [N] on each time segment (eq. 37)",
    params_type=PiecewiseSinusoidParams,
    init=no_state,
    force=force,
    rate=no_rate,
)
