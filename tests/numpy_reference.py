"""An independent float64 reference of the closed loop in plain NumPy/SciPy.

Written from the paper and the documented conventions (docs/model.md) alone: it imports nothing of tabjax. The proposed controller is
the same sampled-data algorithm (zero-order hold, semi-implicit Euler plant with ``substeps``
steps per held input, ideal or backward-difference acceleration measurement, quantised sensors,
an actuator that applies gain x the command of ``delay_steps`` samples ago and 0 before the
first); the comparators are the continuous-time laws integrated with SciPy's Radau solver:

    PID  (eq. 30): mu = Kp e + Ki int e dt + Kd e_dot               (Kp = 1000, Ki = 3000, Kd = 200)
    SMPI (eq. 31): s = e_dot + c e,  mu = Ksp s + Ksi int s dt       (c = 1.5, Ksp = 3, Ksi = 3000)
    LQR  (eq. 32): mu = K [e, e_dot],  K = -R^-1 B^T P, P from SciPy's CARE solver with
                   Q = diag(1, 20), R = 0.01 on the plant linearised at rest about the target:
                   A = [[0, 1], [-k_G / M*, 0]], B = [0, -1 / M*]^T, M* = M(alpha*).

``metrics_from_samples`` recomputes the rollout metrics from sampled signals, from their
definitions in docs/model.md (left rectangle rule at the sample times, degrees).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp
from scipy.linalg import solve_continuous_are

DEG = math.pi / 180.0
M_KG, E_PA, D_M, L_M = 0.01, 500.0, 0.003, 0.15
K_G = 5 * math.pi * E_PA * D_M**4 / (64 * L_M)


def inertia(alpha, m=M_KG):
    return m * L_M**2 / (3 * alpha**2)


def coriolis(alpha, rate, m=M_KG):
    return -m * L_M**2 * rate / (3 * alpha**3)


def accel(alpha, rate, mu, friction, m=M_KG):
    """The plant's acceleration (eq. 1-2) with tip mass ``m`` [kg] (the nominal model's by default)."""
    return (mu - friction - coriolis(alpha, rate, m) * rate - K_G * alpha) / inertia(alpha, m)


ALPHA_CENTRES = np.array([5 * (9 - math.pi) / 2, 5 * (18 - math.pi) / 4, 22.5, 5 * (18 + math.pi) / 4, 5 * (9 + math.pi) / 2])
RATE_CENTRES = np.array([5 * math.pi / 3, 5 * math.pi / 6, 0.0, -5 * math.pi / 6, -5 * math.pi / 3])


def fuzzy_basis(alpha_deg, rate_deg_s, sigma1=1.39, sigma2=0.93):
    """25 normalised rule strengths, shape (5, 5), by explicit log-sum-exp over all 25 products."""
    log_products = (-(alpha_deg - ALPHA_CENTRES)[:, None] ** 2 / (2 * sigma1**2)
                    - (rate_deg_s - RATE_CENTRES)[None, :] ** 2 / (2 * sigma2**2))
    top = log_products.max()
    w = np.exp(log_products - top)
    return w / w.sum()


def quantize(x, step):
    """x rounded to the nearest multiple of step (half to even); x itself where step <= 0."""
    return float(np.round(x / step) * step) if step > 0 else x


def afsmc_law(theta, mu_prev, alpha_m, rate_m, acc_meas, target, period, a, b, c, gain_l, delta):
    """One sample of the proposed controller on a step (eq. 6-20): (mu, f_hat, theta after eq. 20)."""
    e, e_dot = target - alpha_m, -rate_m
    s = e_dot + c * e
    phi = fuzzy_basis(alpha_m / DEG, rate_m / DEG)
    f_hat = mu_prev - inertia(alpha_m) * acc_meas - coriolis(alpha_m, rate_m) * rate_m - K_G * alpha_m
    mu = float(np.sum(theta * phi)) + f_hat + a * s + b * min(1.0, max(-1.0, s / delta))
    return mu, f_hat, theta + period * gain_l * s * phi


def afsmc_rollout(tf=0.05, period=1e-5, substeps=1, delay_steps=0, actuator_gain=1.0, accel_measurement="ideal",
                  alpha_quantum_rad=0.0, rate_quantum_rad_s=0.0, target_deg=20.0, alpha0_deg=5.0, a=5.0, b=2.0,
                  c=2.0, gain_l=2.0, delta=0.1, plant_m_kg=M_KG, friction_of_t=math.sin):
    """Rollout of the proposed controller on the step experiment with F_f = sin t (or
    ``friction_of_t(t)``), every sample; the plant's tip mass ``plant_m_kg`` (the controller's
    nominal model keeps M_KG).

    The controller sees alpha and alpha_dot quantised to their steps; its acceleration is the
    plant's at the sample under the input applied over the last period (``ideal``) or the
    backward difference of the measured rate, 0 at the first sample (``backward_difference``).
    The plant receives actuator_gain x the command of delay_steps samples ago (0 before the
    first), held over the period and integrated by ``substeps`` semi-implicit Euler steps of
    period / substeps, friction evaluated at each step's start time. Returns a dict of arrays:
    t [s], alpha [rad], rate [rad/s], mu (the command) [N], applied (what the plant received) [N],
    friction, f_hat [N]."""
    n = int(round(tf / period))
    h = period / substeps
    alpha, rate = alpha0_deg * DEG, 0.0
    mu_prev, applied_prev, rate_m_prev = 0.0, 0.0, 0.0
    target = target_deg * DEG
    theta = np.zeros((5, 5))
    commands = []
    out = {k: [] for k in ("t", "alpha", "rate", "mu", "applied", "friction", "f_hat")}
    for k in range(n):
        t = k * period
        friction = friction_of_t(t)
        alpha_m, rate_m = quantize(alpha, alpha_quantum_rad), quantize(rate, rate_quantum_rad_s)
        if accel_measurement == "ideal":  # the plant's acceleration under the input held over the last period
            acc_meas = accel(alpha, rate, applied_prev, friction, plant_m_kg)
        else:
            acc_meas = (rate_m - rate_m_prev) / period if k > 0 else 0.0
        mu, f_hat, theta = afsmc_law(theta, mu_prev, alpha_m, rate_m, acc_meas, target, period, a, b, c, gain_l, delta)
        commands.append(mu)
        applied = actuator_gain * commands[k - delay_steps] if k >= delay_steps else 0.0
        for key, v in zip(out, (t, alpha, rate, mu, applied, friction, f_hat)):
            out[key].append(v)
        for i in range(substeps):  # semi-implicit Euler with the input held over the period
            rate = rate + h * accel(alpha, rate, applied, friction_of_t(t + i * h), plant_m_kg)
            alpha = alpha + h * rate
        mu_prev, applied_prev, rate_m_prev = mu, applied, rate_m
    return {k: np.array(v) for k, v in out.items()}


def afsmc_step_response(tf=2.0, period=1e-5, target_deg=20.0, alpha0_deg=5.0, a=5.0, b=2.0, c=2.0, gain_l=2.0,
                        delta=0.1, record_every=100):
    """Rollout of the proposed controller on the step experiment with F_f = sin t.
    Returns t, alpha [rad], mu [N] at every record_every-th sample."""
    r = afsmc_rollout(tf=tf, period=period, target_deg=target_deg, alpha0_deg=alpha0_deg, a=a, b=b, c=c,
                      gain_l=gain_l, delta=delta)
    return r["t"][::record_every], r["alpha"][::record_every], r["mu"][::record_every]


def semi_implicit_euler_replay(t, alpha0, rate0, applied, period, substeps, friction=math.sin):
    """alpha [rad] and alpha_dot [rad/s] at the sample times t of the open plant driven by the
    input sequence ``applied`` [N] (held over each period), ``substeps`` semi-implicit Euler steps
    of period / substeps per sample."""
    h = period / substeps
    alpha, rate = float(alpha0), float(rate0)
    out_alpha, out_rate = [], []
    for tk, u in zip(t, applied):
        out_alpha.append(alpha), out_rate.append(rate)
        for i in range(substeps):
            rate = rate + h * accel(alpha, rate, u, friction(tk + i * h))
            alpha = alpha + h * rate
    return np.array(out_alpha), np.array(out_rate)


def lqr_gain(linearization_deg=20.0, q_e=1.0, q_e_dot=20.0, r=0.01):
    """(k_e, k_e_dot) of eq. 32 from SciPy's CARE solver: mu = -R^-1 B^T P x, x = [e, e_dot]."""
    m_star = inertia(linearization_deg * DEG)
    a_mat = np.array([[0.0, 1.0], [-K_G / m_star, 0.0]])
    b_mat = np.array([[0.0], [-1.0 / m_star]])
    p = solve_continuous_are(a_mat, b_mat, np.diag([q_e, q_e_dot]), np.array([[r]]))
    k = -(b_mat.T @ p) / r
    return float(k[0, 0]), float(k[0, 1])


