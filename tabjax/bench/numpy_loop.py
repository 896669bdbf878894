"""The closed loop written in plain NumPy, vectorised over the batch: what a user would write
instead of tabjax, and the baseline of ``python -m tabjax.bench``.

It implements the same algorithms as the JAX engine on the step experiment with sinusoidal
friction (one amplitude per batch member): the proposed controller sampled at T with zero-order
hold and a semi-implicit Euler plant, and the comparators as continuous-time laws integrated
with the plant by ROS2 (analytic Jacobian) after the same graded start; the same status rules
and the same online metrics. It imports no JAX.
"""
from __future__ import annotations

import math

import numpy as np

DEG = math.pi / 180.0
RAD_TO_DEG = 180.0 / math.pi
ALPHA_CENTRES = np.array([5 * (9 - math.pi) / 2, 5 * (18 - math.pi) / 4, 22.5, 5 * (18 + math.pi) / 4, 5 * (9 + math.pi) / 2])
RATE_CENTRES = np.array([5 * math.pi / 3, 5 * math.pi / 6, 0.0, -5 * math.pi / 6, -5 * math.pi / 3])
GAMMA = 1.0 + 1.0 / math.sqrt(2.0)


class Plant:
    """Paper parameters (eq. 33)."""

    m, E, D, L = 0.01, 500.0, 0.003, 0.15
    k_g = 5 * math.pi * 500.0 * 0.003**4 / (64 * 0.15)
    ml2 = 0.01 * 0.15**2


def _accel(alpha, rate, mu, friction):
    """(mu - F - C rate - G) / M with M = m L^2 / (3 alpha^2), C rate = -m L^2 rate^2 / (3 alpha^3)."""
    return 3 * alpha**2 * (mu - friction - Plant.k_g * alpha) / Plant.ml2 + rate**2 / alpha


class Metrics:
    """The online metrics of tabjax.sim.metrics, vectorised over the batch."""

    def __init__(self, n, dtype, tf, target, alpha0):
        z = lambda: np.zeros(n, dtype)
        self.iae, self.ise, self.itae, self.effort, self.tv, self.du_power = z(), z(), z(), z(), z(), z()
        self.time_active = z()
        self.final_sum, self.final_count, self.late, self.max_u = z(), z(), z(), z()
        self.peak = np.full(n, -np.inf, dtype)
        self.last_outside, self.outside_now = z(), np.zeros(n, bool)
        self.mu_last, self.max_tde = z(), z()
        self.first = True
        self.tf, self.target, self.sign = tf, target, np.sign(target - alpha0)

    def update(self, active, t, dt, e, alpha, mu, friction_error):
        w = np.where(active, dt, 0.0)
        ae = np.abs(e)
        self.iae += w * ae
        self.ise += w * e * e
        self.itae += w * t * ae
        self.peak = np.where(active, np.maximum(self.peak, (alpha - self.target) * self.sign), self.peak)
        outside = ae > 0.3 * DEG
        self.last_outside = np.where(active & outside, t + dt, self.last_outside)
        self.outside_now = np.where(active, outside, self.outside_now)
        final = active & (t >= self.tf - 2.0)
        self.final_sum += np.where(final, ae, 0.0)
        self.final_count += np.where(final, 1.0, 0.0)
        self.late = np.where(active & (t >= 3.0), np.maximum(self.late, ae), self.late)
        self.effort += w * mu * mu
        self.time_active += w
        self.max_u = np.where(active, np.maximum(self.max_u, np.abs(mu)), self.max_u)
        if not self.first:
            self.tv += np.where(active, np.abs(mu - self.mu_last), 0.0)
            self.du_power += w * (mu - self.mu_last) ** 2
        self.mu_last = np.where(active, mu, self.mu_last)
        self.first = False
        self.max_tde = np.where(active, np.maximum(self.max_tde, np.abs(friction_error)), self.max_tde)

    def finalize(self) -> dict:
        return {
            "iae": self.iae * RAD_TO_DEG, "ise": self.ise * RAD_TO_DEG**2, "itae": self.itae * RAD_TO_DEG,
            "overshoot_deg": np.maximum(self.peak, 0.0) * RAD_TO_DEG,
            "settling_time_s": np.minimum(np.where(self.outside_now, self.tf, self.last_outside), self.tf),
            "final_error_deg": self.final_sum / np.maximum(self.final_count, 1.0) * RAD_TO_DEG,
            "max_error_after_3s_deg": self.late * RAD_TO_DEG, "effort": self.effort, "max_abs_u": self.max_u,
            "tv_u": self.tv, "max_tde_error": self.max_tde, "chattering_power": self.du_power / np.maximum(self.time_active, np.finfo(float).tiny),
        }


