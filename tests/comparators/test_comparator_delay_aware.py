"""The delay-aware time-delay estimate (tabjax.comparators.delay_aware_tde,
docs/comparators_part_a.md): at zero delay it is the proposed controller bit for bit; its
estimate pairs the measured acceleration with the command the delay applied (direct calls, and
the closed loop against a plain-NumPy float64 loop built from tests/numpy_reference.py, which
imports nothing of tabjax); under a known computation delay it meets the paper's specification
where the proposed controller fails; and its delay margin is the one the sampled sliding loop's
analysis predicts.

Tolerances are relative to each quantity's own scale and each states why it is what it is.
"""
import dataclasses
import math

import jax
import numpy as np
import pytest

import tabjax as tj
from tabjax.comparators import delay_aware_tde as dat

import numpy_reference as nr

DEG = math.pi / 180.0
EPS = np.finfo(float).eps
SPEC = dict(settling_time_s=3.0, overshoot_deg=0.5, final_error_deg=0.05)  # sweeps/margins.toml [spec]


def _with_delay(cfg, params, delays, max_delay=None):
    """cfg with a delay line of max(delays) (or max_delay) samples, params with the first delay."""
    longest = max(delays) if max_delay is None else max_delay
    return (dataclasses.replace(cfg, max_delay_steps=int(longest)),
            params._replace(actuator=params.actuator._replace(delay_steps=delays[0])))


def _paper_gains(**changes):
    """The delay-aware gains at the proposed controller's own values (boundary layer 0.1)."""
    afsmc = tj.get_controller("afsmc").gains_type()
    return dat.DelayAwareGains(**{f: getattr(afsmc, f) for f in afsmc._fields})._replace(**changes)


# ---------------------------------------------------------------------------------------------
# d = 0: the proposed controller


def test_zero_delay_step_is_the_proposed_controllers_bit_for_bit():
    # direct calls, each law compiled alone, over 2000 random samples: d = 0 hands the proposed
    # controller's step its own mu_prev, so mu, F_hat and the weights are its own, bit for bit
    afsmc = tj.get_controller("afsmc")
    nominal = tj.PlantParams()
    rng = np.random.default_rng(4)
    n = 2000
    x = [rng.uniform(5, 25, n) * DEG, rng.uniform(-50, 50, n) * DEG, rng.uniform(-200, 200, n), rng.uniform(-5, 5, n),
         rng.uniform(-1, 1, (n, 25))]
    ref = tj.ReferenceSample(20 * DEG, 0.01, -0.2)

    def proposed(gains, alpha, rate, accel, mu_prev, theta):
        g = dat.afsmc_gains(gains)
        state = afsmc.init(g, nominal)._replace(theta=tuple(theta), mu_prev=mu_prev)
        new, mu, f_hat = afsmc.step(g, nominal, state, tj.Measurement(0.0, alpha, rate, accel), ref, 1e-5)
        return new.theta, mu, f_hat

    def aware(gains, alpha, rate, accel, mu_prev, theta):
        past = tuple(mu_prev + i + 1.0 for i in range(dat.MAX_DELAY_SAMPLES))  # other commands, unused at d = 0
        state = dat.init(gains, nominal)._replace(theta=tuple(theta), mu_prev=mu_prev, past=past)
        new, mu, f_hat = dat.step(gains, nominal, state, tj.Measurement(0.0, alpha, rate, accel), ref, 1e-5)
        return new.theta, mu, f_hat

    batched = (None, 0, 0, 0, 0, 0)
    run_proposed, run_aware = jax.jit(jax.vmap(proposed, batched)), jax.jit(jax.vmap(aware, batched))
    for gains in (_paper_gains(known_delay_samples=0.0), dat.DelayAwareGains(known_delay_samples=-1.0)):
        a, b = run_proposed(gains, *x), run_aware(gains, *x)
        for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            assert np.array_equal(np.asarray(u), np.asarray(v))


