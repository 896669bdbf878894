"""Sliding-mode PI (paper eq. 31): s = e_dot + c e, mu = Ksp s + Ksi int s dt (c = 1.5, Ksp = 3, Ksi = 3000)."""
from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from tabjax.model.controllers._base import Controller, identity_prepare, sampled_from_continuous, tracking_errors


class SMPIGains(NamedTuple):
    """c [1/s], ksp [N s/rad], ksi [N/rad]."""

    c: float = 1.5
    ksp: float = 3.0
    ksi: float = 3000.0


class SMPIState(NamedTuple):
    """surface_integral: int s dt [rad]."""

    surface_integral: Any


def init(gains, nominal) -> SMPIState:
    """Zero integral."""
    return SMPIState(jnp.zeros(()))


def _surface(gains, meas, ref):
    e, e_dot = tracking_errors(meas, ref)
    return e_dot + gains.c * e


def output(gains: SMPIGains, nominal, state: SMPIState, meas, ref):
    """mu [N]."""
    return gains.ksp * _surface(gains, meas, ref) + gains.ksi * state.surface_integral


def rate(gains, nominal, state, meas, ref) -> SMPIState:
    """d/dt int s = s."""
    return SMPIState(_surface(gains, meas, ref))


CONTROLLER = Controller(
    name="smpi",
    description="sliding-mode PI, eq. 31",
    gains_type=SMPIGains,
    prepare=identity_prepare,
    init=init,
    step=sampled_from_continuous(output, rate),
    output=output,
    rate=rate,
)
