"""Linear active disturbance rejection control ("adrc"), a comparator from the literature.

Sources: Gao (2003, "Scaling and bandwidth-parameterization based controller tuning", Proc. ACC,
pp. 4989-4996) for the linear extended state observer (ESO) and its bandwidth parameterisation;
Han (2009, "From PID to active disturbance rejection control", IEEE TIE 56:900) for ADRC;
Miklosovic, Radke & Gao (2006, "Discrete implementation and generalization of the extended state
observer", Proc. ACC) for the discrete (current) ESO used here.

The plant as ADRC sees it: y = alpha (the measured angle, the only signal the law uses) and

    y_ddot = b0 u + f,   b0 = 1 / M_bar(alpha),   f = y_ddot - b0 u   (the "total disturbance")

with M_bar(alpha) = m L^2 / (3 alpha^2) the nominal inertia evaluated at the measured angle each
sample (a known, state-dependent input gain: the inertia varies 16-fold between 5 and 20 deg, so a
constant b0 would leave most of the plant's gain in f). On the nominal plant,
f = -(C alpha_dot + G + F_f) / M. The third-order linear ESO (x = (y, y_dot, f)):

    z_dot = A z + B b0 u + l (y - z1),   A = [[0, 1, 0], [0, 0, 1], [0, 0, 0]],  B = (0, 1, 0),
    l = (3 w_o, 3 w_o^2, w_o^3)        (all three poles of A - l e1^T at -w_o)

and the control law, a PD of bandwidth w_c on the observer's states with the reference's
acceleration as feed-forward (k_p = w_c^2, k_d = 2 w_c; closed-loop error e_ddot + k_d e_dot +
k_p e = 0 once z = x):

    mu = u = (k_p (alpha_d - z1) + k_d (alpha_d_dot - z2) + alpha_d_ddot - z3) / b0        [N]

Discretisation (once per control period T): the current discrete ESO of Miklosovic, Radke & Gao
(2006, "CDESO"), an observer designed on the exact zero-order-hold model of the augmented plant
(u held over the period, f constant over it):

    x[k+1] = Phi x[k] + Gamma b0 u[k],  Phi = [[1, T, T^2/2], [0, 1, T], [0, 0, 1]],
                                        Gamma = (T^2/2, T, 0)
    correction (sample k, with y[k]):  z[k] = z^-[k] + l_c (y[k] - z1^-[k])
    law:                               u[k] from z[k] (no latency: it uses y[k])
    prediction:                        z^-[k+1] = Phi z[k] + Gamma b0 u[k]
    l_c = (1 - beta^3,  3 (1 - beta)^2 (1 + beta) / (2 T),  (1 - beta)^3 / T^2),  beta = exp(-w_o T)

so that the estimation error obeys eps[k+1] = (I - l_c e1^T) Phi eps[k] (+ the change of f over
the period), with all three poles at beta = exp(-w_o T): the exact image of the continuous poles
-w_o, stable for every T > 0 (forward Euler of the continuous ESO would need w_o T < 2), with
l_c -> (3 w_o, 3 w_o^2, w_o^3) T as T -> 0. Because Phi and Gamma are the plant's own ZOH model,
the error is independent of u (the separation principle holds sample by sample on a double
integrator). (1 - beta) is computed as -expm1(-w_o T). The observer starts at the first
measurement: z^-[0] = (y[0], 0, 0) (the tip at rest, f unknown: 0).

Default gains and why (T = 1e-5 s, the proposed controller's converged period, the default run):
- The friction is large against the inertia: F_f = sin t [N] over M ~ 6e-4 N s^2/rad (20 deg) is
  |f| ~ 1.6e3 rad/s^2, changing at |f_dot| ~ 1.6e3 rad/s^3. The ESO's steady lag on a ramp-like f
  is e1 = f_dot / w_o^3, e2 = 3 f_dot / w_o^2, e3 = 3 f_dot / w_o, and the tracking error that
  leaves is about (k_p e1 + k_d e2 + e3) / k_p ~ 3 f_dot / (w_o w_c^2).
- w_o = 1e4 rad/s (w_o T = 0.1: ten samples per observer time constant) and w_c = 40 rad/s
  (w_o / w_c = 250, the step's 15 deg error falls to the 0.3 deg band in 5.83 / w_c = 0.15 s)
  give a predicted residual 3 f_dot / (w_o w_c^2) ~ 3e-4 rad (0.017 deg).

friction_estimate: F_hat = -M_bar z3 - C_bar(alpha, z2) z2 - G_bar (the ESO's f mapped back
through the nominal model, exact when the plant is the nominal model, as eq. 16's estimate is;
it lags F_f by the observer's dynamics); estimates_friction=True.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

import tabjax


class ADRCGains(NamedTuple):
    """observer_bandwidth w_o [rad/s]: ESO poles at -w_o; controller_bandwidth w_c [rad/s]:
    k_p = w_c^2 [1/s^2], k_d = 2 w_c [1/s]."""

    observer_bandwidth: float = 1.0e4
    controller_bandwidth: float = 40.0


class ADRCState(NamedTuple):
    """z1 [rad], z2 [rad/s], z3 [rad/s^2]: the ESO's predicted estimates z^- of y, y_dot and f
    at the next sample (before its correction); started: 0 before the first sample (the observer
    then starts at the measurement), 1 after."""

    z1: Any
    z2: Any
    z3: Any
    started: Any


def init(gains: ADRCGains, nominal) -> ADRCState:
    """Zero states; the first sample sets z = (y[0], 0, 0)."""
    zero = jnp.zeros(())
    return ADRCState(z1=zero, z2=zero, z3=zero, started=zero)


def observer_gains(w_o, period_s):
    """The current discrete ESO's gains l_c = (l1 [1], l2 [1/s], l3 [1/s^2]) for poles at
    beta = exp(-w_o T) (Miklosovic, Radke & Gao 2006)."""
    d = -jnp.expm1(-w_o * period_s)                               # 1 - beta
    return d * (3.0 + d * (d - 3.0)), 1.5 * d * d * (2.0 - d) / period_s, d**3 / period_s**2


def observer_correct(w_o, period_s, z1, z2, z3, y):
    """The correction with the measurement y [rad]: z = z^- + l_c (y - z1^-)."""
    l1, l2, l3 = observer_gains(w_o, period_s)
    innovation = y - z1
    return z1 + l1 * innovation, z2 + l2 * innovation, z3 + l3 * innovation


def observer_predict(period_s, z1, z2, z3, b0u):
    """The prediction z^-[k+1] = Phi z[k] + Gamma b0 u[k] over one period with b0 u [rad/s^2]
    held: the exact ZOH step of the double integrator with f = z3 constant."""
    acc = z3 + b0u
    return z1 + period_s * (z2 + 0.5 * period_s * acc), z2 + period_s * acc, z3


def step(gains: ADRCGains, nominal, state: ADRCState, meas, ref, period_s):
    """One control sample: returns (new state, mu [N], F_hat [N])."""
    y = meas.alpha
    started = state.started > 0.5
    z1, z2, z3 = observer_correct(
        gains.observer_bandwidth, period_s,
        jnp.where(started, state.z1, y), jnp.where(started, state.z2, 0.0 * y), jnp.where(started, state.z3, 0.0 * y), y)
    w_c = gains.controller_bandwidth
    m_bar = tabjax.plant.inertia(nominal, y)                      # 1 / b0
    b0u = w_c * w_c * (ref.alpha - z1) + 2.0 * w_c * (ref.alpha_dot - z2) + ref.alpha_ddot - z3
    mu = m_bar * b0u
    f_hat = -m_bar * z3 - tabjax.plant.coriolis(nominal, y, z2) * z2 - tabjax.plant.elastic(nominal, y)
    n1, n2, n3 = observer_predict(period_s, z1, z2, z3, b0u)
    return ADRCState(z1=n1, z2=n2, z3=n3, started=1.0 + 0.0 * state.started), mu, f_hat


CONTROLLER = tabjax.Controller(
    name="adrc",
    description="linear ADRC: third-order ESO (bandwidth w_o, b0 = 1 / M_bar(alpha)) + PD of bandwidth w_c (Gao 2003)",
    gains_type=ADRCGains,
    prepare=tabjax.identity_prepare,
    init=init,
    step=step,
    estimates_friction=True,
)
