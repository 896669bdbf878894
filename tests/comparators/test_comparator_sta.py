"""The TDE + super-twisting comparator (tabjax/comparators/tde_sta.py, docs/comparators_part_b.md).

On the nominal plant (true plant = the controller's nominal model, friction F_f = sin t, the ideal
acceleration measurement) the one-sample time-delay estimate is exact at every sample, so the
sliding variable s = e_dot + c e obeys the unperturbed super-twisting algorithm (STA)

    s_dot = -k1 |s|^(1/2) sign s - v,   v_dot = k2 sign s,

up to the zero-order hold. The tests check, against references written here in plain float64
NumPy (nothing of tabjax): the Moreno-Osorio convergence-time bound and the Lyapunov decrease it
rests on; that s reaches a band |s| <= 2 k2 T^2 before the bound and stays in it (Levant's
sampled accuracy, O(T^2)); that s(t), v(t) follow the STA's ODE integrated by RK4, to O(T); that
the friction estimate is exact; and that the law runs in tabjax's rollout with sensible metrics.

Tolerances are relative to each quantity's own scale (s0, the reaching time, max |v|, the
friction's amplitude); each states why it is what it is.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tabjax
from tabjax.comparators import tde_sta

DEG = math.pi / 180.0
GAINS = tde_sta.TDESTAGains()
NOMINAL = tabjax.PlantParams()
ALPHA0, TARGET = 5.0 * DEG, 20.0 * DEG
S0 = GAINS.c * (TARGET - ALPHA0)            # s at t = 0 (at rest): c e0 [rad/s]


# ---------------------------------------------------------------------------------------------
# independent NumPy references


def _np_sta(k1, k2, s0, v0, h, n):
    """The unperturbed STA (s, v) integrated by classical RK4 with step h, n steps: (n + 1, 2)."""
    out = np.empty((n + 1, 2))
    s, v = float(s0), float(v0)
    out[0] = s, v

    def f(s, v):
        sg = float((s > 0) - (s < 0))
        return -k1 * math.sqrt(abs(s)) * sg - v, k2 * sg

    for i in range(n):
        a1 = f(s, v)
        a2 = f(s + 0.5 * h * a1[0], v + 0.5 * h * a1[1])
        a3 = f(s + 0.5 * h * a2[0], v + 0.5 * h * a2[1])
        a4 = f(s + h * a3[0], v + h * a3[1])
        s += h / 6.0 * (a1[0] + 2.0 * a2[0] + 2.0 * a3[0] + a4[0])
        v += h / 6.0 * (a1[1] + 2.0 * a2[1] + 2.0 * a3[1] + a4[1])
        out[i + 1] = s, v
    return out


def _np_lyapunov(k1, k2):
    """Moreno & Osorio (2012): P, Q of V = zeta^T P zeta, V_dot = -|x1|^(-1/2) zeta^T Q zeta,
    zeta = (|x1|^(1/2) sign x1, x2), for x1_dot = -k1 |x1|^(1/2) sign x1 + x2, x2_dot = -k2 sign x1."""
    P = 0.5 * np.array([[4.0 * k2 + k1**2, -k1], [-k1, 2.0]])
    Q = 0.5 * k1 * np.array([[2.0 * k2 + k1**2, -k1], [-k1, 1.0]])
    return P, Q


def _np_bound(k1, k2, s0, v0):
    """t_c <= 2 V(x0)^(1/2) / gamma, gamma = lambda_min(P)^(1/2) lambda_min(Q) / lambda_max(P),
    applied to the STA normalised by its homogeneity (x1 / k2, x2 / k2, gains k1 / sqrt(k2) and 1:
    the same trajectories in the same time), which makes the bound scale as the true time does,
    sqrt(s0 / k2). Returns (bound, gamma, P) of the normalised system."""
    P, Q = _np_lyapunov(k1 / math.sqrt(k2), 1.0)
    p_eig, q_eig = np.linalg.eigvalsh(P), np.linalg.eigvalsh(Q)
    gamma = math.sqrt(p_eig[0]) * q_eig[0] / p_eig[-1]
    zeta = np.array([math.copysign(math.sqrt(abs(s0 / k2)), s0), -v0 / k2])
    return 2.0 * math.sqrt(zeta @ P @ zeta) / gamma, gamma, P


# ---------------------------------------------------------------------------------------------
# the sampled law on the nominal plant, called step by step


def _closed_loop(gains, period, n_steps):
    """The law against the nominal plant, F_f = sin t, constant reference 20 deg from 5 deg at
    rest; the ideal acceleration (the plant's at the sample under the input held over the last
    period), the plant integrated by RK4 over each held period. Returns per-sample arrays
    (t, s, v, F_hat - F_f, alpha) of the state before each sample's update."""
    ctrl = tde_sta.CONTROLLER
    p = NOMINAL

    def rhs(t, a, r, mu):
        return r, tabjax.plant.acceleration(p, a, r, mu, jnp.sin(t))

    def body(carry, k):
        a, r, mu_held, state = carry
        t = k * period
        meas = tabjax.Measurement(t, a, r, tabjax.plant.acceleration(p, a, r, mu_held, jnp.sin(t)))
        ref = tabjax.ReferenceSample(TARGET + 0.0 * t, 0.0 * t, 0.0 * t)
        e, e_dot = tabjax.tracking_errors(meas, ref)
        new_state, mu, f_hat = ctrl.step(gains, p, state, meas, ref, period)
        h = period
        d1 = rhs(t, a, r, mu)
        d2 = rhs(t + h / 2, a + h / 2 * d1[0], r + h / 2 * d1[1], mu)
        d3 = rhs(t + h / 2, a + h / 2 * d2[0], r + h / 2 * d2[1], mu)
        d4 = rhs(t + h, a + h * d3[0], r + h * d3[1], mu)
        a_new = a + h / 6 * (d1[0] + 2 * d2[0] + 2 * d3[0] + d4[0])
        r_new = r + h / 6 * (d1[1] + 2 * d2[1] + 2 * d3[1] + d4[1])
        return (a_new, r_new, mu, new_state), (t, e_dot + gains.c * e, state.v, f_hat - jnp.sin(t), a)

    carry = (jnp.float64(ALPHA0), jnp.float64(0.0), jnp.float64(0.0), ctrl.init(gains, p))
    run = jax.jit(lambda: jax.lax.scan(body, carry, jnp.arange(n_steps, dtype=jnp.float64))[1])
    return [np.asarray(x) for x in run()]


