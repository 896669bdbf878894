"""Independent oracles for what the other tests take on trust: the SMPI and LQR laws against SciPy's
Radau solver, the sensors (noise statistics, quantisation, the backward-difference acceleration),
the actuator's delay line, plant substeps, and every metric recomputed from a recorded
trajectory. The references are tests/numpy_reference.py (plain NumPy/SciPy, float64, written
from the paper and docs/model.md; it imports nothing of tabjax) and the formulas stated here."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tabjax as tj
from tabjax.model import _sensors as sensors
from tabjax.model.plant import PlantParams
from tabjax.model._sensors import SensorParams
from tabjax.sim._experiments import Settings
from tabjax.sim._params import Pulse

import numpy_reference as ref

DEG = math.pi / 180
RAD_TO_DEG = 180 / math.pi


def _arrays(trajectory, row=None):
    out = {k: np.asarray(getattr(trajectory, k)) for k in trajectory._fields}
    return out if row is None else {k: v[row] for k, v in out.items()}


# --- the comparators against SciPy's Radau ------------------------------------------------------

# (alpha tolerance [deg], mu tolerance [N]) at the paper settings (ROS2, h = 1e-4 s, graded start),
# 3 s of the step experiment, reference Radau at rtol 1e-10.
# SMPI: measured 1.7e-4 deg and 1.1e-2 N (of max |mu| = 1.27 N): ROS2's second-order error on the
#   SMPI's lightly damped 90-350 Hz mode (Ksi / M), which falls 8x (2.1e-5 deg) at h / 2. A 10 %
#   error in Ksp moves alpha by 7e-4 deg and mu by 0.12 N; in Ksi by 2.2e-3 deg, in c by 0.5 deg.
# LQR: measured 2.7e-7 deg and 9.7e-4 N (of max |mu| = 2.6 N, during the graded start's first
#   milliseconds; 1e-9 N after 10 ms). A 10 % error in either weight moves alpha by > 0.18 deg.
COMPARATOR_TOLERANCES = {"smpi": (4e-4, 0.03), "lqr": (2e-6, 4e-3)}


@pytest.mark.parametrize("law", ["smpi", "lqr"])
def test_comparator_step_matches_scipy_radau(law):
    alpha_tol, mu_tol = COMPARATOR_TOLERANCES[law]
    cfg, p = tj.build("tracking_step", law, final_time_s=3.0, record_every=50)
    result = tj.simulate(cfg, p)
    assert int(result.status) == 0
    tr = _arrays(result.trajectory)
    alpha_ref, mu_ref = ref.comparator_step_response(law, tr["t"])
    alpha_err = np.abs(tr["alpha"] - alpha_ref).max() * RAD_TO_DEG
    mu_err = np.abs(tr["mu"] - mu_ref).max()
    assert alpha_err < alpha_tol, (law, alpha_err)
    assert mu_err < mu_tol, (law, mu_err)


# --- sensors ------------------------------------------------------------------------------------

ALPHA_STD, RATE_STD = 0.01 * DEG, 0.02  # [rad], [rad/s]


def _check_gaussian(draws, std, label):
    """Mean 0 and std as configured, unit-normal shape, no lag-1 correlation. Tolerances: 5
    standard errors of each estimate over n draws (mean: std / sqrt n; std: std / sqrt 2n; the
    fraction within one std, 0.6827: sqrt(p (1 - p) / n); correlation: 1 / sqrt n)."""
    n = draws.size
    assert abs(draws.mean()) < 5 * std / math.sqrt(n), (label, draws.mean(), std)
    assert abs(draws.std() / std - 1) < 5 / math.sqrt(2 * n), (label, draws.std(), std)
    within = np.mean(np.abs(draws) < std)
    assert abs(within - 0.6827) < 5 * math.sqrt(0.6827 * 0.3173 / n), (label, within)  # uniform noise: 0.577
    lag1 = np.corrcoef(draws[:-1], draws[1:])[0, 1]
    assert abs(lag1) < 5 / math.sqrt(n), (label, lag1)


def test_sensor_noise_has_the_configured_statistics():
    members, samples = 8, 5000
    alpha, rate = 0.3, -0.7  # [rad], [rad/s]
    keys = jnp.asarray([(0, m) for m in range(members)], jnp.uint32)

    def measure(key, k):
        p = SensorParams(alpha_noise_std_rad=ALPHA_STD, rate_noise_std_rad_s=RATE_STD, key=key)
        return sensors.measure(p, k, jnp.float64(alpha), jnp.float64(rate), True)

    run = jax.jit(jax.vmap(jax.vmap(measure, (None, 0)), (0, None)))
    a, r = (np.asarray(x) for x in run(keys, jnp.arange(samples)))
    assert a.shape == (members, samples)
    n_alpha, n_rate = (a - alpha).ravel(), (r - rate).ravel()
    _check_gaussian(n_alpha, ALPHA_STD, "alpha")
    _check_gaussian(n_rate, RATE_STD, "rate")
    n = n_alpha.size
    assert abs(np.corrcoef(n_alpha, n_rate)[0, 1]) < 5 / math.sqrt(n)  # the two channels are independent
    assert abs(np.corrcoef(a[0] - alpha, a[1] - alpha)[0, 1]) < 5 / math.sqrt(samples)  # keys give independent streams
    # without the config's noise switch, or with zero std, the measurement is the state itself
    quiet = SensorParams(alpha_noise_std_rad=ALPHA_STD, rate_noise_std_rad_s=RATE_STD)
    assert [float(x) for x in sensors.measure(quiet, 3, jnp.float64(alpha), jnp.float64(rate), False)] == [alpha, rate]
    assert [float(x) for x in sensors.measure(SensorParams(), 3, jnp.float64(alpha), jnp.float64(rate), True)] == [alpha, rate]


def test_sensor_noise_reaches_the_controller_as_configured():
    # A sampled LQR is linear in what it measures, mu_k = k_e (alpha_d - alpha_m) - k_e_dot rate_m,
    # so the residual r_k = k_e (alpha_d - alpha_k) - k_e_dot alpha_dot_k - mu_k of the recorded
    # true state is k_e n_alpha + k_e_dot n_rate. Member 0 has only angle noise, member 1 only rate
    # noise; K from SciPy's CARE (tests/numpy_reference.py). 1e4 samples at T = 1e-5 s.
    T = 1e-5
    cfg, p = tj.build("tracking_step", "lqr", Settings(T, T), final_time_s=0.1, record_every=1, sensor_noise=True,
                      sensor=SensorParams(key=(3, 4)))
    batch = tj.simulate_batch(cfg, p, {"sensor.alpha_noise_std_rad": np.array([ALPHA_STD, 0.0]),
                                       "sensor.rate_noise_std_rad_s": np.array([0.0, RATE_STD])})
    assert list(np.asarray(batch.status)) == [0, 0]
    k_e, k_e_dot = ref.lqr_gain(20.0)
    for row, gain, std, label in ((0, k_e, ALPHA_STD, "alpha"), (1, k_e_dot, RATE_STD, "rate")):
        tr = _arrays(batch.trajectory, row)
        residual = k_e * (tr["alpha_ref"] - tr["alpha"]) - k_e_dot * tr["alpha_dot"] - tr["mu"]
        _check_gaussian(residual / gain, std, label)


def test_quantisation_rounds_to_the_nearest_grid_point():
    rng = np.random.default_rng(0)
    x = rng.uniform(-2.0, 2.0, 20000)
    for step in (1e-3, 3.7e-4, 0.05):
        q = np.asarray(jax.jit(sensors.quantize)(jnp.asarray(x), step))
        ratio = q / step
        assert np.all(np.abs(ratio - np.round(ratio)) < 1e-9)  # on the grid (round-off of q / step only)
        err = np.abs(q - x)
        assert np.all(err <= step / 2 * (1 + 1e-12)), err.max() / step  # the nearest grid point
        assert err.max() > 0.49 * step  # and really rounded (errors fill [0, step / 2])
    np.testing.assert_array_equal(np.asarray(sensors.quantize(jnp.asarray(x), 0.0)), x)  # 0: no quantisation
    p = SensorParams(alpha_quantum_rad=1e-3, rate_quantum_rad_s=0.25)
    a, r = sensors.measure(p, 0, jnp.float64(0.12345), jnp.float64(-3.3), False)
    assert math.isclose(float(a), 0.123, rel_tol=1e-14) and math.isclose(float(r), -3.25, rel_tol=1e-14)


def test_quantised_sensors_and_backward_difference_in_the_loop():
    # The AFSMC with quantised angle (1e-4 rad) and rate (1e-4 rad/s) sensors and the
    # backward-difference acceleration, against the NumPy loop with the same sensors (same
    # algorithm: agreement to round-off, measured 4e-14 deg over 5000 samples), and the friction
    # estimate of each recorded sample recomputed from eq. 16 with
    # a_meas = (q(rate_k) - q(rate_{k-1})) / T (0 at k = 0) from the recorded true states.
    T, qa, qr = 1e-5, 1e-4, 1e-4
    cfg, p = tj.build("tracking_step", "afsmc", Settings(T, T, accel_measurement="backward_difference"),
                      final_time_s=0.05, record_every=1, sensor=SensorParams(alpha_quantum_rad=qa, rate_quantum_rad_s=qr))
    result = tj.simulate(cfg, p)
    assert int(result.status) == 0
    tr = _arrays(result.trajectory)
    r = ref.afsmc_rollout(tf=0.05, period=T, accel_measurement="backward_difference", alpha_quantum_rad=qa,
                          rate_quantum_rad_s=qr)
    np.testing.assert_allclose(tr["alpha"] * RAD_TO_DEG, r["alpha"] * RAD_TO_DEG, atol=1e-9, rtol=0)
    np.testing.assert_allclose(tr["mu"], r["mu"], atol=1e-9, rtol=0)
    alpha_m, rate_m = np.round(tr["alpha"] / qa) * qa, np.round(tr["alpha_dot"] / qr) * qr
    a_meas = np.concatenate([[0.0], np.diff(rate_m) / T])
    mu_prev = np.concatenate([[0.0], tr["mu"][:-1]])
    f_hat = mu_prev - ref.inertia(alpha_m) * a_meas - ref.coriolis(alpha_m, rate_m) * rate_m - ref.K_G * alpha_m
    # scale: the friction amplitude, 1 N; the estimate's error here is 0.09 N (the quantised rate)
    np.testing.assert_allclose(tr["friction_estimate"], f_hat, atol=1e-9, rtol=0)
    assert np.abs(tr["friction"] - tr["friction_estimate"]).max() > 0.01  # the measurement matters


# --- actuator delay and plant substeps ----------------------------------------------------------

def _shifted(mu, d, gain):
    return gain * np.concatenate([np.zeros(d), mu[:mu.size - d]])


def test_actuator_delay_applies_the_command_of_d_samples_ago():
    # Delay line of max_delay_steps = 3; members with d = 0, 1, 2, 3 (d = the line's length
    # included) and gain 0.3 (the time-delay estimate stays stable with a d-sample delay only for
    # gains below ~2 sin(pi / (2 (2d + 1)))). Against (i) the NumPy closed loop with the same
    # actuator, and (ii) the open plant driven by gain x the recorded commands shifted by d (0
    # before the first), which reproduces alpha to round-off, while a shift of d - 1 or d + 1
    # misses it by 3e-4 deg.
    T, gain, delays = 1e-5, 0.3, (0, 1, 2, 3)
    cfg, p = tj.build("tracking_step", "afsmc", Settings(T, T), final_time_s=0.02, record_every=1)
    cfg = dataclasses.replace(cfg, max_delay_steps=3)
    batch = tj.simulate_batch(cfg, tj.set_leaf(p, "actuator.gain", gain), {"actuator.delay_steps": np.array(delays)})
    assert list(np.asarray(batch.status)) == [0] * len(delays)
    for row, d in enumerate(delays):
        tr = _arrays(batch.trajectory, row)
        r = ref.afsmc_rollout(tf=0.02, period=T, delay_steps=d, actuator_gain=gain)
        np.testing.assert_allclose(tr["alpha"] * RAD_TO_DEG, r["alpha"] * RAD_TO_DEG, atol=1e-9, rtol=0, err_msg=f"d={d}")
        np.testing.assert_allclose(tr["mu"], r["mu"], atol=1e-9, rtol=0, err_msg=f"d={d}")
        for shift in (d - 1, d, d + 1):
            if shift < 0:
                continue
            alpha, rate = ref.semi_implicit_euler_replay(tr["t"], tr["alpha"][0], tr["alpha_dot"][0],
                                                         _shifted(tr["mu"], shift, gain), T, 1)
            err = np.abs(alpha - tr["alpha"]).max() * RAD_TO_DEG
            if shift == d:
                assert err < 1e-10, (d, err)
            else:
                assert err > 1e-5, (d, shift, err)


def test_plant_substeps_integrate_the_held_input():
    # T = 2e-5 s with a plant step of 5e-6 s (4 substeps): against the NumPy closed loop with 4
    # semi-implicit Euler steps per held input (round-off: measured 0 deg), and the open plant
    # driven by the recorded mu with 4 steps per sample (round-off), where 1, 2 or 8 steps per
    # sample miss alpha by 4e-5 to 2e-4 deg.
    T, n = 2e-5, 4
    cfg, p = tj.build("tracking_step", "afsmc", Settings(T, T / n), final_time_s=0.05, record_every=1)
    assert cfg.substeps == n
    result = tj.simulate(cfg, p)
    assert int(result.status) == 0
    tr = _arrays(result.trajectory)
    r = ref.afsmc_rollout(tf=0.05, period=T, substeps=n)
    np.testing.assert_allclose(tr["alpha"] * RAD_TO_DEG, r["alpha"] * RAD_TO_DEG, atol=1e-9, rtol=0)
    np.testing.assert_allclose(tr["mu"], r["mu"], atol=1e-9, rtol=0)
    for steps in (1, 2, n, 2 * n):
        alpha, rate = ref.semi_implicit_euler_replay(tr["t"], tr["alpha"][0], tr["alpha_dot"][0], tr["mu"], T, steps)
        err = np.abs(alpha - tr["alpha"]).max() * RAD_TO_DEG
        assert (err < 1e-10) if steps == n else (err > 1e-5), (steps, err)


# --- every metric from the recorded trajectory --------------------------------------------------

def _graded_start(n_steps, period, startup_steps, growth):
    """(t_k, h_k) of the graded start as docs/model.md and LoopConfig describe it: K steps
    h_k = c T r^(k - K) whose sum is m T, m = round((1 - r^-K) / (r - 1)), then steps T with
    t_k = (k - K + m) T on the uniform grid; without a start t_k = k T."""
    k = np.arange(n_steps)
    h, t = np.full(n_steps, period), k * period
    if startup_steps:
        K, r = startup_steps, growth
        m = max(1, round((1 - r ** (-K)) / (r - 1)))
        c = m * (r - 1) / (1 - r ** (-K))
        h[:K] = c * period * r ** (k[:K] - float(K))
        t = np.where(k < K, np.concatenate([[0.0], np.cumsum(h[:K])])[np.minimum(k, K)], (k - K + m) * period)
        assert math.isclose(h[:K].sum(), m * period, rel_tol=1e-12)  # the start ends on the grid
    return t, h


@pytest.mark.parametrize("controller, tf, pulse", [
    # sampled AFSMC (T = 2e-5 s), nominal mass 20 % high so that the friction estimate errs
    ("afsmc", 4.0, Pulse(2.5, 0.5, 1.0)),
    # continuous PID (ROS2 with the graded start: non-uniform weights), 3.4 deg of overshoot
    ("pid", 3.5, Pulse(2.0, 0.5, 1.0)),
])
def test_every_metric_equals_its_definition_on_the_recorded_trajectory(controller, tf, pulse):
    settings = Settings(2e-5, 2e-5) if controller == "afsmc" else None
    nominal = PlantParams(m=0.012) if controller == "afsmc" else None
    cfg, p = tj.build("disturbance", controller, settings, final_time_s=tf, record_every=1, nominal=nominal)
    p = tj.set_leaf(p, "disturbance", pulse)
    result = tj.simulate(cfg, p)
    assert int(result.status) == 0
    tr = _arrays(result.trajectory)
    T = p.timing.control_period_s
    t, dt = _graded_start(cfg.n_steps, T, cfg.startup_steps, cfg.startup_growth)
    np.testing.assert_allclose(tr["t"], t, rtol=1e-12, atol=1e-15)  # the sample times themselves
    assert t[-1] < tf <= t[-1] + dt[-1] + 1e-12  # the samples cover [0, tf)
    expected = ref.metrics_from_samples(
        t, dt, tf, tr["alpha"], tr["alpha_ref"], tr["mu"],
        friction=tr["friction"] if controller == "afsmc" else None, friction_estimate=tr["friction_estimate"],
        target=20 * DEG, alpha0=5 * DEG, disturbance_start=pulse.start_s)
    got = {k: float(v) for k, v in result.metrics.items()}
    assert set(got) == set(expected)
    # non-trivial values (a zero would let a wrong definition agree); the AFSMC's approach from
    # below has no overshoot, the PID's 3.4 deg checks that one
    assert all(v > 0 for k, v in expected.items() if not (k == "overshoot_deg" and controller == "afsmc")), expected
    for name, value in expected.items():
        # sums of 2e5 float64 terms in another order: measured 5e-14 relative; maxima and sample
        # times are the same numbers. A definition off by one sample (a window's edge, the
        # settling time's + T) moves a metric by >= 1e-6 relative
        assert math.isclose(got[name], value, rel_tol=1e-10, abs_tol=0.0), (name, got[name], value)
