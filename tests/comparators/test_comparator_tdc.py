"""Time-delay control (tabjax.comparators.tdc, docs/comparators_part_a.md) against independent
references: the proposed controller's own step (the algebraic identity between the two laws), a
plain-NumPy float64 closed loop written here from the equations (plant and helpers from
tests/numpy_reference.py, which imports nothing of tabjax), and the analytic solution of the
designed error dynamics.

Tolerances are relative to each quantity's own scale and each states why it is what it is.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tabjax as tj
from tabjax.comparators import tdc

import numpy_reference as nr

DEG = math.pi / 180.0
EPS = np.finfo(float).eps
# a stiff nominal (1e8 Pa) so that G_bar is not negligible in the identity (at 500 Pa it is ~1e-8 N)
NOMINAL = tj.PlantParams(E=1e8)


def _np_terms(alpha, rate, p=NOMINAL):
    """M_bar, C_bar and G_bar of eq. 2 in NumPy, for the PlantParams ``p``."""
    m_bar = p.m * p.L**2 / (3 * alpha**2)
    c_bar = -p.m * p.L**2 * rate / (3 * alpha**3)
    g_bar = 5 * math.pi * p.E * p.D**4 / (64 * p.L) * alpha
    return m_bar, c_bar, g_bar


def _random_samples(n, seed):
    rng = np.random.default_rng(seed)
    return dict(
        alpha=rng.uniform(5, 25, n) * DEG, rate=rng.uniform(-100, 100, n) * DEG, accel=rng.uniform(-50, 50, n),
        mu_prev=rng.uniform(-5, 5, n), alpha_d=rng.uniform(5, 25, n) * DEG, rate_d=rng.uniform(-50, 50, n) * DEG,
        accel_d=rng.uniform(-20, 20, n), a=rng.uniform(1, 10, n), c=rng.uniform(0.5, 5, n),
        kp=rng.uniform(10, 1e4, n), kd=rng.uniform(1, 200, n),
    )


def _both_laws(x, kp, kd):
    """(mu_TDC, F_hat_TDC, mu_AFSMC, F_hat_AFSMC) at one sample: the TDC at L = T with gains
    (kp, kd), the proposed controller with theta = 0 and b = 0 and gains (a, c)."""
    afsmc = tj.get_controller("afsmc")
    meas = tj.Measurement(0.0, x["alpha"], x["rate"], x["accel"])
    ref = tj.ReferenceSample(x["alpha_d"], x["rate_d"], x["accel_d"])
    gains_t = tdc.TDCGains(kp=kp, kd=kd, lag_samples=1.0)
    state_t = tdc.init(gains_t, NOMINAL)._replace(mu_prev=x["mu_prev"])
    _, mu_t, f_t = tdc.step(gains_t, NOMINAL, state_t, meas, ref, 1e-5)
    gains_a = afsmc.gains_type()._replace(a=x["a"], b=0.0, c=x["c"])
    state_a = afsmc.init(gains_a, NOMINAL)._replace(mu_prev=x["mu_prev"])  # theta = 0
    _, mu_a, f_a = afsmc.step(gains_a, NOMINAL, state_a, meas, ref, 1e-5)
    return mu_t, f_t, mu_a, f_a


def _scale(x, m_bar, c_bar, g_bar, kp, kd):
    """The size of the terms that are summed: the tolerance's unit [N]."""
    e, e_dot = x["alpha_d"] - x["alpha"], x["rate_d"] - x["rate"]
    return (np.abs(x["mu_prev"]) + np.abs(m_bar * x["accel"]) + np.abs(c_bar * x["rate"]) + np.abs(g_bar)
            + np.abs(m_bar * (x["accel_d"] + kd * e_dot + kp * e)) + x["a"] * (np.abs(e_dot) + x["c"] * np.abs(e)))