# ---------------------------------------------------------------------------------------------
# 1. the convergence-time bound


def test_convergence_time_bound_is_moreno_osorios_and_its_lyapunov_function_decreases():
    k1, k2 = GAINS.k1, GAINS.k2
    # the module's bound, literal (P of the given gains) and normalised, against the NumPy one
    bound, gamma, _P = _np_bound(k1, k2, S0, 0.0)
    assert tde_sta.convergence_time_bound(k1, k2, S0) == pytest.approx(bound, rel=1e-12)
    assert tde_sta.convergence_time_bound(k1 / math.sqrt(k2), 1.0, S0 / k2) == pytest.approx(bound, rel=1e-12)
    P_lit, Q_lit = _np_lyapunov(k1, k2)
    p_eig, q_eig = np.linalg.eigvalsh(P_lit), np.linalg.eigvalsh(Q_lit)
    literal = 2.0 * math.sqrt(P_lit[0, 0] * S0) / (math.sqrt(p_eig[0]) * q_eig[0] / p_eig[-1])
    assert tde_sta.convergence_time_bound(k1, k2, S0, normalized=False) == pytest.approx(literal, rel=1e-12)
    # the literal bound is valid but ~900x loose at these gains (its P does not scale with the
    # gains); the normalised one (2.86 s) is ~23x the true time (0.126 s)
    assert literal > 100.0 * bound

    # P, Q: V_dot = -|x1|^(-1/2) zeta^T Q zeta holds identically (A^T P + P A = -Q for
    # zeta_dot = |zeta_1|^(-1) A zeta, A = [[-k1/2, 1/2], [-k2, 0]]), and both are positive definite
    kn = k1 / math.sqrt(k2)
    Pn, Qn = _np_lyapunov(kn, 1.0)
    A = np.array([[-kn / 2.0, 0.5], [-1.0, 0.0]])
    np.testing.assert_allclose(A.T @ Pn + Pn @ A, -Qn, rtol=0, atol=1e-14 * np.abs(Qn).max())
    assert np.all(np.linalg.eigvalsh(Pn) > 0) and np.all(np.linalg.eigvalsh(Qn) > 0)

    # along the STA's trajectory (normalised variables), V^(1/2) <= V0^(1/2) - gamma t / 2, the
    # inequality the bound integrates; tolerance: the RK4 trajectory's own error, 1e-6 of V0^(1/2)
    h, n = 2e-6, 100_000
    traj = _np_sta(k1, k2, S0, 0.0, h, n)
    t = h * np.arange(n + 1)
    x1, x2 = traj[:, 0] / k2, -traj[:, 1] / k2
    zeta = np.stack([np.sign(x1) * np.sqrt(np.abs(x1)), x2], axis=1)
    root_v = np.sqrt(np.einsum("ij,jk,ik->i", zeta, Pn, zeta))
    assert np.all(root_v <= np.maximum(root_v[0] - 0.5 * gamma * t, 0.0) + 1e-6 * root_v[0])


