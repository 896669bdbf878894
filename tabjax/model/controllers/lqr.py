"""LQR on the tracking error (paper eq. 32): mu = K [e, e_dot], K from the continuous algebraic
Riccati equation with Q = diag(1, 20), R = 0.01.

Linearisation: about alpha* = ``linearization_angle_rad`` at rest (alpha_dot = 0) with the
controller's nominal model. There C alpha_dot is second order and G = k_G alpha, so with
x = [e, e_dot] (e = alpha* - alpha)

    x_dot = A x + B mu,   A = [[0, 1], [-k_G / M*, 0]],   B = [0, -1 / M*]^T,   M* = M(alpha*).

The default alpha* is 20 deg (the step target); the paper's experiments set it to the
reference's centre (15 deg for the sine, 17.5 deg for the triangle). For this companion-form
pair the Riccati equation has a closed form (derived in ``riccati_gain``), so K is computed
inside the jitted rollout and is differentiable in the weights and the model.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from tabjax.model import plant
from tabjax.model.controllers._base import Controller, tracking_errors


class LQRGains(NamedTuple):
    """q_e [1/rad^2], q_e_dot [s^2/rad^2], r [1/N^2] weights; linearization_angle_rad [rad]."""

    q_e: float = 1.0
    q_e_dot: float = 20.0
    r: float = 0.01
    linearization_angle_rad: float = 20.0 * math.pi / 180.0


class LQRFeedback(NamedTuple):
    """mu = k_e e + k_e_dot e_dot: k_e [N/rad], k_e_dot [N s/rad]."""

    k_e: float
    k_e_dot: float


class LQRState(NamedTuple):
    """LQR has no internal state."""


def linearized_plant(gains: LQRGains, nominal):
    """(a0, b0) of A = [[0, 1], [a0, 0]], B = [0, b0]^T at the linearisation angle."""
    m_star = plant.inertia(nominal, gains.linearization_angle_rad)
    return -plant.elastic_stiffness(nominal) / m_star, -1.0 / m_star


def riccati_gain(gains: LQRGains, nominal) -> LQRFeedback:
    """Stabilising CARE solution in closed form.

    With P = [[p1, p2], [p2, p3]] and beta = b0^2 / r, the CARE A'P + PA - P B B' P / r + Q = 0 reads
        beta p2^2 - 2 a0 p2 - q_e = 0,   beta p3^2 - 2 p2 - q_e_dot = 0,   p1 = (beta p2 - a0) p3,
    whose positive roots give P > 0; u = -(b0 / r) [p2, p3] x, i.e. mu = K x with K = -(b0 / r) [p2, p3].
    """
    a0, b0 = linearized_plant(gains, nominal)
    beta = b0**2 / gains.r
    p2 = (a0 + jnp.sqrt(a0**2 + beta * gains.q_e)) / beta
    p3 = jnp.sqrt((2.0 * p2 + gains.q_e_dot) / beta)
    return LQRFeedback(k_e=-(b0 / gains.r) * p2, k_e_dot=-(b0 / gains.r) * p3)


def init(feedback, nominal) -> LQRState:
    """No state."""
    return LQRState()


def output(feedback: LQRFeedback, nominal, state, meas, ref):
    """mu [N]."""
    e, e_dot = tracking_errors(meas, ref)
    return feedback.k_e * e + feedback.k_e_dot * e_dot


def rate(feedback, nominal, state, meas, ref) -> LQRState:
    """No state to advance."""
    return LQRState()


def step(feedback, nominal, state, meas, ref, period_s):
    """Sampled-data LQR: mu held over the period."""
    mu = output(feedback, nominal, state, meas, ref)
    return state, mu, 0.0 * mu


CONTROLLER = Controller(
    name="lqr",
    description="LQR on [e, e_dot], eq. 32",
    gains_type=LQRGains,
    prepare=riccati_gain,
    init=init,
    step=step,
    output=output,
    rate=rate,
)
