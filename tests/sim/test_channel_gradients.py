"""Gradients through the input channel (docs/channel.md): jax.grad (reverse mode) and jax.jvp
(forward mode) of smooth metrics of short rollouts with respect to the channel's leaves, against
central finite differences; and the ``tune`` / ``worst`` command lines taking channel leaves end
to end.

The rollouts: the proposed controller on the 20 deg step, 0.3 s (30000 samples) at the paper's
T = plant step = 1e-5 s, float64 (tests/conftest.py), status 0 in every evaluation. The
parameter values are chosen where the loop does not chatter: with a lag of a few control periods
and backlash together (or w >= 0.1 N of play alone) the sliding loop falls into a chattering
cycle (tv_u 1e2..1e3 N) whose tangents grow without bound (|d itae / d w| ~ 1e120 while the
central difference is ~1e-7): no gradient check is meaningful there.

Metrics: ``itae`` (the tracking metric) and ``effort`` = int mu_c^2 dt (the command's energy).
The time-delay estimate cancels the channel within a sample, so a channel leaf moves itae by
only ~1e-8 of itself per unit relative change: its central difference is limited by round-off
(~1e-15 of the summed metric) to ~1e-4 relative at the steps below; the command is what does the
cancelling, so effort moves by 1e-3..1 of itself and checks the same chain of derivatives more
sharply. Both are smooth in the leaves (no |e| kink: e > 0 over the whole 0.3 s).

Tolerance: |derivative - central difference| <= RTOL |derivative|, on the derivative's own scale,
at two steps h and h / 2 per leaf (agreement at both shows the step spans no kink of the
piecewise stages, see docs/channel.md "Gradients"); each leaf's step is stated where it is used.
"""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tabjax as tj
from tabjax.sim._experiments import Settings

from cli_helpers import run_command
from definition_files import AFSMC_SETTINGS, tiny_base, write

SETTINGS = Settings(control_period_s=1e-5, plant_step_s=1e-5)  # afsmc's paper settings: valid, 30000 steps
TF = 0.3
METRICS = ("itae", "effort")
RTOL = 1e-3  # measured worst 2.5e-4 (effort, the binding force limit) at the steps below


def _build(stages, fixed):
    cfg, params = tj.build("tracking_step", "afsmc", SETTINGS, final_time_s=TF, channel=stages)
    for leaf, value in fixed.items():
        params = tj.set_leaf(params, leaf, value)
    return cfg, params


def _metrics(cfg, params, leaves):
    """x (dict leaf -> scalar) -> (the METRICS as one vector, (status, max |mu_c|))."""

    def f(x):
        p = params
        for leaf in leaves:
            p = tj.set_leaf(p, leaf, x[leaf])
        r = tj.rollout(cfg, p)
        return jnp.stack([r.metrics[m] for m in METRICS]), (r.status, r.metrics["max_abs_u"])

    return f


def _start(params, leaves):
    return {leaf: jnp.asarray(float(tj.get_leaf(params, leaf))) for leaf in leaves}


def _at(x0, leaf, value):
    """x0 with ``leaf`` at ``value`` (an array like the others: a Python float would retrace)."""
    return {**x0, leaf: jnp.asarray(value, x0[leaf].dtype)}


def _reverse(stages, fixed, leaves):
    """(values, aux, {leaf: d METRICS / d leaf} by reverse mode, the jitted metrics)."""
    cfg, params = _build(stages, fixed)
    f = _metrics(cfg, params, leaves)
    x0 = _start(params, leaves)
    jac, aux = jax.jit(jax.jacrev(f, has_aux=True))(x0)  # one jax.grad per metric
    plain = jax.jit(f)
    values, _ = plain(x0)
    return np.asarray(values), aux, {leaf: np.asarray(jac[leaf]) for leaf in leaves}, plain, x0


def _assert_matches_central_differences(plain, x0, leaf, derivative, rel_step):
    """Central differences of the metrics in ``leaf`` at steps rel_step |x| and half that."""
    x = float(x0[leaf])
    assert np.all(np.isfinite(derivative)) and np.all(derivative != 0), (leaf, derivative)
    for h in (rel_step * abs(x), 0.5 * rel_step * abs(x)):
        (up, (s_up, _)), (down, (s_down, _)) = plain(_at(x0, leaf, x + h)), plain(_at(x0, leaf, x - h))
        assert int(s_up) == 0 and int(s_down) == 0, (leaf, h)
        fd = (np.asarray(up) - np.asarray(down)) / (2 * h)
        err = np.abs(derivative - fd)
        assert np.all(err <= RTOL * np.abs(derivative)), (leaf, h, dict(zip(METRICS, derivative)), dict(zip(METRICS, fd)))