# ---------------------------------------------------------------------------------------------
# 2. finite-time convergence of s in the sampled loop


def test_sliding_variable_reaches_its_sampled_band_before_the_bound_and_stays():
    period = 1e-5
    bound, _, _ = _np_bound(GAINS.k1, GAINS.k2, S0, 0.0)
    n = math.ceil(bound / period) + 1                            # the whole bound (2.86 s)
    t, s, _v, f_err, alpha = _closed_loop(GAINS, period, n)
    assert s[0] == pytest.approx(S0, rel=1e-12)
    # Levant (1993): the sampled STA keeps |s| <= a T^2; here a ~ 1.06 k2 (measured), and the
    # band is 2 k2 T^2 (2.2e-8 rad/s, 4e-8 of s0)
    band = 2.0 * GAINS.k2 * period**2
    outside = np.nonzero(np.abs(s) > band)[0]
    t_in = t[outside[-1] + 1]                                    # from here on |s| <= band, to t = bound
    assert t_in < bound
    # the STA's own time from (s0, 0), the same way from the NumPy ODE (whose RK4 step leaves
    # |s| ~ k2 h^2 = 4e-10, inside the band): the loop's is within 1 % of it
    ode = _np_sta(GAINS.k1, GAINS.k2, S0, 0.0, 2e-6, 100_000)
    t_ode = 2e-6 * (np.nonzero(np.abs(ode[:, 0]) > band)[0][-1] + 1)
    assert abs(t_in - t_ode) <= 0.01 * t_ode, (t_in, t_ode)
    assert 0.05 < t_in < 0.2                                     # 0.126 s, 23x below the bound

    # on the surface e decays at c: alpha -> target monotonically, no overshoot
    assert np.all(np.diff(alpha) >= -1e-15) and alpha.max() <= TARGET
    # the one-sample TDE is exact at the samples here: F_hat = F_f to rounding of ~1 N quantities
    assert np.abs(f_err).max() <= 1e-12

    # the band is O(T^2): at 2 T the largest |s| after reaching is 4x (3..5) larger
    tail = t > 0.2
    t2, s2, *_ = _closed_loop(GAINS, 2 * period, int(0.5 / (2 * period)))
    ratio = np.abs(s2[t2 > 0.2]).max() / np.abs(s[tail & (t < 0.5)]).max()
    assert 3.0 < ratio < 5.0, ratio


