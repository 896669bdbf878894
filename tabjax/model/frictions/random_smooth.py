"""Random smooth bounded friction drawn from a PRNG key (a random Fourier series):

    F_f(t) = offset + amplitude sum_k w_k sin(omega_k t + phi_k) / sum_k |w_k|     [N]

with w_k ~ N(0, 1), omega_k ~ U(0, bandwidth_rad_s), phi_k ~ U(0, 2 pi), k = 1..8, drawn once per
rollout from ``key``. |F_f - offset| <= amplitude always, and the profile is smooth with
|dF_f/dt| <= amplitude * bandwidth_rad_s. Different keys give independent profiles.
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from tabjax.model._arrays import sin_once
from tabjax.model.frictions import FrictionModel, no_rate, no_state

TERMS = 8


class RandomSmoothParams(NamedTuple):
    """amplitude [N] (the bound), bandwidth_rad_s [rad/s], offset [N], key: PRNG key data (2 uint32).
    After prepare: weights (normalised), frequencies [rad/s] and phases [rad] of the series, as
    tuples of TERMS scalars."""

    amplitude: float = 1.0
    bandwidth_rad_s: float = 5.0
    offset: float = 0.0
    key: Any = (0, 0)
    weights: Any = None
    frequencies_rad_s: Any = None
    phases_rad: Any = None


def prepare(p: RandomSmoothParams) -> RandomSmoothParams:
    """Draw the series from the key (once per rollout, inside jit). The terms are kept as tuples of
    scalars: under vmap each is then one array over the batch and the series is elementwise
    (a (batch, 8) sum is a reduction that XLA's CPU backend runs as scalar code)."""
    dtype = jnp.result_type(p.amplitude)
    k1, k2, k3 = jax.random.split(jnp.asarray(p.key, jnp.uint32), 3)
    w = jax.random.normal(k1, (TERMS,), dtype)
    w = w / jnp.sum(jnp.abs(w))
    frequencies = p.bandwidth_rad_s * jax.random.uniform(k2, (TERMS,), dtype)
    phases = 2 * math.pi * jax.random.uniform(k3, (TERMS,), dtype)
    return p._replace(weights=tuple(w[k] for k in range(TERMS)),
                      frequencies_rad_s=tuple(frequencies[k] for k in range(TERMS)),
                      phases_rad=tuple(phases[k] for k in range(TERMS)))


def force(p: RandomSmoothParams, state, t, alpha, alpha_dot):
    """F_f(t) [N] of the prepared series."""
    total = p.weights[0] * sin_once(p.frequencies_rad_s[0] * t + p.phases_rad[0])
    for w, omega, phi in zip(p.weights[1:], p.frequencies_rad_s[1:], p.phases_rad[1:]):
        total = total + w * sin_once(omega * t + phi)
    return p.offset + p.amplitude * total


MODEL = FrictionModel(
    name="random_smooth",
    description="random Fourier series from a PRNG key, bounded by its amplitude, band-limited",
    params_type=RandomSmoothParams,
    init=no_state,
    force=force,
    rate=no_rate,
    prepare=prepare,
)
