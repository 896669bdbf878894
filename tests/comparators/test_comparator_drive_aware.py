"""The drive-aware time-delay estimates (tabjax.comparators.tde_force, tde_drive_model;
docs/comparators.md, "Drive-aware TDE") and the drive-force measurement they read
(``Measurement.drive_force``, tabjax.model.channel.force_sensing): the closed loop through
delay, lag and play against a plain-NumPy float64 loop (tests/numpy_drive_reference.py, which
imports nothing of tabjax); the estimate exact to round-off on a constant friction when the
drive is known; the proposed controller operation for operation at tau_a = 0 and d = 0; the
sampled sliding loop's predicted stability boundary against the margins search; bad input.

Tolerances are relative to each quantity's own scale and each states why it is what it is.
"""
import math

import jax
import numpy as np
import pytest

import tabjax as tj
from tabjax.comparators import tde_drive_model as tdm
from tabjax.comparators import tde_force as tdf
from tabjax.model.frictions.sinusoid import SinusoidParams
from tabjax.sim._channel import lines_for
from tabjax.sim._validation import validate_params

import numpy_drive_reference as ndr
from definition_files import DROP, edit
from sweep_helpers import run_cli, write

DEG = math.pi / 180.0
EPS = np.finfo(float).eps


def _build(controller, stages, tf, period=1e-5, gains=None, friction=None, leaves=(), max_delay=0, max_latency=0):
    """(cfg, params) of ``controller`` on the 20 deg step through ``stages`` at ``period`` (one
    semi-implicit Euler plant step per period), every sample recorded, ``leaves`` set."""
    cfg, p = tj.build("tracking_step", controller, tj.Settings(period, period), gains=gains, friction_params=friction,
                      channel=list(stages), final_time_s=tf, record_every=1, max_delay_steps=max_delay,
                      max_latency_steps=max_latency)
    for leaf, value in dict(leaves).items():
        p = tj.set_leaf(p, leaf, value)
    return cfg, p


# ---------------------------------------------------------------------------------------------
# against the NumPy loop


CASES = {
    # the force measured like the tip: through delay 2, a 0.2 ms lag (20 periods) and 0.02 N of play
    "force": dict(estimate="force", stages=("actuator", "play"), tau=2e-4, play_width=0.02),
    # with tip sensing every 2 samples and 1 sample late, the force sampled alike (it follows)
    "force_sensed": dict(estimate="force", stages=("actuator", "play", "sensing"), tau=2e-4, play_width=0.02,
                         sensing=(2, 1)),
    # the drive model mismatched (tau_hat = tau / 2) and saturating at 3 N, the delay it follows
    "model": dict(estimate="model", stages=("actuator", "play"), tau=2e-4, play_width=0.02, tau_hat=1e-4,
                  u_max_hat=3.0),
}


@pytest.mark.parametrize("case", CASES)
def test_closed_loop_through_delay_lag_and_play_matches_numpy_loop(case):
    # the same algorithm in both, operations in another order, so round-off only: 1e-9 of each
    # signal's scale over 0.02 s (2000 samples)
    spec = dict(CASES[case])
    estimate, stages = spec.pop("estimate"), spec.pop("stages")
    delay, tf = 2, 0.02
    ref = ndr.drive_tde_rollout(estimate, tf=tf, delay_steps=delay, d_hat=delay, **spec)
    controller = {"force": "tde_force", "model": "tde_drive_model"}[estimate]
    gains = (tdm.DriveModelGains(drive_time_constant_s=spec["tau_hat"], drive_force_limit_N=spec["u_max_hat"])
             if estimate == "model" else None)
    leaves = {"actuator.delay_steps": delay, "channel.actuator.time_constant_s": spec["tau"],
              "channel.transmission.half_width_N": spec["play_width"]}
    if "sensing" in spec:
        leaves.update({"channel.sensing.period_samples": spec["sensing"][0],
                       "channel.sensing.latency_samples": spec["sensing"][1]})
    cfg, p = _build(controller, stages, tf, gains=gains, leaves=leaves, max_delay=delay,
                    max_latency=1 if "sensing" in stages else 0)
    traj = tj.simulate(cfg, p).trajectory
    mu_scale = np.abs(ref["mu"]).max()
    assert np.abs(np.asarray(traj.alpha) - ref["alpha"]).max() <= 1e-9 * np.ptp(ref["alpha"])
    assert np.abs(np.asarray(traj.mu) - ref["mu"]).max() <= 1e-9 * mu_scale
    assert np.abs(np.asarray(traj.friction_estimate) - ref["f_hat"]).max() <= 1e-9 * mu_scale
    # the reference is not the proposed controller's loop: its estimate pairs another force
    plain = ndr.drive_tde_rollout("command", tf=tf, delay_steps=delay, **{k: v for k, v in spec.items()
                                                                          if k in ("tau", "play_width", "sensing")})
    assert np.abs(plain["f_hat"] - ref["f_hat"]).max() > 1e-3 * mu_scale