# ----------------------------------------------------------------------------- actuator

ACTUATOR_LEAVES = ["channel.actuator.time_constant_s", "channel.actuator.force_limit_N"]


@pytest.mark.slow
def test_actuator_lag_and_binding_saturation_match_central_differences():
    # tau = 2e-5 s (two control periods: lag on, the loop stays smooth); u_max = 3 N binds (the
    # command asks up to 4.6 N on this step, and winds up to ~100 N while clipped)
    values, (status, peak), jac, plain, x0 = _reverse(
        ("actuator",), {"channel.actuator.time_constant_s": 2e-5, "channel.actuator.force_limit_N": 3.0},
        ACTUATOR_LEAVES)
    assert int(status) == 0 and float(peak) > 3.0
    # tau: the lag's exact solution exp(-h / tau) is smooth in tau; a 0.3 % step keeps the itae
    # difference (4e-10 to 2e-7 of itae) well above its round-off (~1e-15); 3 % steps see curvature
    _assert_matches_central_differences(plain, x0, "channel.actuator.time_constant_s",
                                        jac["channel.actuator.time_constant_s"], 3e-3)
    # u_max: every sample whose command crosses u_max as it moves is a kink of the metric; a 1 %
    # step (30 mN) spans some (its difference is off by 0.5 %), +-3 mN and +-1.5 mN span none
    _assert_matches_central_differences(plain, x0, "channel.actuator.force_limit_N",
                                        jac["channel.actuator.force_limit_N"], 1e-3)


@pytest.mark.slow
def test_force_limit_that_never_binds_has_zero_gradient():
    # u_max = 20 N: the command peaks at 8 N, so no sample is clipped
    values, (status, peak), jac, plain, x0 = _reverse(
        ("actuator",), {"channel.actuator.time_constant_s": 2e-5, "channel.actuator.force_limit_N": 20.0},
        ACTUATOR_LEAVES)
    assert int(status) == 0 and float(peak) < 20.0
    np.testing.assert_array_equal(jac["channel.actuator.force_limit_N"], np.zeros(len(METRICS)))  # exactly 0
    for h in (1e-2, 1.0):  # and the metrics do not move at all
        np.testing.assert_array_equal(np.asarray(plain(_at(x0, "channel.actuator.force_limit_N", 20.0 + h))[0]), values)
    # the lag alone (no saturation): the same check as above
    _assert_matches_central_differences(plain, x0, "channel.actuator.time_constant_s",
                                        jac["channel.actuator.time_constant_s"], 3e-3)


# ----------------------------------------------------------------------------- sheath, transmission

@pytest.mark.slow
def test_capstan_gain_matches_central_differences():
    # mu_s = 0.1, Theta = pi (the defaults): exp(-mu_s Theta sigma) is smooth in both, and sigma's
    # turn (tanh(alpha_dot / v_eps)) does not move with them; a 1 % step keeps the round-off at ~5e-6
    leaves = ["channel.sheath.friction_coefficient", "channel.sheath.wrap_rad"]
    values, (status, _), jac, plain, x0 = _reverse(("capstan",), {}, leaves)
    assert int(status) == 0
    for leaf in leaves:
        _assert_matches_central_differences(plain, x0, leaf, jac[leaf], 1e-2)
    # with a constant wrap the gain depends on mu_s Theta only: mu_s d/d mu_s = Theta d/d Theta
    np.testing.assert_allclose(float(x0[leaves[0]]) * jac[leaves[0]], float(x0[leaves[1]]) * jac[leaves[1]], rtol=1e-9)


@pytest.mark.slow
def test_play_half_width_matches_central_differences_away_from_kinks():
    # w = 0.02 N: every sample at which the band switches between held and pushed as w moves is a
    # kink. At w = 0.05 N one lies 0.1 % to 0.3 % away (steps of 0.3 % to 3 % are 1 % to 5 % off);
    # around 0.02 N differences from 3 % down to 0.3 % agree with the derivative to <= 5e-5, so a
    # 1 % step (0.2 mN) and its half see the branch taken at w
    values, (status, _), jac, plain, x0 = _reverse(("play",), {"channel.transmission.half_width_N": 0.02},
                                                   ["channel.transmission.half_width_N"])
    assert int(status) == 0
    _assert_matches_central_differences(plain, x0, "channel.transmission.half_width_N",
                                        jac["channel.transmission.half_width_N"], 1e-2)