def test_tdc_differs_from_the_proposed_law_by_feedforward_and_gains():
    # mu_TDC - mu_AFSMC(theta = 0, b = 0) = M_bar a_d + C_bar rate + G_bar + (M_bar K_D - a) e_dot
    # + (M_bar K_P - a c) e, for any gains; F_hat is eq. 16 in both. Both sides are sums of the
    # same O(scale) terms in another order: a few ulps of their total size (8 eps; measured 1.2
    # eps for mu and 0.8 eps for F_hat over 400 random samples).
    x = _random_samples(400, seed=0)
    mu_t, f_t, mu_a, f_a = jax.jit(jax.vmap(_both_laws))(x, x["kp"], x["kd"])
    m_bar, c_bar, g_bar = _np_terms(x["alpha"], x["rate"])
    e, e_dot = x["alpha_d"] - x["alpha"], x["rate_d"] - x["rate"]
    expected = (m_bar * x["accel_d"] + c_bar * x["rate"] + g_bar
                + (m_bar * x["kd"] - x["a"]) * e_dot + (m_bar * x["kp"] - x["a"] * x["c"]) * e)
    scale = _scale(x, m_bar, c_bar, g_bar, x["kp"], x["kd"])
    assert np.all(np.abs((np.asarray(mu_t) - np.asarray(mu_a)) - expected) <= 8 * EPS * scale)
    assert np.all(np.abs(np.asarray(f_t) - np.asarray(f_a)) <= 8 * EPS * scale)
    assert np.abs(g_bar).min() > 1e-3  # the elastic term takes part


def test_tdc_at_matched_gains_is_the_proposed_law_plus_feedforward():
    # K_D = a / M_bar(alpha), K_P = a c / M_bar(alpha): the difference is M_bar a_d + C_bar rate + G_bar alone
    x = _random_samples(400, seed=1)
    m_bar, c_bar, g_bar = _np_terms(x["alpha"], x["rate"])
    kd, kp = x["a"] / m_bar, x["a"] * x["c"] / m_bar
    mu_t, _, mu_a, _ = jax.jit(jax.vmap(_both_laws))(x, kp, kd)
    expected = m_bar * x["accel_d"] + c_bar * x["rate"] + g_bar
    scale = _scale(x, m_bar, c_bar, g_bar, kp, kd)
    assert np.all(np.abs((np.asarray(mu_t) - np.asarray(mu_a)) - expected) <= 8 * EPS * scale)


def test_lag_selects_the_estimate_measured_n_minus_1_samples_ago():
    # direct calls: h[j] = mu[j - 1] - M_bar(alpha_j) a_j; the law at lag n uses h[k - n + 1]
    # (0 before the first sample); mu - M_bar (a_d + K_D e_dot + K_P e) recovers it to round-off
    rng = np.random.default_rng(2)
    n_samples = 40
    alpha, rate, accel = rng.uniform(5, 25, n_samples) * DEG, rng.uniform(-50, 50, n_samples) * DEG, rng.uniform(-50, 50, n_samples)
    ref = tj.ReferenceSample(20 * DEG, 0.0, 0.0)
    for lag in (1, 2, 5, tdc.MAX_LAG_SAMPLES, 40):  # 40: clipped to MAX_LAG_SAMPLES
        gains = tdc.TDCGains(lag_samples=float(lag))
        state = tdc.init(gains, NOMINAL)
        step = jax.jit(tdc.step)
        mus, hs = [], []
        for k in range(n_samples):
            mu_prev = mus[-1] if mus else 0.0
            m_bar, c_bar, g_bar = _np_terms(alpha[k], rate[k])
            hs.append(mu_prev - m_bar * accel[k])
            state, mu, f_hat = step(gains, NOMINAL, state, tj.Measurement(0.0, alpha[k], rate[k], accel[k]), ref, 1e-5)
            mus.append(float(mu))
            n = min(lag, tdc.MAX_LAG_SAMPLES)
            h_expected = hs[k - n + 1] if k - n + 1 >= 0 else 0.0
            e, e_dot = ref.alpha - alpha[k], -rate[k]
            h_used = float(mu) - m_bar * (gains.kd * e_dot + gains.kp * e)
            tol = 64 * EPS * (abs(float(mu)) + abs(h_expected) + abs(m_bar * accel[k]) + 1.0)
            assert abs(h_used - h_expected) <= tol, (lag, k)
            assert abs(float(f_hat) - (h_expected - c_bar * rate[k] - g_bar)) <= tol, (lag, k)