def test_sliding_variable_follows_the_super_twisting_ode():
    """s(t), v(t) of the sampled loop against the STA's ODE from the same (s0, v0 = 0), RK4 at
    h = 2e-6 s (its own error is below 2 % of the difference measured: halving h changes it by
    2 %). The sampled law is first order in T: the difference halves with T."""
    h, horizon = 2e-6, 0.25
    ode = _np_sta(GAINS.k1, GAINS.k2, S0, 0.0, h, round(horizon / h))
    errors = {}
    for period in (1e-5, 2e-5):
        n = round(horizon / period)
        t, s, v, _, _ = _closed_loop(GAINS, period, n)
        ref = ode[:: round(period / h)][:n]
        reaching = t < 0.1                                       # v compared until s reaches 0 (0.126 s)
        errors[period] = (np.abs(s - ref[:, 0]).max(), np.abs(v - ref[:, 1])[reaching].max())
    ds, dv = errors[1e-5]
    # s: measured 3.7e-5 s0, tolerance 3x; v: a sign change of s seen up to one sample late moves
    # v by up to k2 T (1.1e-3 rad/s^2), tolerance 2 k2 T (measured 3.7e-4 rad/s^2, 6e-5 of max|v|)
    assert ds <= 1.1e-4 * S0, ds
    assert dv <= 2.0 * GAINS.k2 * 1e-5, dv
    # first order: the difference at 2 T is 2x (1.6..2.4) the one at T
    assert 1.6 < errors[2e-5][0] / ds < 2.4, errors


# ---------------------------------------------------------------------------------------------
# 3. in tabjax's rollout


@pytest.mark.parametrize("experiment", ["tracking_step", "tracking_sine"])
def test_runs_in_the_rollout(experiment):
    """4 s of the experiment at the default settings (T = 1e-5 s, the proposed controller's
    period): valid, settled within 2.5 s (on the surface the error falls from 15 deg (step) or
    10 deg (sine) to the 0.3 deg band in ln(50) / c = 1.96 s, ln(33) / c = 1.75 s, plus the 0.12 s
    reaching phase), no overshoot, and after 3 s within 0.1 deg (e(3 s) ~ 15 exp(-5.8) = 0.04 deg)."""
    cfg, params = tabjax.build(experiment, "tde_sta", final_time_s=4.0)
    result = tabjax.simulate(cfg, params)
    m = {k: float(v) for k, v in result.metrics.items()}
    assert int(result.status) == 0
    assert m["settling_time_s"] < 2.5, m
    assert m["max_error_after_3s_deg"] < 0.1, m
    assert m["max_tde_error"] < 1e-6, m                          # exact TDE on the nominal plant
    if experiment == "tracking_step":
        assert m["overshoot_deg"] < 1e-3, m


@pytest.mark.slow
@pytest.mark.parametrize("experiment", ["tracking_step", "tracking_sine", "tracking_triangle",
                                        "varying_friction", "disturbance"])
def test_paper_experiments_converge_in_the_control_period(experiment):
    """The full 20 s at T = 1e-5 s and T = 5e-6 s (plant step = T): valid, and every metric agrees
    to 1 % of its own value (or 1e-4 of its unit where it is ~0)."""
    results = []
    for period in (1e-5, 5e-6):
        cfg, params = tabjax.build(experiment, "tde_sta", tabjax.Settings(control_period_s=period, plant_step_s=period))
        result = tabjax.simulate(cfg, params)
        assert int(result.status) == 0
        results.append({k: float(v) for k, v in result.metrics.items()})
    for key, value in results[0].items():
        if key == "chattering_power":  # by definition the input's power at the sample rate
            continue
        assert abs(value - results[1][key]) <= 0.01 * abs(value) + 1e-4, (key, value, results[1][key])
    if experiment in ("tracking_step", "tracking_sine"):
        assert results[0]["settling_time_s"] < 3.0
