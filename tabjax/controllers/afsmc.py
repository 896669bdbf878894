"""Adaptive fuzzy sliding-mode control with time-delay friction estimation (paper eq. 6-20).

    e = alpha_d - alpha,  s = e_dot + c e                                   (eq. 6-8)
    F_hat = mu_{k-1} - M_bar alpha_ddot_meas - C_bar alpha_dot - G_bar       (eq. 16)
    mu = theta^T phi(alpha, alpha_dot) + F_hat + a s + b sat(s / Delta)      (eq. 18-19)
    theta_{k+1} = theta_k + T L phi s,  theta_0 = 0                          (eq. 20, once per sample)

M_bar, C_bar, G_bar are the controller's nominal model. alpha_ddot_meas is the sensor's
acceleration (ideal or backward difference, chosen in the rollout config).

Boundary layer: the paper does not give Delta. The default is Delta = 0.1 rad/s (5.7 deg/s, i.e.
about 2.9 deg of error on the surface s = e_dot + 2 e): large enough that the in-layer gain
a + b / Delta = 25 keeps the sampled sliding loop well damped (pole 1 - (a + b / Delta) T / M,
M = 6.2e-4 at 20 deg) at the converged control period, small enough that b acts as a switching
term during the reaching phase. It is a leaf (``gains.boundary_layer``) and is swept.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from tabjax import plant
from tabjax.controllers import Controller, identity_prepare, tracking_errors
from tabjax.fuzzy import FuzzySets, basis_factors


class AFSMCGains(NamedTuple):
    """a [N s/rad], b [N], c [1/s], L (adaptation rate, [N s/rad^... per unit phi]),
    boundary_layer Delta [rad/s], fuzzy: the membership functions (eq. 35)."""

    a: float = 5.0
    b: float = 2.0
    c: float = 2.0
    L: float = 2.0
    boundary_layer: float = 0.1
    fuzzy: FuzzySets = FuzzySets()


class AFSMCState(NamedTuple):
    """theta: 5 x 5 fuzzy weights [N]; mu_prev: the input held over the last period [N]."""

    theta: Any
    mu_prev: Any


def init(gains: AFSMCGains, nominal) -> AFSMCState:
    """theta(0) = 0 and no previous input."""
    return AFSMCState(theta=jnp.zeros((5, 5)), mu_prev=jnp.zeros(()))


def sliding_surface(gains: AFSMCGains, e, e_dot):
    """s = e_dot + c e [rad/s] (eq. 8)."""
    return e_dot + gains.c * e


def friction_estimate(nominal, mu_prev, alpha, alpha_dot, alpha_ddot):
    """Time-delay estimate F_hat = mu_{t-T} - M_bar alpha_ddot - C_bar alpha_dot - G_bar [N] (eq. 16)."""
    return mu_prev - plant.inverse_dynamics(nominal, alpha, alpha_dot, alpha_ddot)


def step(gains: AFSMCGains, nominal, state: AFSMCState, meas, ref, period_s):
    """One control sample: returns (new state, mu [N], F_hat [N])."""
    e, e_dot = tracking_errors(meas, ref)
    s = sliding_surface(gains, e, e_dot)
    phi_alpha, phi_rate = basis_factors(gains.fuzzy, meas.alpha, meas.alpha_dot)
    fuzzy_term = jnp.sum(phi_alpha[:, None] * state.theta * phi_rate[None, :])
    f_hat = friction_estimate(nominal, state.mu_prev, meas.alpha, meas.alpha_dot, meas.alpha_ddot)
    sat = jnp.clip(s / gains.boundary_layer, -1.0, 1.0)
    mu = fuzzy_term + f_hat + gains.a * s + gains.b * sat
    theta = state.theta + (period_s * gains.L * s) * (phi_alpha[:, None] * phi_rate[None, :])
    return AFSMCState(theta=theta, mu_prev=mu), mu, f_hat


def diagnostics(gains: AFSMCGains, nominal, state: AFSMCState, meas, ref) -> dict:
    """The quantities of the Lyapunov argument (section 4) at this sample, before the update:
    s [rad/s], Delta [rad/s], theta^T phi [N], alpha_dot_a = alpha_d_dot + c e [rad/s],
    alpha_ddot_a = alpha_d_ddot + c e_dot [rad/s^2] and the robust gain b [N]."""
    e, e_dot = tracking_errors(meas, ref)
    phi_alpha, phi_rate = basis_factors(gains.fuzzy, meas.alpha, meas.alpha_dot)
    return {
        "sliding_surface": sliding_surface(gains, e, e_dot),
        "boundary_layer": gains.boundary_layer,
        "fuzzy_term": phi_alpha @ state.theta @ phi_rate,
        "alpha_dot_a": ref.alpha_dot + gains.c * e,
        "alpha_ddot_a": ref.alpha_ddot + gains.c * e_dot,
        "robust_gain": gains.b,
    }


CONTROLLER = Controller(
    name="afsmc",
    description="adaptive fuzzy sliding-mode control with time-delay friction estimate (the paper's)",
    gains_type=AFSMCGains,
    prepare=identity_prepare,
    init=init,
    step=step,
    estimates_friction=True,
    diagnostics=diagnostics,
)