# ---------------------------------------------------------------------------------------------
# the drive known: the estimate exact


@pytest.mark.parametrize("controller", ["tde_force", "tde_drive_model"])
def test_known_drive_estimate_is_exact_to_round_off_on_a_constant_friction(controller):
    # tau_hat = tau_a, d_hat = d, an exact force sensor, the nominal model, the ideal
    # acceleration: F_hat[k] = u(t_k) - M alpha_ddot(t_k) - C alpha_dot - G = F_f(t_k), and the
    # error the law is left with over the next period is the friction's change over it: 0 for a
    # constant friction. Bound: 64 eps of the terms' scale (|mu| and M |alpha_ddot| up to a few N)
    tau, delay, offset = 5e-4, 2, 0.3
    gains = tdm.DriveModelGains(drive_time_constant_s=tau, drive_force_limit_N=3.0) if controller == "tde_drive_model" else None
    cfg, p = _build(controller, ("actuator",), 0.05, gains=gains, friction=SinusoidParams(amplitude=0.0, offset=offset),
                    leaves={"actuator.delay_steps": delay, "channel.actuator.time_constant_s": tau,
                            "channel.actuator.force_limit_N": 3.0}, max_delay=delay)
    r = tj.simulate(cfg, p)
    traj = r.trajectory
    f_hat, mu = np.asarray(traj.friction_estimate), np.asarray(traj.mu)
    assert np.abs(mu).max() > 3.5  # the saturation is reached (the model's is exercised)
    scale = np.abs(mu).max() + 1.0
    assert np.abs(f_hat[1:] - offset).max() <= 64 * EPS * scale
    # the proposed controller on the same loop is off by mu_c[k - 1] - u(t_k), of order newtons
    cfg_a, p_a = _build("afsmc", ("actuator",), 0.05, gains=tdf.afsmc_gains(tdf.ForceTDEGains()),
                        friction=SinusoidParams(amplitude=0.0, offset=offset),
                        leaves={"actuator.delay_steps": delay, "channel.actuator.time_constant_s": tau,
                                "channel.actuator.force_limit_N": 3.0}, max_delay=delay)
    assert np.abs(np.asarray(tj.simulate(cfg_a, p_a).trajectory.friction_estimate)[1:] - offset).max() > 0.1


# ---------------------------------------------------------------------------------------------
# tau_a = 0 and d = 0: the proposed controller