@pytest.mark.parametrize("experiment, accel, line, paper, exact", [
    ("tracking_step", "ideal", 0, True, False),
    ("tracking_step", "backward_difference", 3, False, False),
    ("tracking_sine", "ideal", 0, False, True),
])
def test_zero_delay_rollout_is_the_proposed_controllers(experiment, accel, line, paper, exact):
    # d = 0 (following the loop's delay, with or without a delay line): the same law on the same
    # values. Two different XLA programs, though: XLA:CPU duplicates the law's arithmetic into
    # each consumer's fusion and always lets LLVM contract multiply-adds, so the copies a program
    # records may round differently in the last bit depending on how it was fused. Measured over
    # 0.1 s: the angle identical at every sample in every setting; every signal and metric
    # identical on the sine (ideal and backward difference, with and without a delay line) and on
    # the step with a delay line and the ideal acceleration; elsewhere on the step mu differs by
    # up to 1.7 ulps of its scale (ideal) at 8 % of the samples, and the backward difference
    # amplifies a rate's last bit by M / T (up to 106 ulps of mu). Bounds: the angle exact; mu,
    # F_hat within 8 eps of |mu| plus 4 eps of max |rate| M_bar(5 deg) / T for the backward
    # difference; metrics to 1e-9 relative or 1e-12 absolute (max_tde_error is ~1e-15 N here).
    settings = tj.Settings(1e-5, 1e-5, accel_measurement=accel)
    gains = _paper_gains(known_delay_samples=-1.0) if paper else dat.DelayAwareGains()
    runs = []
    for name, g in (("afsmc", dat.afsmc_gains(gains)), ("delay_aware_tde", gains)):
        cfg, p = tj.build(experiment, name, settings, gains=g, final_time_s=0.1, record_every=1)
        if line:
            cfg, p = _with_delay(cfg, p, [0], max_delay=line)
        runs.append(tj.simulate(cfg, p))
    a, b = runs
    ta, tb = a.trajectory, b.trajectory
    assert np.array_equal(np.asarray(ta.alpha), np.asarray(tb.alpha))
    mu_scale = np.abs(np.asarray(ta.mu)).max()
    amplified = 4 * EPS * np.abs(np.asarray(ta.alpha_dot)).max() * nr.inertia(5 * DEG) / 1e-5
    tol = 8 * EPS * mu_scale + (amplified if accel == "backward_difference" else 0.0)
    for field in ("mu", "friction_estimate"):
        assert np.abs(np.asarray(getattr(ta, field)) - np.asarray(getattr(tb, field))).max() <= tol, field
    for key in a.metrics:
        np.testing.assert_allclose(float(b.metrics[key]), float(a.metrics[key]), rtol=1e-9, atol=1e-12, err_msg=key)
    if exact:  # measured bit for bit (see above)
        for field in ta._fields:
            assert np.array_equal(np.asarray(getattr(ta, field)), np.asarray(getattr(tb, field))), field
        assert {k: float(v) for k, v in a.metrics.items()} == {k: float(v) for k, v in b.metrics.items()}


# ---------------------------------------------------------------------------------------------
# the pairing


def test_estimate_pairs_the_acceleration_with_the_command_d_samples_older():
    # direct calls with random measurements: F_hat = mu_c[k-1-d] - M a - C rate - G (0 before
    # the first command), and mu minus F_hat is the proposed controller's law on the same state
    # (its step given mu_prev = mu_c[k-1-d]): identical operations, so equal to round-off of the
    # terms (8 eps of their size)
    afsmc = tj.get_controller("afsmc")
    nominal = tj.PlantParams()
    rng = np.random.default_rng(3)
    n = 30
    alpha, rate, accel = rng.uniform(5, 25, n) * DEG, rng.uniform(-50, 50, n) * DEG, rng.uniform(-200, 200, n)
    ref = tj.ReferenceSample(20 * DEG, 0.0, 0.0)
    step, afsmc_step = jax.jit(dat.step), jax.jit(afsmc.step)
    for d in (0, 1, 4, dat.MAX_DELAY_SAMPLES, 40):  # 40: clipped to MAX_DELAY_SAMPLES
        gains = dat.DelayAwareGains(known_delay_samples=float(d))
        state = dat.init(gains, nominal)
        mus = []
        for k in range(n):
            meas = tj.Measurement(0.0, alpha[k], rate[k], accel[k])
            lag = 1 + min(d, dat.MAX_DELAY_SAMPLES)
            caused = mus[k - lag] if k - lag >= 0 else 0.0
            expected_f = (caused - nr.inertia(alpha[k]) * accel[k] - nr.coriolis(alpha[k], rate[k]) * rate[k]
                          - nr.K_G * alpha[k])
            inner = afsmc.init(dat.afsmc_gains(gains), nominal)._replace(theta=state.theta, mu_prev=caused)
            _, mu_ref, _ = afsmc_step(dat.afsmc_gains(gains), nominal, inner, meas, ref, 1e-5)
            state, mu, f_hat = step(gains, nominal, state, meas, ref, 1e-5)
            scale = abs(caused) + abs(nr.inertia(alpha[k]) * accel[k]) + abs(float(mu)) + 1.0
            assert abs(float(f_hat) - expected_f) <= 8 * EPS * scale, (d, k)
            assert float(mu) == float(mu_ref), (d, k)
            mus.append(float(mu))


