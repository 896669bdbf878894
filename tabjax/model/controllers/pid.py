"""PID (paper eq. 30): mu = Kp e + Ki int e dt + Kd e_dot, with Kp = 1000, Ki = 3000, Kd = 200 (SI)."""
from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from tabjax.model.controllers._base import Controller, identity_prepare, sampled_from_continuous, tracking_errors


class PIDGains(NamedTuple):
    """kp [N/rad], ki [N/(rad s)], kd [N s/rad]."""

    kp: float = 1000.0
    ki: float = 3000.0
    kd: float = 200.0


class PIDState(NamedTuple):
    """error_integral: int e dt [rad s]."""

    error_integral: Any


def init(gains, nominal) -> PIDState:
    """Zero integral."""
    return PIDState(jnp.zeros(()))


def output(gains: PIDGains, nominal, state: PIDState, meas, ref):
    """mu [N]."""
    e, e_dot = tracking_errors(meas, ref)
    return gains.kp * e + gains.ki * state.error_integral + gains.kd * e_dot


def rate(gains, nominal, state, meas, ref) -> PIDState:
    """d/dt int e = e."""
    e, _ = tracking_errors(meas, ref)
    return PIDState(e)


CONTROLLER = Controller(
    name="pid",
    description="PID, eq. 30",
    gains_type=PIDGains,
    prepare=identity_prepare,
    init=init,
    step=sampled_from_continuous(output, rate),
    output=output,
    rate=rate,
)