def _status(alpha, rate, mu):
    finite = np.isfinite(alpha) & np.isfinite(rate) & np.isfinite(mu)
    code = np.where(np.abs(rate) > 1e4 * DEG, 1, 0)
    code = np.where((alpha <= 0.5 * DEG) | (alpha >= 180 * DEG), 2, code)
    return np.where(finite, code, 3)


def afsmc(amplitudes, period_s: float, n_steps: int, dtype=np.float64, a=5.0, b=2.0, c=2.0, gain_l=2.0,
          delta=0.1, target_deg=20.0, alpha0_deg=5.0):
    """The proposed controller on the step experiment, F_f = A sin t per member. Returns
    (metrics dict of arrays, status array)."""
    amp = np.asarray(amplitudes, dtype)
    n = amp.size
    T = dtype(period_s)
    alpha, rate = np.full(n, alpha0_deg * DEG, dtype), np.zeros(n, dtype)
    applied, mu_prev = np.zeros(n, dtype), np.zeros(n, dtype)
    theta = np.zeros((n, 5, 5), dtype)
    status = np.zeros(n, np.int64)
    target = dtype(target_deg * DEG)
    tf = dtype(n_steps * period_s)
    acc = Metrics(n, dtype, tf, target, dtype(alpha0_deg * DEG))
    ca, cr = ALPHA_CENTRES.astype(dtype), RATE_CENTRES.astype(dtype)
    for k in range(n_steps):
        t = dtype(k) * T
        alive = status == 0
        force = amp * np.sin(t)
        accel = _accel(alpha, rate, applied, force)
        e, e_dot = target - alpha, -rate
        s = e_dot + c * e
        la = -0.5 * ((alpha[:, None] * RAD_TO_DEG - ca) / 1.39) ** 2
        lr = -0.5 * ((rate[:, None] * RAD_TO_DEG - cr) / 0.93) ** 2
        ea = np.exp(la - la.max(axis=1, keepdims=True))
        er = np.exp(lr - lr.max(axis=1, keepdims=True))
        pa, pr = ea / ea.sum(axis=1, keepdims=True), er / er.sum(axis=1, keepdims=True)
        fuzzy = np.einsum("bi,bij,bj->b", pa, theta, pr)
        inverse_dynamics = Plant.ml2 / (3 * alpha**2) * (accel - rate**2 / alpha) + Plant.k_g * alpha
        f_hat = mu_prev - inverse_dynamics
        mu = fuzzy + f_hat + a * s + b * np.clip(s / delta, -1.0, 1.0)
        new_theta = theta + (T * gain_l * s)[:, None, None] * (pa[:, :, None] * pr[:, None, :])
        acc.update(alive & (t < tf), t, T, e, alpha, mu, force - f_hat)
        new_rate = rate + T * _accel(alpha, rate, mu, force)
        new_alpha = alpha + T * new_rate
        new_status = _status(new_alpha, new_rate, mu)
        keep = alive & (new_status == 0)
        alpha, rate = np.where(keep, new_alpha, alpha), np.where(keep, new_rate, rate)
        theta = np.where(alive[:, None, None], new_theta, theta)
        mu_prev = np.where(alive, mu, mu_prev)
        applied = np.where(keep, mu, applied)
        status = np.where(alive, new_status, status)
    return acc.finalize(), status


LINEAR_LAWS = {
    # mu = ke e + kv e_dot + kz z;  z_dot = ae e + av e_dot
    "pid": dict(ke=1000.0, kv=200.0, kz=3000.0, ae=1.0, av=0.0),
    "smpi": dict(ke=3.0 * 1.5, kv=3.0, kz=3000.0, ae=1.5, av=1.0),
}


def lqr_law(angle_deg=20.0, q_e=1.0, q_e_dot=20.0, r=0.01):
    """The LQR gains from the closed-form Riccati solution (see tabjax/model/controllers/lqr.py)."""
    m_star = Plant.ml2 / (3 * math.radians(angle_deg) ** 2)
    a0, b0 = -Plant.k_g / m_star, -1.0 / m_star
    beta = b0**2 / r
    p2 = (a0 + math.sqrt(a0**2 + beta * q_e)) / beta
    p3 = math.sqrt((2 * p2 + q_e_dot) / beta)
    return dict(ke=-(b0 / r) * p2, kv=-(b0 / r) * p3, kz=0.0, ae=0.0, av=0.0)


