"""Time-delay estimation + super-twisting sliding mode ("tde_sta"), a comparator from the literature.

Sources: the super-twisting algorithm (STA) of Levant (1993, "Sliding order and sliding accuracy in
sliding mode control", Int. J. Control 58:1247; 1998, "Robust exact differentiation via sliding
mode technique", Automatica 34:379), its strict Lyapunov function and convergence-time bound of
Moreno & Osorio (2012, "Strict Lyapunov functions for the super-twisting algorithm", IEEE TAC
57:1035), and the time-delay estimate (TDE) of Youcef-Toumi & Ito (1990) / Hsia & Gao (1990), paired
here as the paper's eq. 16 pairs it (the one-sample estimate). TDE-based equivalent control with a
sliding-mode robust term is common in robot control (e.g. Jin, Lee, Chang & Choi 2009, IEEE TIE
56:3593, with a terminal sliding mode).

The law, sampled every T (its mu held, zero-order hold):

    e = alpha_d - alpha,  e_dot = alpha_d_dot - alpha_dot,  s = e_dot + c e             [rad/s]
    H_hat = mu[k-1] - M_bar alpha_ddot_meas                   (one-sample TDE, as eq. 16)   [N]
    mu = H_hat + M_bar (alpha_d_ddot + c e_dot) + M_bar (k1 |s|^(1/2) sign s + v)          [N]
    v[k+1] = v[k] + T k2 sign s[k],  v[0] = 0                 (forward Euler, once per sample)

M_bar = M_bar(alpha) is the nominal inertia at the measured angle; alpha_ddot_meas is the rollout's
acceleration measurement (ideal, or a backward difference of the rate): at sample k, the
acceleration produced by mu[k-1] held over the last period. H_hat estimates
H = C alpha_dot + G + F_f + (M - M_bar) alpha_ddot, everything but the nominal inertia term.
With H_hat = H (exact on the nominal plant with the ideal measurement at the sample),
M_bar alpha_ddot = mu - H gives alpha_ddot = alpha_d_ddot + c e_dot + k1 |s|^(1/2) sign s + v, so

    s_dot = e_ddot + c e_dot = -k1 |s|^(1/2) sign s - v,   v_dot = k2 sign s,

the standard unperturbed STA (x1 = s, x2 = -v: x1_dot = -k1 |x1|^(1/2) sign x1 + x2,
x2_dot = -k2 sign x1). A TDE error H - H_hat = d enters as a perturbation -d / M_bar of s_dot;
the STA rejects it exactly when |d/dt (d / M_bar)| <= L with k2 > L and k1 large enough
(Levant's choice k1 = 1.5 sqrt(L), k2 = 1.1 L; Moreno & Osorio 2012 give a sufficient condition
from the same Lyapunov function). Once s = 0: e_dot = -c e, e decays at rate c.

Convergence time (unperturbed, Moreno & Osorio 2012): with zeta = (|x1|^(1/2)
sign x1, x2), V = zeta^T P zeta, P = 1/2 [[4 k2 + k1^2, -k1], [-k1, 2]], one has
V_dot = -|x1|^(-1/2) zeta^T Q zeta, Q = k1/2 [[2 k2 + k1^2, -k1], [-k1, 1]], hence
V_dot <= -gamma V^(1/2) with gamma = lambda_min(P)^(1/2) lambda_min(Q) / lambda_max(P), and
s = v = 0 is reached at the latest at

    t_c <= 2 V(x0)^(1/2) / gamma.

Using |zeta_1| <= ||zeta|| the same V gives the tighter gamma' = lambda_min(Q) / lambda_max(P)^(1/2)
(:func:`convergence_time_bound`, ``tight=True``). With P of the gains themselves this bound grows
with the gains (P's fixed entries do not scale with them): it is applied to the STA normalised by
its homogeneity, x1 / k2, x2 / k2 with gains (k1 / sqrt(k2), 1), whose trajectories are the same
in the same time; the bound then scales like the true time, sqrt(s0 / k2). The sampled law
reaches a band |s| = O(T^2) (Levant 1993: sampled second-order sliding has accuracy
|s| <= a T^2, |s_dot| <= b T), and on this plant the one-sample TDE error adds O(T) to s_dot.

Units: c [1/s]; k1 [rad^(1/2) s^(-3/2)] (k1 |s|^(1/2) is an acceleration, rad/s^2);
k2 [rad/s^3]; v [rad/s^2].

Default gains and why (T = 1e-5 s, the proposed controller's converged period, the default run):
- c = 2 /s, the paper's sliding surface (eq. 34), so that the comparison with the proposed
  controller differs only in the robust term and the absence of the fuzzy term. On the surface a
  15 deg step error falls to the 0.3 deg settling band in ln(50) / c = 1.96 s.
- k1 = 15, k2 = 110: Levant's rule with a perturbation-rate bound L = 100 rad/s^3, i.e. a TDE
  error (divided by M_bar ~ 6e-4 N s^2 at 20 deg) that changes by up to 0.06 N/s, well above
  what the one-sample estimate leaves on the nominal plant (~0, its error is O(T)), with room for
  model mismatch. From s0 = c e0 = 0.52 rad/s (the 15 deg step) s reaches zero in 0.126 s
  (normalised Moreno-Osorio bound 2.86 s, tight 1.39 s); near s = 0 the sampled switching
  leaves |s| <= 1.06 k2 T^2 = 1.2e-8 rad/s and |v| <= 4 k2 T = 4.4e-3 rad/s^2 (measured), mu
  chattering of M_bar k2 T ~ 1e-6 N per sample.

friction_estimate: F_hat = H_hat - C_bar alpha_dot - G_bar (eq. 16's estimate; estimates_friction).
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax.numpy as jnp

import tabjax


class TDESTAGains(NamedTuple):
    """c [1/s]: sliding surface s = e_dot + c e; k1 [rad^(1/2)/s^(3/2)]: the STA's
    k1 |s|^(1/2) sign s [rad/s^2]; k2 [rad/s^3]: v_dot = k2 sign s."""

    c: float = 2.0
    k1: float = 15.0
    k2: float = 110.0


class TDESTAState(NamedTuple):
    """v: the STA's integral term [rad/s^2]; mu_prev: the input held over the last period [N]."""

    v: Any
    mu_prev: Any