# ---------------------------------------------------------------------------------------------
# the closed loop against a plain NumPy loop


def _np_tdc_rollout(tf, period, substeps, kp, kd, lag, accel_measurement="ideal", amplitude=5 * DEG, offset=15 * DEG):
    """TDC on the sine reference alpha_d = amplitude sin t + offset with F_f = sin t, float64:
    the law at every sample (h = mu[k-1] - M a_meas; H_hat = h[k - lag + 1], 0 before the first
    sample), mu held over the period, semi-implicit Euler with ``substeps`` steps per period
    (friction at each step's start time), the acceleration measurement ideal (the plant's at the
    sample under the held input) or the backward difference of the rate (0 at k = 0)."""
    n = int(round(tf / period))
    h = period / substeps
    alpha, rate = 5 * DEG, 0.0
    mu_prev, rate_prev = 0.0, 0.0
    estimates = []
    out = {key: [] for key in ("t", "alpha", "mu", "f_hat")}
    for k in range(n):
        t = k * period
        if accel_measurement == "ideal":
            a_meas = nr.accel(alpha, rate, mu_prev, math.sin(t))
        else:
            a_meas = (rate - rate_prev) / period if k > 0 else 0.0
        m_bar = nr.inertia(alpha)
        estimates.append(mu_prev - m_bar * a_meas)
        h_hat = estimates[k - lag + 1] if k - lag + 1 >= 0 else 0.0
        a_d, r_d, acc_d = amplitude * math.sin(t) + offset, amplitude * math.cos(t), -amplitude * math.sin(t)
        mu = m_bar * (acc_d + kd * (r_d - rate) + kp * (a_d - alpha)) + h_hat
        f_hat = h_hat - nr.coriolis(alpha, rate) * rate - nr.K_G * alpha
        for key, v in zip(out, (t, alpha, mu, f_hat)):
            out[key].append(v)
        rate_prev = rate
        for i in range(substeps):
            rate = rate + h * nr.accel(alpha, rate, mu, math.sin(t + i * h))
            alpha = alpha + h * rate
        mu_prev = mu
    return {key: np.array(v) for key, v in out.items()}


@pytest.mark.parametrize("lag, accel_measurement", [(1, "ideal"), (3, "ideal"), (3, "backward_difference")])
def test_tdc_closed_loop_matches_numpy_loop(lag, accel_measurement):
    # Same algorithm and discretisation in both, operations in another order: round-off only.
    # Over 2000 samples of a stable loop it stays below 1e-9 of each signal's scale (the angle's
    # range, the largest input). Measured: alpha identical, mu and F_hat within 5e-16 (ideal)
    # and 2.5e-13 (backward difference: the rate difference over T amplifies round-off by 1 / T).
    tf, period, substeps = 0.02, 1e-5, 2
    gains = tdc.TDCGains(lag_samples=float(lag))
    ref = _np_tdc_rollout(tf, period, substeps, gains.kp, gains.kd, lag, accel_measurement)
    settings = tj.Settings(period, period / substeps, accel_measurement=accel_measurement)
    cfg, p = tj.build("tracking_sine", "tdc", settings, gains=gains, final_time_s=tf, record_every=1)
    traj = tj.simulate(cfg, p).trajectory
    np.testing.assert_allclose(np.asarray(traj.t), ref["t"], rtol=0, atol=1e-15)
    alpha_scale = np.ptp(ref["alpha"])
    mu_scale = np.abs(ref["mu"]).max()
    assert np.abs(np.asarray(traj.alpha) - ref["alpha"]).max() <= 1e-9 * alpha_scale
    assert np.abs(np.asarray(traj.mu) - ref["mu"]).max() <= 1e-9 * mu_scale
    assert np.abs(np.asarray(traj.friction_estimate) - ref["f_hat"]).max() <= 1e-9 * mu_scale