def _np_delay_aware_rollout(tf, period, delay, gains):
    """The delay-aware law on the step experiment with F_f = sin t in float64 NumPy: the proposed
    controller's sample (numpy_reference.afsmc_law) with mu_prev = mu_c[k-1-d], the plant driven
    by mu_c[k-d] (0 before the first command), semi-implicit Euler at the period, ideal
    acceleration (the plant's at the sample under the input it received over the last period)."""
    n = int(round(tf / period))
    alpha, rate = 5 * DEG, 0.0
    theta = np.zeros((5, 5))
    commands, out = [], {key: [] for key in ("alpha", "mu", "f_hat")}
    applied_prev = 0.0
    for k in range(n):
        t = k * period
        acc = nr.accel(alpha, rate, applied_prev, math.sin(t))
        caused = commands[k - 1 - delay] if k - 1 - delay >= 0 else 0.0
        mu, f_hat, theta = nr.afsmc_law(theta, caused, alpha, rate, acc, 20 * DEG, period, gains.a, gains.b, gains.c,
                                        gains.L, gains.boundary_layer)
        commands.append(mu)
        applied = commands[k - delay] if k >= delay else 0.0
        for key, v in zip(out, (alpha, mu, f_hat)):
            out[key].append(v)
        rate = rate + period * nr.accel(alpha, rate, applied, math.sin(t))
        alpha = alpha + period * rate
        applied_prev = applied
    return {key: np.array(v) for key, v in out.items()}


def test_closed_loop_under_a_known_delay_matches_numpy_loop():
    # d = 3 samples, the known delay following the loop's (known_delay_samples = -1): the same
    # algorithm in both, operations in another order, so round-off only; 1e-9 of each signal's
    # scale over 0.03 s (3000 samples; measured: alpha identical, mu and F_hat within 4e-16)
    delay, tf, period = 3, 0.03, 1e-5
    gains = dat.DelayAwareGains()
    ref = _np_delay_aware_rollout(tf, period, delay, gains)
    cfg, p = tj.build("tracking_step", "delay_aware_tde", tj.Settings(period, period), final_time_s=tf, record_every=1)
    cfg, p = _with_delay(cfg, p, [delay])
    traj = tj.simulate(cfg, p).trajectory
    mu_scale = np.abs(ref["mu"]).max()
    assert np.abs(np.asarray(traj.alpha) - ref["alpha"]).max() <= 1e-9 * np.ptp(ref["alpha"])
    assert np.abs(np.asarray(traj.mu) - ref["mu"]).max() <= 1e-9 * mu_scale
    assert np.abs(np.asarray(traj.friction_estimate) - ref["f_hat"]).max() <= 1e-9 * mu_scale


def test_negative_known_delay_follows_the_loops_delay():
    # -1 (the default) and the loop's delay given explicitly run the same law: identical rollouts
    cfg, p = tj.build("tracking_step", "delay_aware_tde", tj.Settings(1e-5, 1e-5), final_time_s=0.02, record_every=1)
    cfg, p = _with_delay(cfg, p, [2])
    follows = tj.simulate(cfg, p).trajectory
    explicit = tj.simulate(cfg, p._replace(gains=p.gains._replace(known_delay_samples=2.0))).trajectory
    assert np.array_equal(np.asarray(follows.mu), np.asarray(explicit.mu))
    assert dat.CONTROLLER.follows == (("gains.known_delay_samples", "actuator.delay_steps"),)


# ---------------------------------------------------------------------------------------------
# the specification under a computation delay


def _spec_met(metrics, status):
    """Valid and within the specification (overshoot only where the reference is a step)."""
    return (status == 0) & np.all([np.asarray(metrics[k]) <= v for k, v in SPEC.items() if k in metrics], axis=0)


