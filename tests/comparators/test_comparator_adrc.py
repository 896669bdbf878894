"""The linear ADRC comparator (tabjax/comparators/adrc.py, docs/comparators_part_b.md).

On a double integrator y_ddot = b0 u + f with u held over each period and f(t) = f0 + f1 t (a
plant whose samples are known exactly: a cubic in time over each period), against references in
plain float64 NumPy (nothing of tabjax):

- the observer's error eps = x - z, x = (y, y_dot, f), follows the discrete image of the designed
  characteristic polynomial (s + w_o)^3: every component satisfies the recursion of
  (lambda - exp(-w_o T))^3 to rounding, and it follows the continuous error dynamics
  eps(t) = exp(F t) (eps0 - eps_ss) + eps_ss (F = A - l e1^T, eps_ss = (1/w_o^3, 3/w_o^2, 3/w_o) f1,
  the steady lag on a ramp) to O(w_o T), shrinking linearly with T;
- in closed loop with the PD law, once the observer has converged, e_ddot + k_d e_dot + k_p e
  equals the observer's lag -(k_p eps1 + k_d eps2 + eps3) (-> -f1 (k_p/w_o^3 + 3 k_d/w_o^2 + 3/w_o))
  and e(t) follows the solution of e_ddot + k_d e_dot + k_p e = that constant, to O(T);
- and the law runs in tabjax's rollout with the metrics its bandwidths predict.

Tolerances are relative to each quantity's own scale; each states why it is what it is.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tabjax
from tabjax.comparators import adrc

GAINS = adrc.ADRCGains()
W_O, W_C = GAINS.observer_bandwidth, GAINS.controller_bandwidth
KP, KD = W_C**2, 2.0 * W_C
NOMINAL = tabjax.PlantParams()
M_L2_OVER_3 = 0.01 * 0.15**2 / 3.0          # m L^2 / 3 of the nominal model (eq. 33) [kg m^2]


# ---------------------------------------------------------------------------------------------
# the exactly sampled double integrator and the continuous references (NumPy)


def _plant_step(y, v, w, t, period, f0, f1):
    """y_ddot = w + f0 + f1 t over [t, t + T) with w held: exact (a cubic in time)."""
    f = f0 + f1 * t
    return (y + v * period + (w + f) * period**2 / 2 + f1 * period**3 / 6,
            v + (w + f) * period + f1 * period**2 / 2)


def _np_error_matrix(w):
    """F = A - l e1^T of the continuous ESO with l = (3 w, 3 w^2, w^3)."""
    return np.array([[-3.0 * w, 1.0, 0.0], [-3.0 * w**2, 0.0, 1.0], [-(w**3), 0.0, 0.0]])


def _np_continuous_error(t, eps0, f1, w):
    """eps(t) of eps_dot = F eps + e3 f1: exp(F t) = exp(-w t) (I + N t + N^2 t^2 / 2),
    N = F + w I (nilpotent: (F + w I)^3 = 0 by Cayley-Hamilton); returns (eps (len(t), 3), eps_ss)."""
    F = _np_error_matrix(w)
    N = F + w * np.eye(3)
    assert np.abs(N @ N @ N).max() <= 1e-12 * w**5
    eps_ss = np.array([1.0 / w**3, 3.0 / w**2, 3.0 / w]) * f1
    np.testing.assert_allclose(F @ eps_ss + np.array([0.0, 0.0, f1]), 0.0, atol=1e-12 * abs(f1) + 1e-300)
    out = np.empty((len(t), 3))
    for i, tt in enumerate(t):
        out[i] = np.exp(-w * tt) * ((np.eye(3) + N * tt + N @ N * tt**2 / 2) @ (eps0 - eps_ss)) + eps_ss
    return out, eps_ss


def _observer_open_loop(period, n, y0=0.25, v0=0.5, f0=300.0, f1=2e3, amplitude=200.0, freq=2 * math.pi * 50):
    """The ESO (its correction and prediction, as the law runs them) fed the exact samples of
    y_ddot = w + f, w = amplitude sin(freq t_k) held; z^-(0) = (y0, 0, 0). Returns (t, eps) with
    eps = x - z at each sample after its correction."""

    def body(c, k):
        y, v, z1, z2, z3 = c
        t = k * period
        w = amplitude * jnp.sin(freq * t)
        c1, c2, c3 = adrc.observer_correct(W_O, period, z1, z2, z3, y)
        p1, p2, p3 = adrc.observer_predict(period, c1, c2, c3, w)
        y_new, v_new = _plant_step(y, v, w, t, period, f0, f1)
        return (y_new, v_new, p1, p2, p3), (t, jnp.stack([y - c1, v - c2, f0 + f1 * t - c3]))

    c0 = tuple(jnp.float64(x) for x in (y0, v0, y0, 0.0, 0.0))
    t, eps = jax.jit(lambda: jax.lax.scan(body, c0, jnp.arange(n, dtype=jnp.float64))[1])()
    return np.asarray(t), np.asarray(eps)


def test_observer_gains_place_the_discrete_poles_at_exp_minus_w_o_T():
    for w, period in ((1e4, 1e-5), (1e4, 1e-3), (1e2, 1e-5)):
        l1, l2, l3 = (float(x) for x in adrc.observer_gains(w, period))
        phi = np.array([[1.0, period, period**2 / 2], [0.0, 1.0, period], [0.0, 0.0, 1.0]])
        error_map = (np.eye(3) - np.outer([l1, l2, l3], [1.0, 0.0, 0.0])) @ phi
        beta = math.exp(-w * period)
        # characteristic polynomial coefficients (1, -3 beta, 3 beta^2, -beta^3): to rounding
        np.testing.assert_allclose(np.poly(error_map), np.poly([beta] * 3), rtol=0, atol=1e-12)
        # and the continuous gains as T -> 0: l / T -> (3 w, 3 w^2, w^3) to O(w T)
        if w * period <= 1e-3:
            np.testing.assert_allclose(np.array([l1, l2, l3]) / period, [3 * w, 3 * w**2, w**3], rtol=3 * w * period)


def test_observer_error_follows_the_designed_characteristic_polynomial():
    period = 1e-5
    # f constant: eps[k+1] = (I - l_c e1^T) Phi eps[k] exactly, so each component obeys
    # (q - beta)^3 eps = 0 (q the shift), beta = exp(-w_o T); to rounding of the states
    # (|z1| ~ 0.25 rad against max |eps1| ~ 3e-6 rad: ~1e-11 relative)
    _t, eps = _observer_open_loop(period, 300, f1=0.0)
    beta = math.exp(-W_O * period)
    for j in range(3):
        e = eps[:, j]
        residual = e[3:] - 3 * beta * e[2:-1] + 3 * beta**2 * e[1:-2] - beta**3 * e[:-3]
        assert np.abs(residual).max() <= 1e-9 * np.abs(e).max(), (j, np.abs(residual).max())
    # it has decayed by the designed rate: 30 time constants, exp(-30) 30^2 / 2 ~ 4e-11
    assert np.all(np.abs(eps[-1]) <= 1e-9 * np.abs(eps).max(axis=0))


def test_observer_error_approaches_the_continuous_error_dynamics_as_T_shrinks():
    """f = 300 + 2000 t rad/s^2, eps0 = (0, 0.5 rad/s, 300 rad/s^2), 3 ms (30 / w_o)."""
    f1 = 2e3
    diffs = {}
    for period in (1e-5, 5e-6, 2.5e-6):
        t, eps = _observer_open_loop(period, round(3e-3 / period), f1=f1)
        cont, eps_ss = _np_continuous_error(t, eps[0], f1, W_O)
        # the largest difference per component relative to that component's largest value
        diffs[period] = np.abs(eps - cont).max(axis=0) / np.abs(cont).max(axis=0)
        # the steady lag on the ramp: the continuous one to O(w_o T) (measured 14 %, 4.7 %, 1.6 %
        # for eps1..3 at w_o T = 0.1: the corrected estimate has already used y[k])
        np.testing.assert_allclose(eps[-1], eps_ss, rtol=1.5 * W_O * period)
    # measured at w_o T = 0.1: (0.14, 0.033, 0.049); first order in T: halves with T (1.8..2.2)
    assert np.all(diffs[1e-5] <= 1.5 * W_O * 1e-5), diffs[1e-5]
    for coarse, fine in ((1e-5, 5e-6), (5e-6, 2.5e-6)):
        ratio = diffs[coarse] / diffs[fine]
        assert np.all((ratio > 1.8) & (ratio < 2.2)), ratio


# ---------------------------------------------------------------------------------------------
# closed loop on the linear plant


def _closed_loop(period, n, y0=0.2, f0=300.0, f1=2e3, r0=0.25, ra=0.05, rw=2.0):
    """The law (CONTROLLER.step) on y_ddot = mu / M_bar(y_k) + f0 + f1 t, i.e. y_ddot = b0 u + f
    with the law's own b0 = 1 / M_bar at the sample, reference r0 + ra sin(rw t). Returns
    (t, e, e_dot, e_ddot) at each sample (e_ddot under the input held from that sample)."""
    ctrl = adrc.CONTROLLER

    def body(c, k):
        y, v, state = c
        t = k * period
        ref = tabjax.ReferenceSample(r0 + ra * jnp.sin(rw * t), ra * rw * jnp.cos(rw * t),
                                     -ra * rw**2 * jnp.sin(rw * t))
        state_new, mu, _ = ctrl.step(GAINS, NOMINAL, state, tabjax.Measurement(t, y, v, 0.0 * t), ref, period)
        w = mu * y**2 / M_L2_OVER_3                              # b0 u, b0 = 3 y^2 / (m L^2)
        y_new, v_new = _plant_step(y, v, w, t, period, f0, f1)
        return (y_new, v_new, state_new), (t, ref.alpha - y, ref.alpha_dot - v, ref.alpha_ddot - w - (f0 + f1 * t))

    c0 = (jnp.float64(y0), jnp.float64(0.0), ctrl.init(GAINS, NOMINAL))
    out = jax.jit(lambda: jax.lax.scan(body, c0, jnp.arange(n, dtype=jnp.float64))[1])()
    return [np.asarray(x) for x in out]


def test_tracking_error_approaches_the_designed_pd_dynamics():
    """0.3 s (12 / w_c) from e0 = 0.05 rad, f = 300 + 2000 t; observer converged after
    t0 = 20 / w_o = 2 ms."""
    f1 = 2e3
    lag = f1 * (KP / W_O**3 + 3 * KD / W_O**2 + 3 / W_O)        # k_p eps1 + k_d eps2 + eps3 at steady lag
    e_ss = -lag / KP
    worst = {}
    for period in (1e-5, 5e-6):
        t, e, e_dot, e_ddot = _closed_loop(period, round(0.3 / period))
        late = t >= 2e-3
        # the residual of the designed dynamics is the observer's lag: -0.605 rad/s^2 (against
        # k_p e0 = 80 rad/s^2), to O(w_o T) (measured 1.6 % at w_o T = 0.1), and constant
        rho = (e_ddot + KD * e_dot + KP * e)[late]
        np.testing.assert_allclose(rho, -lag, rtol=0.25 * W_O * period)
        # e(t) against e_ddot + k_d e_dot + k_p e = -lag from (e, e_dot) at t0:
        # e = e_ss + (a + b tau) exp(-w_c tau), a = e(t0) - e_ss, b = e_dot(t0) + w_c a
        i0 = int(np.argmax(late))
        a = e[i0] - e_ss
        b = e_dot[i0] + W_C * a
        tau = t[late] - t[i0]
        pd = e_ss + (a + b * tau) * np.exp(-W_C * tau)
        worst[period] = np.abs(e[late] - pd).max() / abs(e[0])
    # measured 6.9e-5 of e0 at T = 1e-5 (O(w_c T) from the held input and feed-forward); 3x
    assert worst[1e-5] <= 2e-4, worst
    assert 1.6 < worst[1e-5] / worst[5e-6] < 2.4, worst


# ---------------------------------------------------------------------------------------------
# in tabjax's rollout


def _predicted_residual_deg(alpha_rad):
    """The ESO's lag on F_f = sin t at the set-point: f = -F_f / M, |f_dot| <= 1 / M(alpha),
    tracking error (k_p/w_o^3 + 3 k_d/w_o^2 + 3/w_o) |f_dot| / k_p [deg]."""
    f_dot = alpha_rad**2 / M_L2_OVER_3
    return math.degrees(f_dot * (KP / W_O**3 + 3 * KD / W_O**2 + 3 / W_O) / KP)


@pytest.mark.parametrize("experiment", ["tracking_step", "tracking_sine"])
def test_runs_in_the_rollout(experiment):
    """4 s at the default settings (T = 1e-5 s): valid; settled within 0.2 s (the PD's double
    pole at -w_c takes the 15 deg step to the 0.3 deg band in 5.83 / w_c = 0.146 s); after 3 s
    the error is the observer's lag on the friction, as predicted (step: 0.017 deg at 20 deg)."""
    cfg, params = tabjax.build(experiment, "adrc", final_time_s=4.0)
    result = tabjax.simulate(cfg, params)
    m = {k: float(v) for k, v in result.metrics.items()}
    assert int(result.status) == 0
    assert m["settling_time_s"] < 0.2, m
    if experiment == "tracking_step":
        # max over [3, 4] s of |cos t| is 0.99: the prediction to 10 % (the linear analysis
        # ignores the Coriolis term's share of f, ~0 at rest)
        assert m["max_error_after_3s_deg"] == pytest.approx(0.99 * _predicted_residual_deg(math.radians(20.0)), rel=0.1), m
        assert m["overshoot_deg"] < 0.05, m
    else:
        # on the sine the set-point is 10..20 deg: below the prediction at 20 deg
        assert m["max_error_after_3s_deg"] < 1.1 * _predicted_residual_deg(math.radians(20.0)), m
    # the friction estimate (z3 mapped back) lags F_f by the observer: its peak error, in the
    # start-up transient, is below 0.1 N (measured 0.054 N step)
    assert m["max_tde_error"] < 0.1, m


@pytest.mark.slow
@pytest.mark.parametrize("experiment", ["tracking_step", "tracking_sine", "tracking_triangle",
                                        "varying_friction", "disturbance"])
def test_paper_experiments_converge_in_the_control_period(experiment):
    """The full 20 s at T = 1e-5 s and 5e-6 s (plant step = T): valid, and every metric but the
    friction estimate's peak error (a start-up transient that shrinks with T and the plant step)
    agrees to 1 % of its own value (or 1e-4 of its unit where it is ~0)."""
    results = []
    for period in (1e-5, 5e-6):
        cfg, params = tabjax.build(experiment, "adrc", tabjax.Settings(control_period_s=period, plant_step_s=period))
        result = tabjax.simulate(cfg, params)
        assert int(result.status) == 0
        results.append({k: float(v) for k, v in result.metrics.items()})
    for key, value in results[0].items():
        if key in ("max_tde_error", "chattering_power"):  # (the latter: the input's power at the sample rate)
            continue
        assert abs(value - results[1][key]) <= 0.01 * abs(value) + 1e-4, (key, value, results[1][key])
