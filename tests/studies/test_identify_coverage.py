"""tabjax identify's intervals over many noise seeds, its peer, and its identifiability flag.

- Coverage: closed-loop logs of the NumPy reference (tests/numpy_identify_reference.py, nothing
  of tabjax) with known mass, Stribeck levels, drive lag, delay and play, one per noise seed; each
  fitted leaf's 95 % interval must cover the truth in 90-99 % of the seeds, and the profiled
  delay must be the truth in every seed.
- A peer: scipy.optimize.least_squares fits the same residual by finite differences from the
  same start; the two optima agree to 1e-3 relative; both wall times are printed.
- A log with no motion reversal (a slow monotone ramp) cannot tell play from Coulomb friction:
  the pair is flagged, not reported as a confident value.
"""
import dataclasses
import sys
import time

import numpy as np
import pytest

from tests.extras import require

require("optimistix")

from tests.numpy_identify_reference import TRUTH, closed_loop_logs  # noqa: E402

LEAVES = ("plant.m", "channel.actuator.time_constant_s", "friction.coulomb_N", "friction.static_N",
          "channel.transmission.half_width_N")
TRUE = np.array([TRUTH["m"], TRUTH["tau"], TRUTH["coulomb"], TRUTH["static"], TRUTH["w"]])
INITIAL = np.array([0.01, 2e-3, 0.04, 0.1, 0.01])
SUBSTEPS = 5    # plant steps per period of the logs and of the fit (2e-4 s; the CLI's default is 1e-4 s)
STARTS = 2      # starts at every delay (the CLI's default is 4)
SEGMENT = 125   # samples: 0.125 s (shorter segments converge from farther; the CLI default is 0.25 s)


def _problem(log, row=0, delays=(0, 1, 2, 3), segment=250, plant_step_s=1e-4, channel=("actuator", "play")):
    import jax

    jax.config.update("jax_enable_x64", True)
    import tabjax as tj
    from tabjax.studies import _identify_fit as fit

    exp = dataclasses.replace(tj.EXPERIMENTS["tracking_step"], friction="stribeck", friction_params=None)
    cfg, p = tj.build(exp, "afsmc", settings=tj.Settings(control_period_s=1e-3, plant_step_s=plant_step_s),
                      channel=channel, final_time_s=1.0)
    for leaf, v in (("friction.stribeck_velocity_rad_s", TRUTH["v_s"]), ("friction.viscous_N_s_rad", TRUTH["viscous"]),
                    ("friction.smoothing_velocity_rad_s", TRUTH["v_eps"]), ("friction.static_N", TRUTH["static"])):
        p = tj.set_leaf(p, leaf, v)
    cfg = dataclasses.replace(cfg, max_delay_steps=0)
    return fit.Problem(cfg, p, LEAVES, (True,) * 5, INITIAL, INITIAL / 4, INITIAL * 4, delays,
                       log["command_N"][row], log["angle_deg"][row], 1e-3, segment)


@pytest.mark.slow
def test_intervals_cover_the_truth_over_noise_seeds():
    from tabjax.studies import _identify_fit as fit
    from tabjax.studies import _identify_run as run

    seeds = list(range(100, 160))
    log = closed_loop_logs(seeds, duration_s=2.0, substeps=SUBSTEPS)
    problem = _problem(log, segment=SEGMENT, plant_step_s=1e-3 / SUBSTEPS)
    logs = [dataclasses.replace(problem, command=log["command_N"][i], angle_deg=log["angle_deg"][i])
            for i in range(len(seeds))]
    start = time.perf_counter()
    # the command's own search (tabjax.studies._identify_run.search): STARTS starts at every delay,
    # then every delay again from each log's best, all logs side by side
    found = run.search(fit.make_solver(problem), problem, log["angle_deg"], log["command_N"],
                       np.stack([fit.initial_starts(each) for each in logs]),
                       np.stack([run.start_points(problem, STARTS, seed=s) for s in seeds]))
    jac = fit.jacobian_fn(problem)
    covered = np.zeros((len(seeds), len(LEAVES)), bool)
    found_delays = []
    for i, each in enumerate(logs):
        delay = int(found["delay"][i])
        found_delays.append(delay)
        cov = fit.covariance(each, found["z"][i], delay, fn=jac)
        result = {"z": found["z"][i], "covariance": cov, "delay": delay}
        table = run.summary(dataclasses.replace(each, delays=(delay,)), result)
        covered[i] = [table[leaf]["ci95"][0] <= t <= table[leaf]["ci95"][1] for leaf, t in zip(LEAVES, TRUE)]
    rate = covered.mean(axis=0)
    print("cost of each seed's best fit (sum of squares):", np.round(found["cost"], 3).tolist(), file=sys.stderr)
    print("seeds not covered per leaf:", {leaf: [seeds[i] for i in np.flatnonzero(~covered[:, k])]
                                          for k, leaf in enumerate(LEAVES)}, file=sys.stderr)
    print(f"\ncoverage over {len(seeds)} seeds ({time.perf_counter() - start:.0f} s):",
          dict(zip(LEAVES, rate.round(3))), file=sys.stderr)
    print("delays found:", found_delays, file=sys.stderr)
    assert found_delays == [TRUTH["delay"]] * len(seeds)
    assert np.all((rate >= 0.90) & (rate <= 0.99)), dict(zip(LEAVES, rate))


