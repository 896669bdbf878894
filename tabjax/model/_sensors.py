"""What the controller measures: angle and rate with optional noise and quantisation, and the
acceleration alpha_ddot_meas used by the time-delay friction estimate (paper eq. 16).

Acceleration measurement modes (the leaf ``sensor.accel_measurement``: 0 ideal, 1 backward
difference; both are computed and one is selected, so a batch can mix them):

- ``ideal``: the plant's true acceleration at the sampling instant t_k, under the input held over
  the last period (the left limit t_k^-). With an exact nominal model the estimate then equals
  the true friction F_f(t_k) (the ideal time-delay estimate).
- ``backward_difference``: (alpha_dot_meas[k] - alpha_dot_meas[k-1]) / T, the average
  acceleration over the last period seen through the (noisy, quantised) rate sensor, as a real
  implementation would compute it. At k = 0 there is no previous sample and it is 0.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import lax

from tabjax.model import _threefry as threefry
from tabjax.model._arrays import materialize

ACCEL_MODES = ("ideal", "backward_difference")
IDEAL, BACKWARD_DIFFERENCE = 0, 1


def accel_mode_index(name: str) -> int:
    """Index of an acceleration measurement mode; ValueError listing them otherwise."""
    if name not in ACCEL_MODES:
        raise ValueError(f"accel_measurement: must be one of {', '.join(ACCEL_MODES)}; got {name!r}")
    return ACCEL_MODES.index(name)


class SensorParams(NamedTuple):
    """accel_measurement: index into ACCEL_MODES; Gaussian noise std of alpha [rad] and
    alpha_dot [rad/s] (used when the config enables sensor noise), quantisation steps [rad],
    [rad/s] (0 = none), and the PRNG key of the noise."""

    accel_measurement: int = IDEAL
    alpha_noise_std_rad: float = 0.0
    rate_noise_std_rad_s: float = 0.0
    alpha_quantum_rad: float = 0.0
    rate_quantum_rad_s: float = 0.0
    key: Any = (0, 0)


def quantize(x, quantum):
    """Round x to the nearest multiple of quantum (no rounding where quantum <= 0)."""
    safe = jnp.where(quantum > 0, quantum, 1.0)
    return jnp.where(quantum > 0, jnp.round(x / safe) * safe, x)


def standard_normals(key, k, dtype):
    """Two N(0, 1) draws of ``dtype`` for sample k of the stream ``key`` (a uint32 pair): the
    bits of ``jax.random.normal(jax.random.fold_in(key, k), (2,), dtype)``, computed with the
    unrolled hash of :mod:`tabjax.model._threefry` (JAX's own is a loop over the hash's rounds on
    the CPU, a pass over the batch per iteration) and on scalars, so that a
    batch's arithmetic is vectors over its rows; the uniform on (-1, 1) from the mantissa bits and
    sqrt(2) erfinv are ``jax.random.normal``'s."""
    dtype = jnp.dtype(dtype)
    width, mantissa = (64, 52) if dtype == jnp.float64 else (32, 23)
    uint = jnp.uint64 if width == 64 else jnp.uint32
    one = np.array(1.0, dtype).view(uint)
    low = np.nextafter(np.array(-1.0, dtype), np.array(0.0, dtype))
    words = threefry.fold_in(key, jnp.asarray(k, jnp.uint32))

    def normal(index):
        bits = threefry.random_bits(words, index, width)
        unit = lax.bitcast_convert_type((bits >> uint(width - mantissa)) | uint(one), dtype) - np.array(1.0, dtype)
        uniform = jnp.maximum(low, unit * (np.array(1.0, dtype) - low) + low)
        return np.array(np.sqrt(2), dtype) * lax.erf_inv(uniform)

    return materialize((normal(0), normal(1)))  # once: the step has dozens of consumers of them


def measure(p: SensorParams, k, alpha, alpha_dot, noisy: bool):
    """Measured (alpha [rad], alpha_dot [rad/s]) at sample k; noise from
    :func:`standard_normals` of the key and k."""
    if noisy:
        n_alpha, n_rate = standard_normals(p.key, k, jnp.result_type(alpha))
        alpha = alpha + p.alpha_noise_std_rad * n_alpha
        alpha_dot = alpha_dot + p.rate_noise_std_rad_s * n_rate
    return quantize(alpha, p.alpha_quantum_rad), quantize(alpha_dot, p.rate_quantum_rad_s)