def _law(law, gains):
    """(mu(e, e_dot, integral), d integral / dt (e, e_dot) or None) of a comparator."""
    if law == "pid":
        g = {"kp": 1000.0, "ki": 3000.0, "kd": 200.0, **gains}
        return (lambda e, e_dot, i: g["kp"] * e + g["ki"] * i + g["kd"] * e_dot), (lambda e, e_dot: e)
    if law == "smpi":
        g = {"c": 1.5, "ksp": 3.0, "ksi": 3000.0, **gains}
        surface = lambda e, e_dot: e_dot + g["c"] * e
        return (lambda e, e_dot, i: g["ksp"] * surface(e, e_dot) + g["ksi"] * i), surface
    if law == "lqr":
        k_e, k_e_dot = lqr_gain(**gains)
        return (lambda e, e_dot, i: k_e * e + k_e_dot * e_dot), None
    raise ValueError(law)


def comparator_step_response(law, t_eval, target_deg=20.0, alpha0_deg=5.0, plant_m_kg=M_KG, friction_of_t=math.sin,
                             **gains):
    """Continuous-time comparator ``law`` (pid, smpi, lqr) on the step experiment with F_f = sin t
    (or ``friction_of_t(t)``) and the plant's tip mass ``plant_m_kg`` (Radau, rtol 1e-10).
    Returns alpha [rad] and mu [N] at t_eval."""
    target = target_deg * DEG
    if law == "lqr":
        gains.setdefault("linearization_deg", target_deg)
    mu_of, integrand = _law(law, gains)

    def control(y):
        alpha, rate = y[0], y[1]
        e, e_dot = target - alpha, -rate
        return mu_of(e, e_dot, y[2] if integrand else 0.0), e, e_dot

    def rhs(t, y):
        mu, e, e_dot = control(y)
        d = [y[1], accel(y[0], y[1], mu, friction_of_t(t), plant_m_kg)]
        return d + [integrand(e, e_dot)] if integrand else d

    def jac(t, y):
        eps = 1e-7
        base = np.array(rhs(t, y))
        cols = []
        for i in range(len(y)):
            yy = np.array(y, float)
            step = eps * max(1.0, abs(yy[i]))
            yy[i] += step
            cols.append((np.array(rhs(t, yy)) - base) / step)
        return np.stack(cols, axis=1)

    y0 = [alpha0_deg * DEG, 0.0] + ([0.0] if integrand else [])
    sol = solve_ivp(rhs, (0.0, float(t_eval[-1])), y0, method="Radau", jac=jac, t_eval=t_eval, rtol=1e-10, atol=1e-12)
    assert sol.success, sol.message
    mu = np.array([control(sol.y[:, j])[0] for j in range(sol.y.shape[1])])
    return sol.y[0], mu


