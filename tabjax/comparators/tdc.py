"""Time-delay control, TDC (Youcef-Toumi & Ito 1990; Hsia & Gao 1990), on the bending tip.

Written on tabjax's public extension API only (``import tabjax``).

Law (sampled every T, its output held over the period):

    e = alpha_d - alpha,  e_dot = alpha_d_dot - alpha_dot
    mu[k] = M_bar(alpha_k) (alpha_d_ddot + K_D e_dot + K_P e) + H_hat[k]
    H_hat[k] = h[k - n + 1],   h[j] = mu[j - 1] - M_bar(alpha_j) alpha_ddot_meas[j]          (L = n T)

The plant M alpha_ddot + H = mu, H = C alpha_dot + G + F_f (+ (M - M_bar) alpha_ddot), is split
into the nominal inertia M_bar (the controller's model, evaluated at the angle) and everything
else, H, which TDC does not model: it estimates it from the last input and the acceleration that
input produced. ``alpha_ddot_meas[j]`` is the rollout's acceleration measurement at sample j, the
acceleration produced by the command held over [j - 1, j] (ideal, or the backward difference of
the rate); so h[j] pairs mu[j - 1] with it, and with M_bar = M it is exactly H(t_j). The time
delay L = n T (``lag_samples`` n, 1 <= n <= MAX_LAG_SAMPLES) uses the estimate measured n - 1
samples ago, h[k - n + 1] = mu[k - n] - M_bar alpha_ddot at sample k - n + 1 (M_bar at the
angle of that sample, where the pairing is exact). n = 1 is the one-sample estimate: mu[k - 1]
paired with the acceleration measured now, as the proposed controller's eq. 16 pairs them.
Before the first sample the tip is at rest under zero input, h = 0.

Substituting the law into the plant (M_bar = M): the acceleration over [k, k + 1] is
alpha_d_ddot + K_D e_dot + K_P e + (H_hat - H) / M, so the error obeys the designed dynamics

    e_ddot + K_D e_dot + K_P e = (H - H_hat) / M

whose right-hand side, the estimation error, is O(n T dH/dt): the error dynamics are the
designed ones up to O(T) (tests/comparators/test_comparator_tdc.py checks both).

``friction_estimate`` (the step's third output) is the friction part of H_hat at the present
state, F_hat = H_hat - C_bar(alpha_k, alpha_dot_k) alpha_dot_k - G_bar(alpha_k): the friction the
law compensates now. On the nominal plant F_f - F_hat = H - H_hat, the force error that drives
the error dynamics above, so ``max_tde_error`` is exactly the law's compensation error; at n = 1
F_hat is the proposed controller's eq. 16.

Identity with the proposed controller (eq. 19) at L = T: with theta = 0 and b = 0,
mu_TDC - mu_AFSMC = M_bar alpha_d_ddot + C_bar alpha_dot + G_bar + (M_bar K_D - a) e_dot
+ (M_bar K_P - a c) e; the AFSMC is TDC with the state-dependent gains K_D = a / M_bar,
K_P = a c / M_bar and without the feedforward M_bar alpha_d_ddot + C_bar alpha_dot + G_bar
(it relies on its fuzzy term for that), plus the robust and adaptive terms.

Default gains: critically damped error dynamics, K_P = omega^2, K_D = 2 omega, at
omega = 20 rad/s (K_P = 400 1/s^2, K_D = 40 1/s), n = 1. Why this bandwidth:
- the sampled loop does not limit it at T = 1e-5 s: the law leaves a double integrator (the
  estimate cancels H each sample), and a zero-order-held PD on it stays stable up to
  omega T = 1 (critical damping; the spectral radius reaches 1 there); omega T = 2e-4 here,
  anywhere on the nominal plant in 5-25 deg (M_bar(alpha) scales the law and drops out);
- what it does limit is the error the estimate leaves: (H - H_hat) / M ~ n' T |dF_f/dt| / M
  (n' = n - 1/2 for the ideal acceleration, n for the backward difference) gives a residual
  tracking error of about n' T |dF_f/dt| / (M K_P); with F_f = sin t, T = 1e-5 s,
  M(20 deg) = 6.2e-4 and K_P = 400 that is 0.001 deg at n = 1 (measured with 10 RK4 plant steps
  per period: 0.0012 deg ideal, 0.0023 deg backward difference; 0.0046 deg at n = 3), far inside
  the paper's 0.05 deg; K_P = 100 gives four times as much. On the paper's discretisation (one
  semi-implicit Euler step per period, ideal acceleration) friction and C alpha_dot are held
  over the period, the one-sample estimate is exact at the samples (max_tde_error 4e-16 N) and
  the final error is 6e-12 deg;
- and the step's demand: the 15 deg step settles to 0.3 deg once (1 + omega t) e^(-omega t)
  = 0.02, omega t = 5.83, i.e. 0.292 s, with no overshoot (critical damping, zero initial rate
  error), a peak rate of e_0 omega / e = 110 deg/s and an initial force M_bar(5 deg) K_P e_0 =
  1.03 N, below the proposed controller's a s + b = 4.6 N; a faster design buys little (the
  paper's specification is 3 s) at a force and rate that grow like omega^2 and omega.
Robustness: the estimate's own loop, mu[k] = (1 - M_bar / M) mu[k - 1] + ..., needs
0 < M_bar < 2 M (Youcef-Toumi & Ito's condition): a true mass below half the nominal one
destabilises it (measured on tracking_step at T = 2e-5 s: m / m_bar = 0.3 diverges, 0.6 to 3
track). Measured on the paper's experiments (docs/comparators_part_a.md): settling 0.29 s
(step), 0.27 s (sine), final errors below 2e-6 deg, the triangle's corners 0.11 deg (no
integral or adaptive action smooths the reference's rate jumps).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

import tabjax

#: the static length of the estimate's buffer: lag_samples is clipped to [1, MAX_LAG_SAMPLES]
MAX_LAG_SAMPLES = 16


class TDCGains(NamedTuple):
    """kp: K_P [1/s^2]; kd: K_D [1/s]; lag_samples: n, the time delay L = n T of the estimate
    (a float leaf, cast to an integer and clipped to [1, MAX_LAG_SAMPLES] inside the law)."""

    kp: float = 400.0
    kd: float = 40.0
    lag_samples: float = 1.0


class TDCState(NamedTuple):
    """mu_prev: the command of the last sample, mu[k - 1] [N]; estimates: the perturbation
    estimates h[k - 1], ..., h[k - MAX_LAG_SAMPLES + 1] [N] of the past samples (newest first),
    one scalar each."""

    mu_prev: Any
    estimates: Any


def init(gains: TDCGains, nominal) -> TDCState:
    """No previous input, and the tip at rest under zero input before the first sample (h = 0)."""
    return TDCState(mu_prev=jnp.zeros(()), estimates=tuple(jnp.zeros(()) for _ in range(MAX_LAG_SAMPLES - 1)))


def lag_index(gains: TDCGains):
    """n - 1 for the buffer [h[k], h[k - 1], ...]: lag_samples cast to an integer in [1, MAX]."""
    n = jnp.clip(jnp.asarray(gains.lag_samples).astype(jnp.int32), 1, MAX_LAG_SAMPLES)
    return n - 1


def select(index, values):
    """values[index] for an integer index (under vmap: batched) in [0, len(values)), by a chain
    of selects: exact, and elementwise over a batch (an index into jnp.stack(values) by a
    batched value is a gather instead)."""
    out = values[0]
    for i in range(1, len(values)):
        out = jnp.where(index == i, values[i], out)
    return out


def step(gains: TDCGains, nominal, state: TDCState, meas, ref, period_s):
    """One control sample: (new state, mu [N], friction estimate F_hat [N])."""
    e, e_dot = tabjax.tracking_errors(meas, ref)
    m_bar = tabjax.plant.inertia(nominal, meas.alpha)
    # the estimate measured now: the last command paired with the acceleration it produced
    h_now = state.mu_prev - m_bar * meas.alpha_ddot
    buffer = (h_now,) + tuple(state.estimates)
    h_hat = select(lag_index(gains), buffer)
    mu = m_bar * (ref.alpha_ddot + gains.kd * e_dot + gains.kp * e) + h_hat
    f_hat = (h_hat - tabjax.plant.coriolis(nominal, meas.alpha, meas.alpha_dot) * meas.alpha_dot
             - tabjax.plant.elastic(nominal, meas.alpha))
    return TDCState(mu_prev=mu, estimates=buffer[:-1]), mu, f_hat


CONTROLLER = tabjax.Controller(
    name="tdc",
    description="time-delay control: M_bar (alpha_d_ddot + K_D e_dot + K_P e) + time-delay estimate of the rest",
    gains_type=TDCGains,
    prepare=tabjax.identity_prepare,
    init=init,
    step=step,
    estimates_friction=True,
    settings=dict(control_period_s=1e-5, plant_step_s=1e-5),
)
