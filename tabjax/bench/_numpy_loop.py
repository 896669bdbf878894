"""The closed loop written in plain NumPy, vectorised over the batch: what a user would write
instead of tabjax, and the baseline of ``python -m tabjax.bench``.

It implements the same algorithms as the JAX engine on the step experiment with sinusoidal
friction (one amplitude per batch member): the proposed controller sampled at T with zero-order
hold and a semi-implicit Euler plant, and the comparators as continuous-time laws integrated
with the plant by ROS2 (analytic Jacobian) after the same graded start; the same status rules
and the same online metrics. It imports no JAX.

Written as a careful NumPy user would, so that the bench's ratio is to a good loop, not a slow
one: every array is laid out batch-last, so the fuzzy basis's reductions over its 5 sets and the
25 weights' update are elementwise passes over contiguous rows of the batch (not reductions over
a short trailing axis); the weights are updated in place; the ROS2 state is three contiguous
arrays, and its 3 x 3 linear systems are solved by eliminating the two rows of the matrix
I - gamma h J that are known in closed form (their diagonal is 1), once per step for both stages,
elementwise over the batch, instead of one LAPACK call per member and stage
(``np.linalg.solve`` on (batch, 3, 3)); no float64 temporaries in the float32 path.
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
    """The online metrics of tabjax.sim._metrics, vectorised over the batch."""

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

    def update(self, active, t, dt, e, alpha, mu, friction_error=None):
        """Add the sample at time t [s] with weight dt [s] where ``active``; e, alpha [rad],
        mu [N], friction_error [N] (None: not tracked, the comparators')."""
        w = np.where(active, dt, 0.0)
        ae = np.abs(e)
        w_ae = w * ae
        self.iae += w_ae
        self.ise += w_ae * ae  # = w e e exactly: rounding is symmetric in the sign
        self.itae += w * t * ae
        np.maximum(self.peak, np.where(active, (alpha - self.target) * self.sign, -np.inf), out=self.peak)
        outside = ae > 0.3 * DEG
        self.last_outside[active & outside] = t + dt
        np.copyto(self.outside_now, outside, where=active)
        if t >= self.tf - 2.0:  # t is one sample time for the whole batch
            self.final_sum += np.where(active, ae, 0.0)
            self.final_count += active  # a bool adds 0 or 1 in the metrics' dtype
        if t >= 3.0:
            np.maximum(self.late, np.where(active, ae, 0.0), out=self.late)
        w_mu = w * mu
        self.effort += w_mu * mu
        self.time_active += w
        np.maximum(self.max_u, np.where(active, np.abs(mu), 0.0), out=self.max_u)
        if not self.first:
            du = mu - self.mu_last
            self.tv += np.where(active, np.abs(du), 0.0)
            self.du_power += w * du**2
        np.copyto(self.mu_last, mu, where=active)
        self.first = False
        if friction_error is not None:
            np.maximum(self.max_tde, np.where(active, np.abs(friction_error), 0.0), out=self.max_tde)

    def finalize(self) -> dict:
        return {
            "iae": self.iae * RAD_TO_DEG, "ise": self.ise * RAD_TO_DEG**2, "itae": self.itae * RAD_TO_DEG,
            "overshoot_deg": np.maximum(self.peak, 0.0) * RAD_TO_DEG,
            "settling_time_s": np.minimum(np.where(self.outside_now, self.tf, self.last_outside), self.tf),
            "final_error_deg": self.final_sum / np.maximum(self.final_count, 1.0) * RAD_TO_DEG,
            "max_error_after_3s_deg": self.late * RAD_TO_DEG, "effort": self.effort, "max_abs_u": self.max_u,
            "tv_u": self.tv, "max_tde_error": self.max_tde,
            "chattering_power": self.du_power / np.maximum(self.time_active, np.finfo(self.time_active.dtype).tiny),
        }


def _status(alpha, rate, mu):
    finite = np.isfinite(alpha) & np.isfinite(rate) & np.isfinite(mu)
    code = np.where(np.abs(rate) > 1e4 * DEG, 1, 0)
    code[(alpha <= 0.5 * DEG) | (alpha >= 180 * DEG)] = 2
    code[~finite] = 3
    return code


def _softmax_over_sets(logits):
    """softmax over axis 0 (the sets) of a (sets, batch) array, the largest logit subtracted first."""
    e = np.exp(logits - logits.max(axis=0))
    e /= e.sum(axis=0)
    return e


def afsmc(amplitudes, period_s: float, n_steps: int, dtype=np.float64, a=5.0, b=2.0, c=2.0, gain_l=2.0,
          delta=0.1, target_deg=20.0, alpha0_deg=5.0):
    """The proposed controller on the step experiment, F_f = A sin t per member. Returns
    (metrics dict of arrays, status array)."""
    amp = np.asarray(amplitudes, dtype)
    n = amp.size
    T = dtype(period_s)
    alpha, rate = np.full(n, alpha0_deg * DEG, dtype), np.zeros(n, dtype)
    applied, mu_prev = np.zeros(n, dtype), np.zeros(n, dtype)
    theta = np.zeros((5, 5, n), dtype)  # theta[i, j]: alpha set i, rate set j, batch last
    rule, weighted = np.empty_like(theta), np.empty_like(theta)  # per-step scratch, reused
    status = np.zeros(n, np.int64)
    target = dtype(target_deg * DEG)
    tf = dtype(n_steps * period_s)
    acc = Metrics(n, dtype, tf, target, dtype(alpha0_deg * DEG))
    ca, cr = ALPHA_CENTRES.astype(dtype)[:, None], RATE_CENTRES.astype(dtype)[:, None]
    for k in range(n_steps):
        t = dtype(k) * T
        alive = status == 0
        force = amp * np.sin(t)
        accel = _accel(alpha, rate, applied, force)
        e, e_dot = target - alpha, -rate
        s = e_dot + c * e
        pa = _softmax_over_sets(-0.5 * ((alpha * RAD_TO_DEG - ca) / 1.39) ** 2)  # (5, batch)
        pr = _softmax_over_sets(-0.5 * ((rate * RAD_TO_DEG - cr) / 0.93) ** 2)
        np.multiply(theta, pr, out=weighted)
        fuzzy = (pa * weighted.sum(axis=1)).sum(axis=0)  # sum_i pa_i sum_j theta_ij pr_j
        inverse_dynamics = Plant.ml2 / (3 * alpha**2) * (accel - rate**2 / alpha) + Plant.k_g * alpha
        f_hat = mu_prev - inverse_dynamics
        mu = fuzzy + f_hat + a * s + b * np.clip(s / delta, -1.0, 1.0)
        acc.update(alive & (t < tf), t, T, e, alpha, mu, force - f_hat)
        # theta += T L s phi for the members alive before the step (a failed one's is frozen)
        np.multiply(pa[:, None, :], pr[None, :, :], out=rule)
        rule *= T * gain_l * s * alive
        theta += rule
        new_rate = rate + T * _accel(alpha, rate, mu, force)
        new_alpha = alpha + T * new_rate
        new_status = _status(new_alpha, new_rate, mu)
        keep = alive & (new_status == 0)
        np.copyto(alpha, new_alpha, where=keep)
        np.copyto(rate, new_rate, where=keep)
        np.copyto(applied, mu, where=keep)
        np.copyto(mu_prev, mu, where=alive)
        np.copyto(status, new_status, where=alive)
    return _unreached(acc.finalize(), status), status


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


def _ros2_factors(gh, j10, j11, j12, ae, av):
    """What solving W k = r takes, W = I - gh J with J's rows (0, 1, 0), (j10, j11, j12) and
    (-ae, -av, 0): the middle row (w10, w12) after eliminating k_alpha and k_z, and its pivot."""
    w10, w11, w12 = -gh * j10, 1.0 - gh * j11, -gh * j12
    c0 = w10 - w12 * (gh * ae)
    return gh, gh * ae, gh * av, c0, w12, w11 + gh * (c0 - w12 * av)


def _ros2_solve(factors, r0, r1, r2):
    """k with W k = r: k_rate from the middle row, then k_alpha = r0 + gh k_rate and k_z from
    the last row."""
    gh, gh_ae, gh_av, c0, w12, pivot = factors
    k1 = (r1 - c0 * r0 - w12 * r2) / pivot
    k0 = r0 + gh * k1
    return k0, k1, r2 - gh_ae * k0 - gh_av * k1


def continuous(controller: str, amplitudes, period_s: float, n_steps: int, startup_steps: int = 72,
               startup_growth: float = 1.1, dtype=np.float64, target_deg=20.0, alpha0_deg=5.0):
    """A comparator as a continuous-time law, integrated with the plant by ROS2 (the analytic
    Jacobian of y = (alpha, alpha_dot, z)). Returns (metrics, status).

    The matrix of both stages, W = I - gamma h J, has the rows (1, -gamma h, 0) (alpha' =
    alpha_dot) and (gamma h ae, gamma h av, 1) (z' = ae e + av e_dot): W k = r is solved by
    eliminating k_alpha and k_z with them, then k_rate from the middle row's Schur complement
    (a positive pivot for these laws: no pivoting needed)."""
    law = lqr_law() if controller == "lqr" else LINEAR_LAWS[controller]
    ke, kv, kz, ae, av = (dtype(law[k]) for k in ("ke", "kv", "kz", "ae", "av"))
    amp = np.asarray(amplitudes, dtype)
    n = amp.size
    target = dtype(target_deg * DEG)
    alpha, rate, z = np.full(n, alpha0_deg * DEG, dtype), np.zeros(n, dtype), np.zeros(n, dtype)
    status = np.zeros(n, np.int64)
    m = max(1, round((1 - startup_growth ** (-startup_steps)) / (startup_growth - 1))) if startup_steps else 0
    tf = dtype((n_steps - startup_steps + m) * period_s) if startup_steps else dtype(n_steps * period_s)
    acc = Metrics(n, dtype, tf, target, dtype(alpha0_deg * DEG))

    def rhs(t, alpha, rate, z):
        """(alpha', alpha_dot', z', mu, the friction force) at (t, y)."""
        e, e_dot = target - alpha, -rate
        mu = ke * e + kv * e_dot + kz * z
        force = amp * np.sin(t)
        return rate, _accel(alpha, rate, mu, force), ae * e + av * e_dot, mu, force

    for k in range(n_steps):
        t, h = _sample_time(k, startup_steps, startup_growth, period_s)
        t, h = dtype(t), dtype(h)
        alive = status == 0
        f0, f1, f2, mu, force = rhs(t, alpha, rate, z)
        acc.update(alive & (t < tf), t, h, target - alpha, alpha, mu)
        # the middle row of J = d(alpha', alpha_dot', z') / d(alpha, alpha_dot, z), and df/dt
        q = mu - force - Plant.k_g * alpha
        j10 = 6 * alpha * q / Plant.ml2 + 3 * alpha**2 * (-ke - Plant.k_g) / Plant.ml2 - rate**2 / alpha**2
        j11 = 3 * alpha**2 * (-kv) / Plant.ml2 + 2 * rate / alpha
        j12 = 3 * alpha**2 * kz / Plant.ml2
        ft1 = 3 * alpha**2 * (-amp * np.cos(t)) / Plant.ml2
        gh = GAMMA * h
        factors = _ros2_factors(gh, j10, j11, j12, ae, av)
        ft_h = gh * ft1
        a1, b1, c1 = _ros2_solve(factors, f0, f1 + ft_h, f2)
        g0, g1, g2, _, _ = rhs(t + h, alpha + h * a1, rate + h * b1, z + h * c1)
        a2, b2, c2 = _ros2_solve(factors, g0 - 2 * a1, g1 - 2 * b1 - ft_h, g2 - 2 * c1)
        new_alpha = alpha + 1.5 * h * a1 + 0.5 * h * a2
        new_rate = rate + 1.5 * h * b1 + 0.5 * h * b2
        new_z = z + 1.5 * h * c1 + 0.5 * h * c2
        new_status = _status(new_alpha, new_rate, mu)
        keep = alive & (new_status == 0)
        np.copyto(alpha, new_alpha, where=keep)
        np.copyto(rate, new_rate, where=keep)
        np.copyto(z, new_z, where=keep)
        np.copyto(status, new_status, where=alive)
    out = _unreached(acc.finalize(), status)
    del out["max_tde_error"]
    return out, status


# what a failed rollout never reached (the engine's tabjax.sim._metrics.UNREACHED, written out here)
UNREACHED = ("overshoot_deg", "settling_time_s", "final_error_deg", "max_error_after_3s_deg",
             "disturbance_peak_deg", "disturbance_recovery_s")


def _unreached(out: dict, status) -> dict:
    """NaN for the metrics a failed rollout never reached, as the engine reports them."""
    return {k: np.where(status == 0, v, np.nan).astype(v.dtype) if k in UNREACHED else v for k, v in out.items()}