def pid_step_response(t_eval, target_deg=20.0, alpha0_deg=5.0, kp=1000.0, ki=3000.0, kd=200.0):
    """Continuous-time PID on the step experiment with F_f = sin t (Radau, rtol 1e-10).
    Returns alpha [rad] at t_eval."""
    return comparator_step_response("pid", t_eval, target_deg, alpha0_deg, kp=kp, ki=ki, kd=kd)[0]


def metrics_from_samples(t, dt, tf, alpha, alpha_ref, mu, friction=None, friction_estimate=None, target=None,
                         alpha0=None, disturbance_start=None, band_deg=0.3, final_window_s=2.0, late_after_s=3.0,
                         disturbance_window_s=5.0, recovery_band_deg=0.1):
    """The rollout metrics (docs/model.md, "Metrics and status") from the samples k = 0..n-1 at
    times t [s] with weights dt [s] (the step after each sample): e = alpha_ref - alpha [rad]
    reported in degrees, sums by the left rectangle rule. Step references give ``target`` and
    ``alpha0`` [rad] (overshoot), disturbance experiments ``disturbance_start`` [s], friction
    estimating controllers ``friction`` and ``friction_estimate`` [N]."""
    t, dt = np.asarray(t, float), np.asarray(dt, float)
    e = np.asarray(alpha_ref, float) - np.asarray(alpha, float)
    abs_e = np.abs(e) / DEG
    mu = np.asarray(mu, float)
    out = {
        "iae": float(np.sum(dt * abs_e)),
        "ise": float(np.sum(dt * abs_e**2)),
        "itae": float(np.sum(dt * t * abs_e)),
        "effort": float(np.sum(dt * mu**2)),
        "max_abs_u": float(np.max(np.abs(mu))),
        "tv_u": float(np.sum(np.abs(np.diff(mu)))),
        "chattering_power": float(np.sum(dt[1:] * np.diff(mu) ** 2) / np.sum(dt)),
    }
    outside = abs_e > band_deg
    out["settling_time_s"] = (tf if outside[-1] else float(t[outside][-1] + dt[outside][-1])) if outside.any() else 0.0
    final = t >= tf - final_window_s
    out["final_error_deg"] = float(abs_e[final].mean())
    late = t >= late_after_s
    out["max_error_after_3s_deg"] = float(abs_e[late].max()) if late.any() else 0.0
    if target is not None:
        out["overshoot_deg"] = max(0.0, float(np.max((np.asarray(alpha) - target) * np.sign(target - alpha0)))) / DEG
    if disturbance_start is not None:
        window = (t >= disturbance_start) & (t <= disturbance_start + disturbance_window_s)
        out["disturbance_peak_deg"] = float(abs_e[window].max()) if window.any() else 0.0
        above = (abs_e >= recovery_band_deg) & (t >= disturbance_start)
        end = (tf if above[-1] else float(t[above][-1] + dt[above][-1])) if above.any() else 0.0
        out["disturbance_recovery_s"] = max(0.0, end - disturbance_start)
    if friction is not None:
        out["max_tde_error"] = float(np.max(np.abs(np.asarray(friction) - np.asarray(friction_estimate))))
    return out