@pytest.mark.slow
def test_backlash_like_hysteresis_matches_central_differences():
    # a_h = 10 /N, c_h = 1, b_h = 0.7 (c_h > b_h > 0): the closed form is smooth in all three on
    # each monotone step. Steps of 0.3 %: at 3 % the curvature in c_h shows (2e-3 off), at 0.01 %
    # the round-off (4e-4)
    leaves = ["channel.transmission.a_h", "channel.transmission.c_h", "channel.transmission.b_h"]
    values, (status, _), jac, plain, x0 = _reverse(("backlash_like",), {"channel.transmission.b_h": 0.7}, leaves)
    assert int(status) == 0
    for leaf in leaves:
        _assert_matches_central_differences(plain, x0, leaf, jac[leaf], 3e-3)


@pytest.mark.slow
def test_bouc_wen_matches_central_differences_by_forward_mode():
    # forward mode: compiling the reverse-mode program of the eight-step RK4 along the input's
    # path took XLA 9 min (553 s) on the 2-core test machine, the forward one 25 s. A = 1: smooth, a 1 % step;
    # beta = 2.5: a 3 % step sees the curvature (3e-4 to 7e-4 off), 0.3 % none
    leaves = ["channel.transmission.A", "channel.transmission.beta"]
    cfg, params = _build(("bouc_wen",), {})
    f = _metrics(cfg, params, leaves)
    x0 = _start(params, leaves)
    jac, (status, _) = jax.jit(jax.jacfwd(f, has_aux=True))(x0)
    assert int(status) == 0
    plain = jax.jit(f)
    _assert_matches_central_differences(plain, x0, "channel.transmission.A", np.asarray(jac["channel.transmission.A"]), 1e-2)
    _assert_matches_central_differences(plain, x0, "channel.transmission.beta", np.asarray(jac["channel.transmission.beta"]), 3e-3)


@pytest.mark.slow
def test_directional_derivative_through_the_whole_force_path_by_jvp():
    # actuator (lag tau = 5e-6 s, u_max = 20 N: not binding) -> gain -> capstan -> play (w = 0.05 N):
    # the chain rule through every stage at once, along one direction of relative changes
    leaves = ["channel.actuator.time_constant_s", "channel.sheath.friction_coefficient", "channel.sheath.wrap_rad",
              "channel.transmission.half_width_N"]
    cfg, params = _build(("actuator", "capstan", "play"), {"channel.actuator.time_constant_s": 5e-6,
                                                           "channel.actuator.force_limit_N": 20.0,
                                                           "channel.transmission.half_width_N": 0.05})
    f = _metrics(cfg, params, leaves)
    x0 = _start(params, leaves)
    weights = {leaf: w for leaf, w in zip(leaves, (1.0, -0.5, 0.7, 0.3))}

    def along(s):
        return f({leaf: x0[leaf] * (1.0 + weights[leaf] * s) for leaf in leaves})

    values, derivative, (status, _) = jax.jit(lambda s: jax.jvp(along, (s,), (jnp.ones_like(s),), has_aux=True))(
        jnp.asarray(0.0))
    assert int(status) == 0
    derivative = np.asarray(derivative)
    plain = jax.jit(along)
    assert np.all(np.isfinite(derivative)) and np.all(derivative != 0)
    # steps of 0.3 % and 0.15 % in s: measured within ~1e-4 (1 % steps too; at w = 0.02 N instead
    # a kink of the play lies 0.03 % to 0.1 % away along this direction, and they are 7e-4 off)
    for h in (3e-3, 1.5e-3):
        (up, (s_up, _)), (down, (s_down, _)) = plain(jnp.asarray(h)), plain(jnp.asarray(-h))
        assert int(s_up) == 0 and int(s_down) == 0
        fd = (np.asarray(up) - np.asarray(down)) / (2 * h)
        assert np.all(np.abs(derivative - fd) <= RTOL * np.abs(derivative)), (h, derivative, fd)


# ----------------------------------------------------------------------------- the command lines

TUNE = {
    "description": "refine a and b over a drawn actuator lag, through play (test)", "controller": "afsmc", "seed": 2,
    "base": tiny_base(0.3, channel=["actuator", "play"], settings=AFSMC_SETTINGS,
                      set={"channel.transmission.half_width_N": 0.02}),
    "train": {"count": 3, "axis": [{"leaf": "channel.actuator.time_constant_s", "uniform": [1e-6, 1e-5]}]},
    "heldout": {"count": 3, "seed": 9},
    "objective": {"metric": "itae", "cvar_weight": 0.5, "cvar_level": 0.6, "overshoot_weight": 0.0,
                  "invalid_weight": 10.0},
    "params": {"tune": ["gains.a", "gains.b"]},
    "optimizer": {"steps": 2, "learning_rate": 0.05},
    "quick": {"final_time_s": 0.2, "train_count": 2, "heldout_count": 2, "steps": 1},
}

