"""Gain refinement: gradients against finite differences, descent, held-out improvement, resume,
and finite gradients when training members diverge."""
import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from tabjax.studies import tune

from definition_files import AFSMC_SETTINGS, DROP, edit, tiny_base
from sweep_helpers import ROOT, write
from cli_helpers import run_command

SMALL = {
    "description": "small smooth tuning problem", "controller": "afsmc", "seed": 2,
    "base": tiny_base(0.3, settings=AFSMC_SETTINGS),
    "train": {"count": 3, "axis": [{"leaf": "friction.amplitude", "uniform": [0.0, 2.0]},
                                   {"leaf": "plant.m", "relative": True, "uniform": [0.8, 1.3]}]},
    "heldout": {"count": 8, "seed": 9},
    "objective": {"metric": "itae", "cvar_weight": 0.5, "cvar_level": 0.6, "overshoot_weight": 1.0,
                  "chattering_weight": 1e-3, "effort_weight": 1e-3, "invalid_weight": 10.0},
    "params": {"tune": ["gains.a", "gains.b", "gains.c", "gains.L", "gains.boundary_layer"], "fuzzy": False},
    "optimizer": {"steps": 3, "learning_rate": 0.05},
}


def small(tmp_path, controller="afsmc", tune_leaves=SMALL["params"]["tune"], fuzzy=False, tf=0.3, m_lo=0.8,
          overshoot=1.0, name="small.toml"):
    definition = edit(SMALL, {"controller": controller, "base.final_time_s": tf, "train.axis.1.uniform": [m_lo, 1.3],
                              "objective.overshoot_weight": overshoot, "params.tune": list(tune_leaves),
                              "params.fuzzy": fuzzy})
    if controller != "afsmc":  # the sampling settings are the AFSMC's
        definition = edit(definition, {"base.settings": DROP})
    return write(tmp_path, definition, name)


def _fd_check(problem, rel_tol):
    """The tuner's own value_and_grad (its gradient mode) against central differences of the loss."""
    loss = jax.jit(lambda th: tune.make_loss(problem)(th)[0])
    theta = {k: np.asarray(v, float) for k, v in tune.initial_theta(problem).items()}
    (value, _), g = jax.jit(tune.value_and_grad(problem))(theta)
    assert abs(float(value) - float(loss(theta))) <= 1e-9 * abs(float(value))
    for leaf, value in theta.items():
        flat = np.atleast_1d(value)
        for i in range(flat.size):
            eps = 1e-5 * max(1.0, abs(flat[i]))
            plus, minus = [dict(theta) for _ in range(2)]
            for d, sign in ((plus, 1), (minus, -1)):
                arr = np.array(flat, copy=True)
                arr[i] += sign * eps
                d[leaf] = arr.reshape(np.shape(value))
            fd = (float(loss(plus)) - float(loss(minus))) / (2 * eps)
            analytic = float(np.atleast_1d(np.asarray(g[leaf]))[i])
            assert np.isfinite(analytic)
            assert abs(analytic - fd) <= rel_tol * max(abs(fd), 1e-6), (leaf, i, analytic, fd)


@pytest.mark.slow
def test_gradient_matches_central_differences_for_every_afsmc_gain(tmp_path):
    problem = tune.resolve(str(small(tmp_path)))
    assert problem.optimizer["gradient"] == "forward" and problem.cfg.checkpoint_every == 0  # auto: 5 scalars
    _fd_check(problem, rel_tol=1e-4)


@pytest.mark.slow
def test_gradient_matches_central_differences_for_the_fuzzy_sets(tmp_path):
    path = str(small(tmp_path, tune_leaves=["gains.a"], fuzzy=True))
    assert tune.resolve(path).optimizer["gradient"] == "forward"  # auto: 13 scalars
    # reverse mode through jax.checkpoint against the same differences
    problem = tune.resolve(path, overrides=[("optimizer.gradient", "reverse")])
    assert len(problem.leaves) == 5 and problem.optimizer["tuned_scalars"] == 13
    assert problem.cfg.checkpoint_every > 0
    _fd_check(problem, rel_tol=1e-4)


@pytest.mark.slow
def test_gradient_matches_central_differences_for_a_comparator(tmp_path):
    problem = tune.resolve(str(small(tmp_path, controller="pid", tune_leaves=["gains.kp", "gains.ki", "gains.kd"])))
    _fd_check(problem, rel_tol=1e-4)


