"""An independent float64 reference of the closed loop in plain NumPy/SciPy.

Written from the paper and the documented conventions (docs/model.md) alone: it imports nothing of tabjax. The proposed controller is
the same sampled-data algorithm (zero-order hold, semi-implicit Euler plant, ideal acceleration
measurement); the PID is the continuous-time law integrated with SciPy's Radau solver.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

DEG = math.pi / 180.0
M_KG, E_PA, D_M, L_M = 0.01, 500.0, 0.003, 0.15
K_G = 5 * math.pi * E_PA * D_M**4 / (64 * L_M)


def inertia(alpha):
    return M_KG * L_M**2 / (3 * alpha**2)


def coriolis(alpha, rate):
    return -M_KG * L_M**2 * rate / (3 * alpha**3)


def accel(alpha, rate, mu, friction):
    return (mu - friction - coriolis(alpha, rate) * rate - K_G * alpha) / inertia(alpha)


ALPHA_CENTRES = np.array([5 * (9 - math.pi) / 2, 5 * (18 - math.pi) / 4, 22.5, 5 * (18 + math.pi) / 4, 5 * (9 + math.pi) / 2])
RATE_CENTRES = np.array([5 * math.pi / 3, 5 * math.pi / 6, 0.0, -5 * math.pi / 6, -5 * math.pi / 3])


def fuzzy_basis(alpha_deg, rate_deg_s, sigma1=1.39, sigma2=0.93):
    """25 normalised rule strengths, shape (5, 5), by explicit log-sum-exp over all 25 products."""
    log_products = (-(alpha_deg - ALPHA_CENTRES)[:, None] ** 2 / (2 * sigma1**2)
                    - (rate_deg_s - RATE_CENTRES)[None, :] ** 2 / (2 * sigma2**2))
    top = log_products.max()
    w = np.exp(log_products - top)
    return w / w.sum()


def afsmc_step_response(tf=2.0, period=1e-5, target_deg=20.0, alpha0_deg=5.0, a=5.0, b=2.0, c=2.0, gain_l=2.0,
                        delta=0.1, record_every=100):
    """Rollout of the proposed controller on the step experiment with F_f = sin t.
    Returns t, alpha [rad], mu [N] at every record_every-th sample."""
    n = int(round(tf / period))
    alpha, rate, mu_prev = alpha0_deg * DEG, 0.0, 0.0
    target = target_deg * DEG
    theta = np.zeros((5, 5))
    out_t, out_alpha, out_mu = [], [], []
    for k in range(n):
        t = k * period
        friction = math.sin(t)
        acc_meas = accel(alpha, rate, mu_prev, friction)  # ideal: plant acceleration under the held input
        e, e_dot = target - alpha, -rate
        s = e_dot + c * e
        phi = fuzzy_basis(alpha / DEG, rate / DEG)
        f_hat = mu_prev - inertia(alpha) * acc_meas - coriolis(alpha, rate) * rate - K_G * alpha
        mu = float(np.sum(theta * phi)) + f_hat + a * s + b * min(1.0, max(-1.0, s / delta))
        theta = theta + period * gain_l * s * phi
        if k % record_every == 0:
            out_t.append(t), out_alpha.append(alpha), out_mu.append(mu)
        # semi-implicit Euler with mu held over the period
        rate = rate + period * accel(alpha, rate, mu, friction)
        alpha = alpha + period * rate
        mu_prev = mu
    return np.array(out_t), np.array(out_alpha), np.array(out_mu)


def pid_step_response(t_eval, target_deg=20.0, alpha0_deg=5.0, kp=1000.0, ki=3000.0, kd=200.0):
    """Continuous-time PID on the step experiment with F_f = sin t (Radau, rtol 1e-10).
    Returns alpha [rad] at t_eval."""
    target = target_deg * DEG

    def rhs(t, y):
        alpha, rate, integral = y
        e, e_dot = target - alpha, -rate
        mu = kp * e + ki * integral + kd * e_dot
        return [rate, accel(alpha, rate, mu, math.sin(t)), e]

    def jac(t, y):
        alpha, rate, integral = y
        eps = 1e-7
        base = np.array(rhs(t, y))
        cols = []
        for i in range(3):
            yy = np.array(y, float)
            step = eps * max(1.0, abs(yy[i]))
            yy[i] += step
            cols.append((np.array(rhs(t, yy)) - base) / step)
        return np.stack(cols, axis=1)

    sol = solve_ivp(rhs, (0.0, float(t_eval[-1])), [alpha0_deg * DEG, 0.0, 0.0], method="Radau", jac=jac,
                    t_eval=t_eval, rtol=1e-10, atol=1e-12)
    assert sol.success, sol.message
    return sol.y[0]
