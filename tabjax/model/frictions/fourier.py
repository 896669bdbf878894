"""Friction as a finite Fourier series with explicit coefficients (a bounded function space):

    F_f(t) = offset + sum_{k=1..K} cos_N[k-1] cos(k w0 t) + sin_N[k-1] sin(k w0 t)      [N]

with K = 8 harmonics of the fundamental w0 = fundamental_rad_s. The coefficients are pytree
leaves, so a gradient can move a profile through the space; |F_f - offset| <= sum |cos_N| +
sum |sin_N| (an L1 bound on the coefficients bounds the force) and the bandwidth is K w0 (set
unused harmonics to zero for less). The defaults are the paper's F_f = sin t.

The harmonics come from one sin/cos pair by the angle-addition recurrence (2 transcendental
evaluations per sample instead of 2K); its rounding error grows like k eps, negligible here.
"""
from __future__ import annotations

from typing import NamedTuple


from tabjax.model._arrays import cos_once, sin_once
from tabjax.model.frictions import FrictionModel, no_rate, no_state

TERMS = 8


class FourierParams(NamedTuple):
    """fundamental_rad_s [rad/s], offset [N], cos_N and sin_N: K = 8 coefficients each [N]."""

    fundamental_rad_s: float = 1.0
    offset: float = 0.0
    cos_N: tuple = (0.0,) * TERMS
    sin_N: tuple = (1.0,) + (0.0,) * (TERMS - 1)


def force(p: FourierParams, state, t, alpha, alpha_dot):
    """F_f(t) [N]; independent of the state."""
    x = p.fundamental_rad_s * t
    c1, s1 = cos_once(x), sin_once(x)
    ck, sk = c1, s1
    total = p.offset + p.cos_N[0] * ck + p.sin_N[0] * sk
    for k in range(1, len(p.cos_N)):
        ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1  # cos/sin((k+1) x) from cos/sin(k x)
        total = total + p.cos_N[k] * ck + p.sin_N[k] * sk
    return total


MODEL = FrictionModel(
    name="fourier",
    description="offset + 8 harmonics of w0 with explicit coefficients [N]: a bounded, band-limited function space",
    params_type=FourierParams,
    init=no_state,
    force=force,
    rate=no_rate,
)