# ---------------------------------------------------------------------------------------------
# the designed error dynamics


def _designed_error(t, e0, kp, kd):
    """e(t) of e_ddot + K_D e_dot + K_P e = 0 with e(0) = e0, e_dot(0) = 0 (any damping)."""
    disc = complex(kd * kd - 4 * kp) ** 0.5
    r1, r2 = (-kd + disc) / 2, (-kd - disc) / 2
    if abs(r1 - r2) < 1e-9 * abs(r1):  # critically damped
        return e0 * (1 - r1 * t) * np.exp(r1 * t)
    return np.real(e0 * (r2 * np.exp(r1 * t) - r1 * np.exp(r2 * t)) / (r2 - r1))


@pytest.mark.parametrize("kp, kd", [(400.0, 40.0), (400.0, 100.0)])  # the default (critical) and overdamped
def test_error_follows_the_designed_dynamics_to_first_order_in_T(kp, kd):
    # Nominal plant (nominal = true), no friction, ideal acceleration, the 15 deg step: the law
    # leaves e_ddot + K_D e_dot + K_P e = (H - H_hat) / M plus the zero-order hold's and the
    # integrator's error, all O(T). Measured: the largest deviation from the analytic e(t) over
    # 0.5 s is 5.1e-4 (critical) and 2.4e-4 (overdamped) of e(0) at T = 1e-4 s, plant step T / 4,
    # and halves with T (ratio 2.0000 to 4 digits, down to T = 2.5e-5 s); the bounds leave a
    # factor 2 on the size and accept ratios 1.8-2.2 (first order).
    e0 = 15 * DEG
    friction = tj.get_leaf(tj.build("tracking_step", "tdc")[1], "friction")._replace(amplitude=0.0)
    devs = []
    for period in (1e-4, 5e-5):
        cfg, p = tj.build("tracking_step", "tdc", tj.Settings(period, period / 4), gains=tdc.TDCGains(kp=kp, kd=kd),
                          friction_params=friction, final_time_s=0.5, record_every=1)
        traj = tj.simulate(cfg, p).trajectory
        t = np.asarray(traj.t)
        e = np.asarray(traj.alpha_ref) - np.asarray(traj.alpha)
        devs.append(np.abs(e - _designed_error(t, e0, kp, kd)).max() / e0)
    assert devs[0] < 1e-3, devs
    assert 1.8 < devs[0] / devs[1] < 2.2, devs


def test_default_gains_meet_the_paper_specification():
    # the paper's experiments at the TDC's own settings (T = 1e-5 s), 5 s: the specification of
    # sweeps/margins.toml holds with margin. The step's settling time is the designed dynamics'
    # (1 + omega t) e^(-omega t) = 0.3 / 15 at omega = 20 rad/s, 0.29170 s (measured 0.29172 s:
    # the sampled loop's O(T) lag, 2.4 samples; bound 10 samples); measured final errors 6e-12
    # deg (step) and 1e-6 deg (sine), peak |mu| 1.03 N
    gains = tdc.TDCGains()
    omega = math.sqrt(gains.kp)
    assert gains.kd == 2 * omega  # critically damped
    x = 5.0
    for _ in range(50):  # Newton on (1 + x) e^-x = 0.02
        x -= ((1 + x) * math.exp(-x) - 0.02) / (-x * math.exp(-x))
    for experiment in ("tracking_step", "tracking_sine"):
        cfg, p = tj.build(experiment, "tdc", final_time_s=5.0)
        r = tj.simulate(cfg, p)
        m = {k: float(v) for k, v in r.metrics.items()}
        assert int(r.status) == 0
        assert m["settling_time_s"] <= 0.5 and m["final_error_deg"] <= 1e-3, m
        if experiment == "tracking_step":
            assert m["overshoot_deg"] <= 1e-6, m
            assert abs(m["settling_time_s"] - x / omega) <= 10 * p.timing.control_period_s, (m, x / omega)