@pytest.mark.slow
def test_forward_and_reverse_mode_give_the_same_value_and_gradient(tmp_path):
    path = str(small(tmp_path))
    out = {}
    for mode in ("forward", "reverse"):
        problem = tune.resolve(path, overrides=[("optimizer.gradient", mode)])
        assert problem.optimizer["gradient"] == mode
        out[mode] = jax.jit(tune.value_and_grad(problem))(tune.initial_theta(problem))
    (v_f, aux_f), g_f = out["forward"]
    (v_r, aux_r), g_r = out["reverse"]
    np.testing.assert_allclose(float(v_f), float(v_r), rtol=1e-10)
    np.testing.assert_array_equal(np.asarray(aux_f["status"]), np.asarray(aux_r["status"]))
    assert set(g_f) == set(g_r)
    for leaf in g_f:
        np.testing.assert_allclose(np.asarray(g_f[leaf]), np.asarray(g_r[leaf]), rtol=1e-8, err_msg=leaf)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_gradients_are_finite_when_training_members_diverge(tmp_path, mode):
    # true mass down to 0.2 x nominal: the time-delay estimate is unstable (needs m / m_nom > 1/2)
    problem = tune.resolve(str(small(tmp_path, m_lo=0.2, tf=0.3)), overrides=[("optimizer.gradient", mode)])
    (value, aux), grads = jax.jit(tune.value_and_grad(problem))(tune.initial_theta(problem))
    status = np.asarray(aux["status"])
    assert (status != 0).any() and (status == 0).any(), status
    assert np.isfinite(float(value))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads.values()), grads


@pytest.mark.slow
def test_loss_decreases_and_refined_gains_beat_the_initial_on_heldout(tmp_path):
    problem = tune.resolve("afsmc", quick=True, steps=4)
    result = tune.run(problem, tmp_path / "out", progress=False)
    losses = [row["loss"] for row in result["history"]]
    assert losses[-1] < losses[0]
    assert result["heldout"]["refined"]["objective"] < result["heldout"]["initial"]["objective"]
    out = tmp_path / "out"
    for name in ("gains.json", "history.csv", "report.md", "loss_curve.png", "response.png"):
        assert (out / name).stat().st_size > 0
    header = (out / "history.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["step", "loss", "grad_norm"] and "gains.boundary_layer" in header
    gains = json.loads((out / "gains.json").read_text())
    assert set(gains["initial"]) == set(problem.leaves) and "random_search" in gains
    assert "peak memory" in (out / "report.md").read_text()
    assert not (out / tune.STATE_FILE).exists()


def _cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "tabjax.tune", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


@pytest.mark.slow
def test_resume_gives_the_same_final_parameters(tmp_path):
    ref = run_command("tune", "afsmc", "--quick", "--steps", "6", "--out", tmp_path / "ref")
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "killed"
    proc = _cli("afsmc", "--quick", "--steps", "6", "--out", out)
    state = out / tune.STATE_FILE
    deadline = time.time() + 300
    while time.time() < deadline:
        if state.exists() and int(np.load(state)["step"]) >= 2:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    stopped_at = int(np.load(state)["step"])
    assert 2 <= stopped_at < 6 and not (out / "gains.json").exists()
    resumed = run_command("tune", "afsmc", "--quick", "--steps", "6", "--out", out, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    a = json.loads((tmp_path / "ref" / "gains.json").read_text())
    b = json.loads((out / "gains.json").read_text())
    assert a["refined"] == b["refined"]
    assert (tmp_path / "ref" / "history.csv").read_text() == (out / "history.csv").read_text()


@pytest.mark.slow
def test_cli_bad_input(tmp_path):
    for args, message in [(["no_such"], "unknown tuning problem"), (["afsmc", "--steps", "0"], "--steps"),
                          (["afsmc", "--lr", "-1"], "--lr"), (["afsmc", "--set", "objective.metric=\"foo\""], "objective.metric"),
                          (["afsmc", "--set", "optimizer.gradient=\"sideways\""], "optimizer.gradient")]:
        proc = run_command("tune", *args, "--out", tmp_path / "o")
        err = proc.stderr
        assert proc.returncode == 2 and message in err and err.count("\n") == 1, err
        assert not (tmp_path / "o").exists()
    assert "afsmc" in run_command("tune", "--list").stdout


def test_the_draws_size_the_delay_and_latency_lines(tmp_path):
    """A training or held-out axis over the computation delay or the sensing latency gets a line
    as long as its largest draw (a shorter one would clamp the delay), as a sweep's axes do."""
    from tabjax.definitions import _tune as tune_defs

    definition = {
        "description": "delays in the draws", "controller": "afsmc",
        "base": {"experiment": "tracking_step", "final_time_s": 0.1, "channel": ["sensing"]},
        "train": {"count": 4, "axis": [{"leaf": "actuator.delay_steps", "choice": [0, 3]}]},
        "heldout": {"count": 6, "seed": 5, "axis": [{"leaf": "channel.sensing.latency_samples", "choice": [0, 7]}]},
        "params": {"tune": ["gains.a"]},
    }
    path = write(tmp_path, definition, "delays.toml")
    problem = tune_defs.resolve(str(path))
    delays = np.concatenate([v for leaf, v in problem.train if leaf == "actuator.delay_steps"])
    latencies = np.concatenate([v for leaf, v in problem.heldout if leaf == "channel.sensing.latency_samples"])
    assert problem.cfg.max_delay_steps == int(delays.max()) == 3
    assert problem.cfg.max_latency_steps == int(latencies.max()) == 7