def _sample_time(k, K, growth, T):
    if K == 0:
        return k * T, T
    m = max(1, round((1 - growth ** (-K)) / (growth - 1)))
    scale = m * (growth - 1) / (1 - growth ** (-K))
    if k < K:
        return scale * T * growth ** (-K) * (growth**k - 1) / (growth - 1), scale * T * growth ** (k - K)
    return (k - K + m) * T, T


def continuous(controller: str, amplitudes, period_s: float, n_steps: int, startup_steps: int = 72,
               startup_growth: float = 1.1, dtype=np.float64, target_deg=20.0, alpha0_deg=5.0):
    """A comparator as a continuous-time law, integrated with the plant by ROS2 (the analytic
    Jacobian of y = (alpha, alpha_dot, z)). Returns (metrics, status)."""
    law = lqr_law() if controller == "lqr" else LINEAR_LAWS[controller]
    ke, kv, kz, ae, av = (dtype(law[k]) for k in ("ke", "kv", "kz", "ae", "av"))
    amp = np.asarray(amplitudes, dtype)
    n = amp.size
    target = dtype(target_deg * DEG)
    y = np.zeros((n, 3), dtype)
    y[:, 0] = alpha0_deg * DEG
    status = np.zeros(n, np.int64)
    m = max(1, round((1 - startup_growth ** (-startup_steps)) / (startup_growth - 1))) if startup_steps else 0
    tf = dtype((n_steps - startup_steps + m) * period_s) if startup_steps else dtype(n_steps * period_s)
    acc = Metrics(n, dtype, tf, target, dtype(alpha0_deg * DEG))
    eye = np.eye(3, dtype=dtype)

    def rhs(t, y):
        alpha, rate, z = y[:, 0], y[:, 1], y[:, 2]
        e, e_dot = target - alpha, -rate
        mu = ke * e + kv * e_dot + kz * z
        return np.stack([rate, _accel(alpha, rate, mu, amp * np.sin(t)), ae * e + av * e_dot], axis=1), mu

    def jacobian(t, y):
        alpha, rate, z = y[:, 0], y[:, 1], y[:, 2]
        e, e_dot = target - alpha, -rate
        mu = ke * e + kv * e_dot + kz * z
        q = mu - amp * np.sin(t) - Plant.k_g * alpha
        j = np.zeros((n, 3, 3), dtype)
        j[:, 0, 1] = 1.0
        j[:, 1, 0] = 6 * alpha * q / Plant.ml2 + 3 * alpha**2 * (-ke - Plant.k_g) / Plant.ml2 - rate**2 / alpha**2
        j[:, 1, 1] = 3 * alpha**2 * (-kv) / Plant.ml2 + 2 * rate / alpha
        j[:, 1, 2] = 3 * alpha**2 * kz / Plant.ml2
        j[:, 2, 0], j[:, 2, 1] = -ae, -av
        ft = np.zeros((n, 3), dtype)
        ft[:, 1] = 3 * alpha**2 * (-amp * np.cos(t)) / Plant.ml2
        return j, ft

    for k in range(n_steps):
        t, h = _sample_time(k, startup_steps, startup_growth, period_s)
        t, h = dtype(t), dtype(h)
        alive = status == 0
        fy, mu = rhs(t, y)
        acc.update(alive & (t < tf), t, h, target - y[:, 0], y[:, 0], mu, np.zeros(n, dtype))
        jac, ft = jacobian(t, y)
        w = eye - GAMMA * h * jac
        k1 = np.linalg.solve(w, (fy + GAMMA * h * ft)[..., None])[..., 0]
        f2, _ = rhs(t + h, y + h * k1)
        k2 = np.linalg.solve(w, (f2 - 2 * k1 - GAMMA * h * ft)[..., None])[..., 0]
        new = y + 1.5 * h * k1 + 0.5 * h * k2
        new_status = _status(new[:, 0], new[:, 1], mu)
        keep = alive & (new_status == 0)
        y = np.where(keep[:, None], new, y)
        status = np.where(alive, new_status, status)
    out = acc.finalize()
    del out["max_tde_error"]
    return out, status