WORST = {
    "description": "worst ITAE over the actuator lag and the backlash (test)", "controllers": ["afsmc"], "seed": 3,
    "base": tiny_base(0.3, channel=["actuator", "play"], settings=AFSMC_SETTINGS,
                      set={"channel.actuator.time_constant_s": 5e-6, "channel.transmission.half_width_N": 0.02}),
    "objective": {"metric": "itae"},
    "axis": [{"leaf": "channel.actuator.time_constant_s", "uniform": [1e-6, 1e-5]},
             {"leaf": "channel.transmission.half_width_N", "uniform": [0.0, 0.04]}],
    "search": {"starts": 2, "steps": 2, "learning_rate": 0.1},
    "sensitivity": {"count": 2, "metrics": ["itae"]},
    "quick": {"final_time_s": 0.2, "starts": 1, "steps": 1, "count": 1},
}
BOUNDS = {"channel.actuator.time_constant_s": (1e-6, 1e-5), "channel.transmission.half_width_N": (0.0, 0.04)}


def _cli(command, path, out):
    return run_command(command, path, "--quick", "--out", out)


@pytest.fixture(scope="module")
def tune_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("tune_channel")
    path = write(d, TUNE, "tune_channel.toml")
    out = d / "out"
    return _cli("tune", path, out), out


@pytest.mark.slow
def test_tune_cli_trains_over_a_channel_leaf(tune_run):
    proc, out = tune_run
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("gains.json", "history.csv", "report.md", "loss_curve.png", "response.png"):
        assert (out / name).stat().st_size > 0, name
    gains = json.loads((out / "gains.json").read_text())
    assert set(gains["refined"]) == {"gains.a", "gains.b"}
    assert all(np.isfinite(v) for v in gains["refined"].values())
    rows = (out / "history.csv").read_text().splitlines()
    assert rows[0].split(",")[:3] == ["step", "loss", "grad_norm"] and len(rows) == 3  # quick: 1 step
    assert all(np.isfinite(float(r.split(",")[2])) and float(r.split(",")[2]) > 0 for r in rows[1:])
    # the held-out members differ only in the drawn lag: the leaf reached the rollouts if and
    # only if their metrics differ (identical members would give a spread of exactly 0)
    held = gains["heldout"]["initial"]
    assert held["ok"] == held["count"] == 2
    assert held["metrics"]["itae"]["std"] > 0 and held["metrics"]["tv_u"]["std"] > 0


@pytest.mark.slow
def test_tune_outputs_name_the_drawn_channel_leaf(tune_run):
    proc, out = tune_run
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = "".join((out / name).read_text() for name in ("gains.json", "history.csv", "report.md"))
    assert "channel.actuator.time_constant_s" in text


@pytest.mark.slow
def test_worst_cli_searches_and_ranks_channel_leaves(tmp_path):
    path = write(tmp_path, WORST, "worst_channel.toml")
    out = tmp_path / "out"
    proc = _cli("worst", path, out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads((out / "worst.json").read_text())
    assert [ax["column"] for ax in data["set"]["axes"]] == list(BOUNDS)
    (c,) = data["controllers"]
    assert c["controller"] == "afsmc" and c["nominal"]["status"] == 0
    assert c["nominal"]["coordinates"] == pytest.approx({"channel.actuator.time_constant_s": 5e-6,
                                                         "channel.transmission.half_width_N": 0.02}, rel=1e-12)
    worst = c["search"]["worst"]
    assert worst["status"] == 0 and worst["metrics"]["itae"] >= c["nominal"]["metrics"]["itae"]
    for leaf, (lo, hi) in BOUNDS.items():  # the member found lies in the declared set
        assert lo - 1e-15 <= worst["coordinates"][leaf] <= hi + 1e-15, leaf
    rows = (out / "sensitivities.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert header[:4] == ["controller", "metric", "parameter", "rank"]
    by_leaf = {r.split(",")[2]: dict(zip(header, r.split(","))) for r in rows[1:]}
    assert set(by_leaf) == set(BOUNDS)
    for leaf, row in by_leaf.items():
        g = float(row["gradient_at_nominal"])
        assert np.isfinite(g) and g != 0.0, (leaf, row)
    report = (out / "report.md").read_text()
    assert all(f"`{leaf}`" in report for leaf in BOUNDS)