def init(gains: TDESTAGains, nominal) -> TDESTAState:
    """v(0) = 0 and no previous input."""
    return TDESTAState(v=jnp.zeros(()), mu_prev=jnp.zeros(()))


def sliding_surface(gains: TDESTAGains, e, e_dot):
    """s = e_dot + c e [rad/s]."""
    return e_dot + gains.c * e


def _signed_sqrt(s):
    """|s|^(1/2) sign s, with a zero (and finite) derivative at s = 0 (a where-guarded sqrt)."""
    mag = jnp.abs(s)
    safe = jnp.where(mag > 0.0, mag, 1.0)
    return jnp.where(mag > 0.0, jnp.sqrt(safe) * jnp.sign(s), 0.0 * s)


def step(gains: TDESTAGains, nominal, state: TDESTAState, meas, ref, period_s):
    """One control sample: returns (new state, mu [N], F_hat [N])."""
    e, e_dot = tabjax.tracking_errors(meas, ref)
    s = sliding_surface(gains, e, e_dot)
    m_bar = tabjax.plant.inertia(nominal, meas.alpha)
    h_hat = state.mu_prev - m_bar * meas.alpha_ddot
    twisting = gains.k1 * _signed_sqrt(s) + state.v
    mu = h_hat + m_bar * (ref.alpha_ddot + gains.c * e_dot) + m_bar * twisting
    f_hat = (h_hat - tabjax.plant.coriolis(nominal, meas.alpha, meas.alpha_dot) * meas.alpha_dot
             - tabjax.plant.elastic(nominal, meas.alpha))
    v = state.v + period_s * gains.k2 * jnp.sign(s)
    return TDESTAState(v=v, mu_prev=mu), mu, f_hat


def convergence_time_bound(k1: float, k2: float, s0: float, v0: float = 0.0, *, normalized: bool = True,
                           tight: bool = False) -> float:
    """Upper bound [s] on the time the unperturbed STA s_dot = -k1 |s|^(1/2) sign s - v,
    v_dot = k2 sign s takes from (s0 [rad/s], v0 [rad/s^2]) to s = v = 0: 2 V(x0)^(1/2) / gamma
    (Moreno & Osorio 2012; see the module docstring). ``normalized``: applied to the STA scaled
    by its homogeneity (s / k2, v / k2, gains k1 / sqrt(k2) and 1: the same trajectories in the
    same time), which makes the bound scale like the true time, sqrt(s0 / k2); without it, with P
    of the given gains, the bound grows with the gains (valid, but ~900x the true time at the
    defaults). ``tight``: gamma' = lambda_min(Q) / lambda_max(P)^(1/2). Plain Python floats."""
    if normalized:
        k1, s0, v0, k2 = k1 / math.sqrt(k2), s0 / k2, v0 / k2, 1.0
    x1, x2 = float(s0), -float(v0)
    z1 = math.copysign(math.sqrt(abs(x1)), x1)
    p11, p12, p22 = 0.5 * (4.0 * k2 + k1 * k1), -0.5 * k1, 1.0
    q11, q12, q22 = 0.5 * k1 * (2.0 * k2 + k1 * k1), -0.5 * k1 * k1, 0.5 * k1

    def eig(a, b, d):
        mean, rad = 0.5 * (a + d), math.hypot(0.5 * (a - d), b)
        return mean - rad, mean + rad

    p_min, p_max = eig(p11, p12, p22)
    q_min, _ = eig(q11, q12, q22)
    v = p11 * z1 * z1 + 2.0 * p12 * z1 * x2 + p22 * x2 * x2
    gamma = q_min / math.sqrt(p_max) if tight else math.sqrt(p_min) * q_min / p_max
    return 2.0 * math.sqrt(v) / gamma


CONTROLLER = tabjax.Controller(
    name="tde_sta",
    description="time-delay estimation + super-twisting sliding mode (Levant; Moreno & Osorio 2012)",
    gains_type=TDESTAGains,
    prepare=tabjax.identity_prepare,
    init=init,
    step=step,
    estimates_friction=True,
)