def _delay_batch(controller, delays, gains=None, experiment="tracking_step", period=2e-5):
    """One rollout per delay of ``controller`` on ``experiment`` at the margins' base settings
    (sweeps/margins.toml: T = 2e-5 s, 5 s, float64); the delay-aware law's known delay follows."""
    cfg, p = tj.build(experiment, controller, tj.Settings(period, period), gains=gains, final_time_s=5.0)
    cfg, p = _with_delay(cfg, p, delays)
    return tj.simulate_batch(cfg, p, {"actuator.delay_steps": np.asarray(delays, float)})


def test_known_delay_meets_the_specification_where_the_proposed_controller_fails():
    # T = 2e-5 s, 5 s, float64 (the margins' base): d = 1, 2, 3 with the known delay = d. The
    # proposed controller's estimate is off by mu_c[k-1] - mu_c[k-1-d] and its input runs away
    # (measured: |mu| 3.5e4-8.7e4 N, left the model at d = 1, diverged at d = 2, 3), at its own
    # boundary layer and at the delay-aware law's alike: the pairing fails it, not Delta. The
    # delay-aware law settles as at d = 0 (measured: settling 1.956 s, final error 0.0090 deg, no
    # overshoot, max |mu| 3.665 N) and without a limit cycle: its total variation of the input
    # stays within 1 % of d = 0's (measured 0.02 %; it grows 3e4-fold once the in-layer loop is
    # unstable, test_delay_margin_is_the_sampled_sliding_loops)
    delays = [0, 1, 2, 3]
    aware = _delay_batch("delay_aware_tde", delays)
    ok_aware = _spec_met(aware.metrics, np.asarray(aware.status))
    assert ok_aware.all(), {k: np.asarray(v) for k, v in aware.metrics.items()}
    tv = np.asarray(aware.metrics["tv_u"])
    assert np.all(np.abs(tv / tv[0] - 1.0) < 0.01), tv
    for gains in (None, dat.afsmc_gains(dat.DelayAwareGains())):  # Delta = 0.1 (its own), 1.0
        afsmc = _delay_batch("afsmc", delays, gains=gains)
        ok_afsmc = _spec_met(afsmc.metrics, np.asarray(afsmc.status))
        assert ok_afsmc[0] and not ok_afsmc[1:].any(), np.asarray(afsmc.status)
        assert np.all(np.asarray(afsmc.status)[1:] != 0), np.asarray(afsmc.status)


@pytest.mark.slow
def test_delay_margin_is_the_sampled_sliding_loops():
    # Inside the boundary layer s[k+1] = s[k] - g s[k-d], g = (a + b / Delta) T / M, which is
    # stable iff g < 2 sin(pi / (2 (2 d + 1))). At the defaults (Delta = 1) and T = 2e-5 s,
    # g(20 deg) = 0.227: stable to d = 6 (bound 0.241), not at d = 7 (0.209). Measured: d <= 6
    # clean (tv_u within 1 % of d = 0's) on the step and the sine, d = 7 a limit cycle, d = 8
    # out of the specification on both. With the proposed controller's Delta = 0.1, g = 0.81:
    # clean to d = 1 only (bound at d = 2: 0.618); beyond it the specification still holds to
    # d = 4 (sine) and 6 (step), in a limit cycle that raises tv_u 3e4-fold.
    g = lambda delta: (5.0 + 2.0 / delta) * 2e-5 / nr.inertia(20 * DEG)
    bound = lambda d: 2 * math.sin(math.pi / (2 * (2 * d + 1)))
    assert bound(7) < g(1.0) < bound(6) and bound(2) < g(0.1) < bound(1)
    delays = [0, 6, 7, 8]
    for experiment in ("tracking_step", "tracking_sine"):
        r = _delay_batch("delay_aware_tde", delays, experiment=experiment)
        tv = np.asarray(r.metrics["tv_u"])
        clean = np.abs(tv / tv[0] - 1.0) < 0.01
        assert clean.tolist() == [True, True, False, False], (experiment, tv)
        ok = _spec_met(r.metrics, np.asarray(r.status))
        assert ok[:2].all() and not ok[3], (experiment, {k: np.asarray(v) for k, v in r.metrics.items()})
    r = _delay_batch("delay_aware_tde", [0, 1, 2], gains=_paper_gains())
    tv = np.asarray(r.metrics["tv_u"])
    assert (np.abs(tv / tv[0] - 1.0) < 0.01).tolist() == [True, True, False], tv