@pytest.mark.slow
def test_scipy_least_squares_agrees():
    """The same residual fitted by scipy.optimize.least_squares with finite differences (no
    JAX derivative) from the same start: the same optimum to 1e-3 relative."""
    import jax
    import jax.numpy as jnp
    from scipy.optimize import least_squares

    from tabjax.studies import _identify_fit as fit

    log = closed_loop_logs([5], duration_s=1.5)
    problem = _problem(log, delays=(2,))
    z0 = np.concatenate([fit.to_z(problem, INITIAL), fit.initial_starts(problem)])
    solver = fit.make_solver(problem)
    solver(z0[None], np.array([2]), problem.angle_deg[None])     # compiled before timing
    start = time.perf_counter()
    z, cost, _, ok = solver(z0[None], np.array([2]), problem.angle_deg[None])
    ours = time.perf_counter() - start
    residual = jax.jit(fit.residual_fn(problem).plain)
    args = fit.data_args(problem, 2)
    f = lambda x: np.asarray(residual(jnp.asarray(x), args))
    f(z0)
    start = time.perf_counter()
    peer = least_squares(f, z0, method="trf", jac="2-point", x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    theirs = time.perf_counter() - start
    theta_ours = np.asarray(fit.to_theta(problem, z[0][:5]))
    theta_peer = np.asarray(fit.to_theta(problem, peer.x[:5]))
    print(f"\noptimistix LM: {ours:.2f} s, cost {cost[0]:.6g}; scipy least_squares (finite differences): {theirs:.2f} s, "
          f"cost {2 * peer.cost:.6g}", file=sys.stderr)
    assert bool(ok[0])
    np.testing.assert_allclose(theta_ours, theta_peer, rtol=1e-3)


@pytest.mark.slow
def test_a_log_without_motion_reversal_flags_play():
    """A slow monotone ramp never reverses the motion: the play's width and the Coulomb level
    then shift the force alike, and the report names the pair instead of a confident value."""
    from tabjax.studies import _identify_run as run

    log = closed_loop_logs([9], duration_s=3.0, reversals=False)
    problem = dataclasses.replace(_problem(log, delays=(2,)), leaves=("plant.m", "friction.coulomb_N",
                                  "channel.transmission.half_width_N"), log_space=(True,) * 3,
                                  initial=np.array([0.01, 0.04, 0.01]), lower=np.array([0.0025, 0.01, 0.0025]),
                                  upper=np.array([0.04, 0.16, 0.04]))
    result = run.run(problem, starts=1)
    named = [set(f["leaves"]) for f in result["flags"]]
    print("\nflags without reversal:", result["flags"], file=sys.stderr)
    play = "channel.transmission.half_width_N"
    assert {"friction.coulomb_N", play} in named or not result["leaves"][play]["identifiable"]


@pytest.mark.slow
def test_a_sheath_between_the_drive_and_the_play_is_identified():
    """The capstan's friction coefficient fitted with the drive, the mass, the Coulomb level and
    the play behind it, on a 2 s log of the NumPy loop with a sheath (mu_s = 0.1 over a wrap of
    pi): the residual is the noise's, each value within 5 % of the truth, and at most one of the
    five 95 % intervals misses it. The memory of the play behind the capstan is fitted per
    segment (it reads the tip's rate; from the log's rate alone the fit is biased beyond its
    intervals)."""
    from tabjax.studies import _identify_run as run

    log = closed_loop_logs([7], duration_s=2.0, truth={"mu_s": 0.1}, substeps=SUBSTEPS)
    leaves = ("plant.m", "channel.actuator.time_constant_s", "channel.sheath.friction_coefficient",
              "friction.coulomb_N", "channel.transmission.half_width_N")
    true = np.array([TRUTH["m"], TRUTH["tau"], 0.1, TRUTH["coulomb"], TRUTH["w"]])
    initial = np.array([0.01, 2e-3, 0.05, 0.04, 0.01])
    problem = dataclasses.replace(_problem(log, delays=(2,), segment=SEGMENT, plant_step_s=1e-3 / SUBSTEPS,
                                           channel=("actuator", "capstan", "play")),
                                  leaves=leaves, initial=initial, lower=initial / 4, upper=initial * 4)
    assert problem.start_width == 3          # angle, rate and the play's memory
    result = run.run(problem, starts=4)
    values = np.array([result["leaves"][leaf]["value"] for leaf in leaves])
    covered = [result["leaves"][leaf]["ci95"][0] <= t <= result["leaves"][leaf]["ci95"][1] for leaf, t in zip(leaves, true)]
    print("\nsheath fit:", dict(zip(leaves, values.round(6))), "covered:", covered,
          "rms", result["covariance"]["residual_rms_deg"], file=sys.stderr)
    assert abs(result["covariance"]["residual_rms_deg"] / 0.02 - 1) < 0.1
    np.testing.assert_allclose(values, true, rtol=0.05)
    assert sum(covered) >= len(leaves) - 1