def test_at_no_lag_and_no_delay_both_steps_are_the_proposed_controllers_bit_for_bit():
    # direct calls over 2000 random samples: the measured force mu_c[k - 1] (what a drive
    # without lag or delay delivers) and the model at tau_hat = 0, d_hat = 0 without saturation
    # hand the proposed controller's step its own mu_prev: mu, F_hat and the weights bit for bit
    afsmc = tj.get_controller("afsmc")
    nominal = tj.PlantParams()
    rng = np.random.default_rng(5)
    n = 2000
    x = [rng.uniform(5, 25, n) * DEG, rng.uniform(-50, 50, n) * DEG, rng.uniform(-200, 200, n), rng.uniform(-5, 5, n),
         rng.uniform(-1, 1, (n, 25))]
    ref = tj.ReferenceSample(20 * DEG, 0.01, -0.2)
    g = tdf.afsmc_gains(tdf.ForceTDEGains())

    def proposed(alpha, rate, accel, mu_prev, theta):
        state = afsmc.init(g, nominal)._replace(theta=tuple(theta), mu_prev=mu_prev)
        new, mu, f_hat = afsmc.step(g, nominal, state, tj.Measurement(0.0, alpha, rate, accel), ref, 1e-5)
        return new.theta, mu, f_hat

    def force(alpha, rate, accel, mu_prev, theta):
        gains = tdf.ForceTDEGains()
        state = tdf.init(gains, nominal)._replace(theta=tuple(theta), mu_prev=mu_prev + 1.0)  # unused
        new, mu, f_hat = tdf.step(gains, nominal, state, tj.Measurement(0.0, alpha, rate, accel, mu_prev), ref, 1e-5)
        return new.theta, mu, f_hat

    def model(alpha, rate, accel, mu_prev, theta):
        gains = tdm.DriveModelGains(drive_time_constant_s=0.0, known_delay_samples=0.0)
        past = tuple(mu_prev + i + 1.0 for i in range(tdm.MAX_DELAY_SAMPLES))  # other commands, unused at d = 0
        state = tdm.init(gains, nominal)._replace(theta=tuple(theta), mu_prev=mu_prev, past=past, drive=mu_prev - 7.0)
        new, mu, f_hat = tdm.step(gains, nominal, state, tj.Measurement(0.0, alpha, rate, accel), ref, 1e-5)
        return new.theta, mu, f_hat

    expected = jax.jit(jax.vmap(proposed))(*x)
    for law in (force, model):
        got = jax.jit(jax.vmap(law))(*x)
        for u, v in zip(jax.tree_util.tree_leaves(expected), jax.tree_util.tree_leaves(got)):
            assert np.array_equal(np.asarray(u), np.asarray(v)), law.__name__


def test_at_no_lag_and_no_delay_rollouts_are_the_proposed_controllers():
    # the same law on the same values through the actuator stage at tau_a = 0, d = 0 (and the
    # model at tau_hat = 0): the angle identical at every sample; mu and F_hat within 8 eps of
    # |mu| (separate XLA programs may contract multiply-adds differently in the copies they
    # record: tests/comparators/test_comparator_delay_aware.py); the metrics to 1e-9 relative
    gains = tdf.ForceTDEGains()
    runs = [tj.simulate(*_build(name, ("actuator",), 0.1, gains=g))
            for name, g in (("afsmc", tdf.afsmc_gains(gains)), ("tde_force", gains),
                            ("tde_drive_model", tdm.DriveModelGains(drive_time_constant_s=0.0)))]
    a = runs[0]
    for b in runs[1:]:
        assert np.array_equal(np.asarray(a.trajectory.alpha), np.asarray(b.trajectory.alpha))
        tol = 8 * EPS * np.abs(np.asarray(a.trajectory.mu)).max()
        for field in ("mu", "friction_estimate"):
            assert np.abs(np.asarray(getattr(a.trajectory, field)) - np.asarray(getattr(b.trajectory, field))).max() <= tol
        for key in a.metrics:
            np.testing.assert_allclose(float(b.metrics[key]), float(a.metrics[key]), rtol=1e-9, atol=1e-12, err_msg=key)


# ---------------------------------------------------------------------------------------------
# the force measurement


