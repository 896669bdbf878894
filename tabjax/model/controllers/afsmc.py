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

import functools
import operator
from typing import Any, NamedTuple

import jax.numpy as jnp
from jax import lax

from tabjax.model import plant
from tabjax.model.controllers._base import Controller, identity_prepare, tracking_errors
from tabjax.model._fuzzy import FuzzySets, basis_factor_lists
from tabjax.model._arrays import materialize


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
    """theta: the 5 x 5 fuzzy weights theta_ij [N] (alpha set i, rate set j) as a tuple of 25
    scalars in row-major order (see :func:`weights`); mu_prev: the input held over the last
    period [N]. One scalar per weight, so that under vmap each weight is one array over the
    batch and the update and theta^T phi are elementwise over the batch."""

    theta: Any
    mu_prev: Any


def init(gains: AFSMCGains, nominal) -> AFSMCState:
    """theta(0) = 0 and no previous input."""
    n = len(gains.fuzzy.alpha_centres_deg) * len(gains.fuzzy.rate_centres_deg_s)
    return AFSMCState(theta=tuple(jnp.zeros(()) for _ in range(n)), mu_prev=jnp.zeros(()))


def weights(state: AFSMCState, sets: FuzzySets = FuzzySets()):
    """The fuzzy weights as a matrix of shape (alpha sets, rate sets) of ``sets``."""
    return jnp.reshape(jnp.stack(state.theta), (len(sets.alpha_centres_deg), len(sets.rate_centres_deg_s)))


def _fuzzy_term(theta, phi_alpha, phi_rate):
    """theta^T phi = sum_ij phi_alpha[i] theta_ij phi_rate[j]."""
    n = len(phi_rate)
    rows = [functools.reduce(operator.add, [theta[i * n + j] * phi_rate[j] for j in range(n)])
            for i in range(len(phi_alpha))]
    return functools.reduce(operator.add, [p * row for p, row in zip(phi_alpha, rows)])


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
    # computed once each (materialize): otherwise XLA recomputes the basis inside each of the 25
    # weight updates and theta^T phi inside each consumer of mu
    phi_alpha, phi_rate = materialize(basis_factor_lists(gains.fuzzy, meas.alpha, meas.alpha_dot))
    fuzzy_term = materialize(_fuzzy_term(state.theta, phi_alpha, phi_rate))
    f_hat = friction_estimate(nominal, state.mu_prev, meas.alpha, meas.alpha_dot, meas.alpha_ddot)
    sat = jnp.clip(s / gains.boundary_layer, -1.0, 1.0)
    mu = fuzzy_term + f_hat + gains.a * s + gains.b * sat
    # + 0 theta^T phi, an ordering and not a derivative (exact while theta^T phi is finite; a
    # member where it is not has failed): XLA orders kernels by data only, so the update of the
    # weights now runs after theta^T phi has read them and writes them in place, instead of
    # copying all 25 every sample
    rate = materialize(period_s * gains.L * s + 0.0 * lax.stop_gradient(fuzzy_term))
    phi = [p * q for p in phi_alpha for q in phi_rate]  # row-major, as theta
    theta = tuple(w + rate * phi_ij for w, phi_ij in zip(state.theta, phi))
    return AFSMCState(theta=theta, mu_prev=mu), mu, f_hat


def diagnostics(gains: AFSMCGains, nominal, state: AFSMCState, meas, ref) -> dict:
    """The quantities of the Lyapunov argument (section 4) at this sample, before the update:
    s [rad/s], Delta [rad/s], theta^T phi [N], alpha_dot_a = alpha_d_dot + c e [rad/s],
    alpha_ddot_a = alpha_d_ddot + c e_dot [rad/s^2] and the robust gain b [N]."""
    e, e_dot = tracking_errors(meas, ref)
    phi_alpha, phi_rate = basis_factor_lists(gains.fuzzy, meas.alpha, meas.alpha_dot)
    return {
        "sliding_surface": sliding_surface(gains, e, e_dot),
        "boundary_layer": gains.boundary_layer,
        "fuzzy_term": _fuzzy_term(state.theta, phi_alpha, phi_rate),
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