def test_force_sensing_stage_samples_delays_adds_its_noise_and_quantises():
    # the force-sensing stage's own period 3 and latency 2 (the tip sensed every sample, 1 late),
    # against the exact force the load cell sees: the drive force of sample k - 2, held at
    # k = 0, 3, 6, ...; then noise of 0.01 N, quantised to 1e-3 N: on the quantum's grid, held
    # between samples, of zero mean and std 0.01 N (the quantisation adds 3e-4 N of its own)
    seen = {}

    def probe_step(gains, nominal, state, meas, ref, period_s):
        return state, 0.5 + 0.0 * meas.alpha + 0.0 * meas.drive_force, meas.drive_force

    law = tj.Controller("probe", "the drive force as its estimate", tdf.ForceTDEGains, tj.identity_prepare,
                        lambda g, n: (), probe_step, requires=("actuator",))
    leaves = {"channel.actuator.time_constant_s": 1e-4, "channel.sensing.latency_samples": 1,
              "channel.force_sensing.period_samples": 3, "channel.force_sensing.latency_samples": 2}
    for name, extra in (("exact", {}), ("noisy", {"channel.force_sensing.noise_std_N": 0.01,
                                                  "channel.force_sensing.quantum_N": 1e-3})):
        cfg, p = _build(law, ("actuator", "sensing", "force_sensing"), 0.01, leaves={**leaves, **extra}, max_latency=2)
        seen[name] = np.asarray(tj.simulate(cfg, p).trajectory.friction_estimate)
    n = len(seen["exact"])
    u = 0.5 * (1 - np.exp(-1e-5 * np.arange(n) / 1e-4))  # the drive's force at sample k under 0.5 N
    sampled = np.array([u[max(3 * (k // 3) - 2, 0)] for k in range(n)])
    assert np.abs(seen["exact"] - sampled).max() <= 1e-12
    noisy = seen["noisy"][:n // 3 * 3]
    assert np.abs(noisy / 1e-3 - np.round(noisy / 1e-3)).max() <= 1e-9  # on the quantum grid (to round-off)
    assert np.array_equal(noisy[1::3], noisy[::3]) and np.array_equal(noisy[2::3], noisy[::3])  # held
    noise = (noisy - seen["exact"][:noisy.size])[::3]  # 334 samples: the std within 15 % (4 standard errors)
    assert abs(noise.mean()) < 4 * 0.01 / math.sqrt(noise.size) and 0.0085 < noise.std() < 0.0115


# ---------------------------------------------------------------------------------------------
# bad input


def test_bad_input_is_one_line_exit_2(tmp_path):
    # each through the sweep command (tabjax sweep): one line on stderr, exit 2, nothing written
    base = {"description": "drive-aware", "controllers": [], "seed": 0,
            "base": {"experiment": "tracking_step", "final_time_s": 0.01},
            "axis": [{"leaf": "friction.amplitude", "values": [1.0]}]}
    out = tmp_path / "out"
    cases = [
        ("tde_drive_model", ["actuator"], "gains.drive_time_constant_s", -1e-3,
         "gains.drive_time_constant_s: must be >= 0"),
        ("tde_force", ["actuator", "force_sensing"], "channel.force_sensing.noise_std_N", -0.1,
         "channel.force_sensing.noise_std_N: must be >= 0"),
        ("tde_force", DROP, "friction.offset", 0.0, "controller tde_force: reads the actuator stage's measurement"),
    ]
    for i, (law, channel, leaf, value, message) in enumerate(cases):
        # a dotted leaf under [base.set] is nested tables, as the TOML key `gains.kp = 1.0` reads
        definition = edit(base, {"controllers": [law], "base.channel": channel, f"base.set.{leaf}": value})
        proc = run_cli(write(tmp_path, definition, f"bad{i}.toml"), "--out", out)
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert message in proc.stderr, proc.stderr
        assert not out.exists()


def test_force_sensing_latency_beyond_its_line_is_refused():
    cfg, p = _build("tde_force", ("actuator", "force_sensing"), 0.01)
    q = tj.set_leaf(p, "channel.force_sensing.latency_samples", 4)
    with pytest.raises(ValueError, match=r"^channel\.force_sensing\.latency_samples .*must be <= LoopConfig\.max_latency_steps"):
        validate_params(q, cfg)
    with pytest.raises(ValueError, match=r"^channel\.force_sensing\.latency_samples: 4 exceeds LoopConfig\.max_latency_steps"):
        tj.rollout(cfg, q)
    assert lines_for(cfg, q).max_latency_steps == 4  # what simulate runs: the line sized from the values


# ---------------------------------------------------------------------------------------------
# the sampled sliding loop through a first-order drive (docs/comparators.md)


def _radius(g, r, d, r_hat=None):
    """Spectral radius of the in-layer loop at g = (a + b / Delta) T / M, tau_a / T = r and a
    computation delay of d samples: the known drive (r_hat None) or a drive model of
    tau_hat / T = r_hat (docs/comparators.md, "The sampled sliding loop through a first-order drive")."""
    g, r = float(g), float(r)  # (a NumPy scalar times a poly1d is an array of its coefficients)
    beta = math.exp(-1.0 / r) if r > 0 else 0.0
    gamma = r * (1.0 - beta) if r > 0 else 0.0
    z, zd = np.poly1d([1.0, 0.0]), np.poly1d([1.0] + [0.0] * d)
    if r_hat is None:
        poly = (z - 1) * (z - beta) * zd + g * (gamma * (1 - beta) + (1 - gamma) * (z - beta))
    else:
        bh = math.exp(-1.0 / r_hat) if r_hat > 0 else 0.0
        poly = ((z - 1) * ((z - beta) * (z - bh) * zd - (1 - bh) * (z - beta) + (1 - beta) * (z - bh))
                + g * (z - bh) * (gamma * (1 - beta) + (1 - gamma) * (z - beta)))
    return np.abs(np.roots(poly.coeffs)).max()


def _critical_g(r, d):
    """The g at which the known-drive loop's spectral radius reaches 1 (bisection on a log grid)."""
    lo, hi = 1e-4, 1e-4
    while _radius(hi, r, d) < 1.0:
        lo, hi = hi, hi * 1.1
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if _radius(mid, r, d) < 1.0 else (lo, mid)
    return lo


def test_drive_loop_bounds_reduce_to_the_delay_bound_and_tend_to_two_over_2d_plus_1():
    # no lag: the delay-aware TDE's z^d (z - 1) + g = 0, bound 2 sin(pi / (2 (2 d + 1))); a slow
    # drive: the bound the docs state, 2 / (2 d + 1), to 0.2 % at tau_a / T = 1000 (beyond, the
    # roots near z = 1 are too close for np.roots to place them against the unit circle); and the
    # model's characteristic equation is the known drive's at tau_hat = tau_a (equal radii)
    for d in range(5):
        assert _critical_g(0.0, d) == pytest.approx(2 * math.sin(math.pi / (2 * (2 * d + 1))), rel=1e-6)
        assert _critical_g(1e3, d) == pytest.approx(2 / (2 * d + 1), rel=2e-3)
    for g, r, d in ((0.227, 50.0, 1), (0.5, 2.0, 2), (0.1, 0.3, 0)):
        assert _radius(g, r, d, r_hat=r) == pytest.approx(_radius(g, r, d), rel=1e-9)


@pytest.mark.slow
def test_predicted_lag_boundary_is_where_the_margins_search_finds_it():
    # tde_force made linear (b = 0: mu = theta^T phi + F_hat + a s, no layer) with a = 0.75 M(20
    # deg) / T: g = 0.75 with the tip held at 20 deg (it starts there, so the inertia is that of
    # 20 deg throughout and only the loop's own modes move it), d = 1 (the shipped [given] of its
    # lag margin), T = 2e-5 s. g lies between the slow-drive bound 2/3 and the no-lag bound 1, so
    # the polynomial puts the instability at one tau_a / T = r* (1.9), beyond which the radius
    # stays above 1 (searched up to 2e-4 s: at larger lags the growth is too slow to break the
    # specification within the 1 s horizon). Unstable, the input oscillates at kilonewtons and the
    # final error breaks the specification. The analysis integrates the drive's exponential
    # exactly; the plant holds each step's starting force, a delay of half a plant step, so the
    # plant step here is T / 40 (measured onsets: 2.9e-5 s at T / 10, 3.5e-5 s at T / 40, against
    # r* T = 3.8e-5 s; near g = 0.75 the bound is flat in r and a 2 % change of g moves r* by 25 %).
    # Bound 15 %: that remaining half step, the search's bracket after two rounds of 12 log points
    # and a 10 % probe lattice
    from tabjax.definitions import _reading as reading
    from tabjax.definitions._margins import DEFINITION, resolve
    from tabjax.studies import margins

    import numpy_reference as nr

    period = 2e-5
    a = 0.75 * nr.inertia(20 * DEG) / period
    rs = np.geomspace(0.1, 100.0, 4000)
    unstable = np.array([_radius(0.75, r, 1) > 1.0 for r in rs])
    r_star = rs[np.argmax(unstable)]
    assert not unstable[0] and unstable[np.argmax(unstable):].all()
    plan = resolve(DEFINITION, quick=True, overrides=reading.parse_set([
        'controllers=["tde_force"]', 'margins=["actuator_time_constant_s"]', 'experiments=["tracking_step"]',
        f"base.set.tde_force.gains.a={a!r}", "base.set.tde_force.gains.b=0.0", "channel.tde_force.final_time_s=1.0",
        "channel.tde_force.plant_step_s=5e-7", f"base.set.tde_force.initial.alpha_rad={20.0 * DEG!r}",
        "limits.actuator_time_constant_s=2e-4", "quick.rounds=2"]))
    found = margins.empirical(plan, progress=False)["tde_force"]["actuator_time_constant_s"]
    assert found["margin"] == pytest.approx(r_star * period, rel=0.15), (found["margin"], r_star * period)
