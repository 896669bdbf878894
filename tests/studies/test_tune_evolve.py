"""Derivative-free tuning (CMA-ES, OpenAI-ES from evosax) and the gradient diagnostics that decide
``method = "auto"``: the tangent growth rate against loops whose exponent is known (the sliding
loop's e^{-ct}, chattering maps), the population batch against the per-member loss, the defaults
in the first generation, resume after kill -9, every member failing, bad input."""
import json
import math
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tabjax.studies import tune, _tune_diagnostics as tune_diagnostics, _tune_evolve as tune_evolve

from definition_files import edit, tiny_base
from sweep_helpers import ROOT, write
from cli_helpers import run_command

pytest.importorskip("evosax")

STABLE = {
    "description": "the sliding loop at its defaults", "controller": "afsmc", "seed": 2,
    "base": tiny_base(2.0),
    "train": {"count": 2, "axis": [{"leaf": "friction.amplitude", "uniform": [0.0, 2.0]},
                                   {"leaf": "plant.m", "relative": True, "uniform": [0.9, 1.1]}]},
    "heldout": {"count": 4, "seed": 9},
    "params": {"tune": ["gains.a", "gains.c", "gains.boundary_layer"]},
    "optimizer": {"method": "cmaes", "population": 4, "generations": 2, "step_size": 0.5},
}


def stable(tmp_path, tf=2.0, count=2, m_lo=0.9, m_hi=1.1, method="cmaes", population=4, generations=2,
           step_size=0.5, name="stable.toml", changes=None):
    definition = edit(STABLE, {"base.final_time_s": tf, "train.count": count, "train.axis.1.uniform": [m_lo, m_hi],
                               "optimizer.method": method, "optimizer.population": population,
                               "optimizer.generations": generations, "optimizer.step_size": step_size,
                               **(changes or {})})
    return str(write(tmp_path, definition, name))


def test_the_tangent_of_the_sliding_loop_decays_at_minus_c(tmp_path):
    """On the sliding surface e decays as e^{-ct} (tests/model/test_analytic.py), so a perturbation of the
    initial angle does too: the loop's exponent is -c = -2 1/s."""
    problem = tune.resolve(stable(tmp_path, tf=0.5, count=1))
    t, norms, status = tune_diagnostics.tangent_program(problem)(tune.initial_theta(problem))
    assert np.all(np.asarray(status) == 0)
    lam = tune_diagnostics.exponents(t, norms, status)
    c = float(problem.params.gains.c)
    assert np.all(np.abs(lam - (-c)) <= 0.1 * c), lam
    diag = tune_diagnostics.summary(np.ones((3, 2)), t, norms, status)
    assert tune_diagnostics.decide(problem, diag)[0] == "adam"
    strict = tune.resolve(stable(tmp_path), overrides=[("optimizer.auto_max_exponent", -2.5)])
    method, reason = tune_diagnostics.decide(strict, diag)
    assert method == "cmaes" and "-2.5" in reason and f"{diag['exponent_max']:.4g}" in reason


@pytest.mark.parametrize("kind", ["growing", "switching"])
def test_the_growth_rate_of_chattering_maps(kind):
    """Two sampled loops chattering at the Nyquist frequency, tangent by jax.jvp through the scan:
    s <- (1 - g) s with g = 2.5 (the sampled high-gain loop: pole -1.5, exponent ln 1.5 / T; it
    overflows float64 at about step 1750, and is measured up to there), and s <- s / 2 - 0.1 sign(s)
    (a switching law: the state chatters about 0, its tangent contracts as 2^-k: ln 0.5 / T)."""
    T, n = 1e-3, 3000
    step = {"growing": lambda s: (1 - 2.5) * s, "switching": lambda s: 0.5 * s - 0.1 * jnp.sign(s)}[kind]
    known = {"growing": math.log(1.5) / T, "switching": math.log(0.5) / T}[kind]

    def trajectory(s0):
        return jax.lax.scan(lambda s, _: (step(s), step(s)), s0, None, length=n)[1]

    with jax.enable_x64(True):
        states, tangent = jax.jvp(trajectory, (jnp.float64(0.3),), (jnp.float64(1.0),))
        states, tangent = np.asarray(states), np.asarray(tangent)
    if kind == "switching":
        assert np.all(np.abs(states[-100:]) < 0.2) and np.all(np.sign(states[-100:-1]) != np.sign(states[-99:]))
    else:
        assert not np.all(np.isfinite(tangent))  # the overflow is part of the test
    rate = tune_diagnostics.growth_rate(T * np.arange(1, n + 1), np.abs(tangent))
    assert abs(rate - known) <= 0.1 * abs(known), (rate, known)


@pytest.mark.parametrize("fuzzy", [False, True])
def test_a_generation_is_one_batch_of_the_members_losses(tmp_path, fuzzy):
    """Member k's fitness is the training loss Adam minimises at its gains (the per-member path of
    tabjax.studies.tune.make_loss), with z = 0 the definition's gains; with the fuzzy sets too
    (their centres searched in units of their spread)."""
    path = stable(tmp_path, tf=0.1, count=3)
    if fuzzy:
        path = stable(tmp_path, tf=0.1, count=3, name="fuzzy.toml",
                      changes={"params.tune": ["gains.a"], "params.fuzzy": True})
    problem = tune.resolve(path)
    theta0, scale, unflatten = tune_evolve.coordinates(problem)
    z = 0.3 * np.random.default_rng(1).standard_normal((4, theta0.size))
    z[0] = 0.0
    loss, failed, ok = (np.asarray(x) for x in tune_evolve.population_program(problem, 4)(z))
    single = jax.jit(lambda th: tune.make_loss(problem)(th)[0])
    for k in range(4):
        theta = {leaf: np.asarray(v) for leaf, v in unflatten(theta0 + scale * z[k]).items()}
        assert abs(loss[k] - float(single(theta))) <= 1e-10 * abs(loss[k]), k
    assert not failed.any() and np.all(ok == 3) and len(set(loss.tolist())) == 4
    assert np.allclose(unflatten(theta0)["gains.a"], np.log(problem.params.gains.a))
    if fuzzy:
        centres = np.asarray(tune.initial_theta(problem)["gains.fuzzy.alpha_centres_deg"])
        assert np.allclose(unflatten(scale)["gains.fuzzy.alpha_centres_deg"], np.ptp(centres))


@pytest.mark.slow
def test_es_and_auto_through_the_study(tmp_path):
    """OpenAI-ES runs its generations and ends no worse than the defaults; auto picks Adam for the
    contracting sliding loop, CMA-ES for a chattering one and when its threshold asks for faster
    contraction than -c."""
    path = stable(tmp_path, tf=0.1, count=2, method="es", population=4, generations=2)
    es = tune.optimise(tune.resolve(path), tmp_path / "es", progress=False)
    assert es["method"] == "es" and len(es["history"]) == 2
    assert es["outcome"]["final_loss"] <= es["outcome"]["initial_loss"]
    assert all(np.isfinite(np.asarray(v)).all() for v in es["theta"].values())
    auto = tune.resolve(path, overrides=[("optimizer.method", "auto"), ("optimizer.steps", 1)])
    chosen = tune.optimise(auto, tmp_path / "auto", progress=False)
    assert chosen["method"] == "adam" and chosen["probe"]["finite_fraction"] == 1.0
    assert chosen["probe"]["exponent_max"] < 0 and "informative" in chosen["reason"]
    assert {"finite_fraction", "grad_norm_median", "exponent_max"} <= set(chosen["history"][0])
    # the shipped problem at 20 kHz with a boundary layer of 0.004 rad/s: b / Delta = 500, the
    # sampled sliding loop chatters and its tangent grows (its gradient norms reach ~1e70)
    chattering = tune.resolve("afsmc", quick=True, overrides=[("base.set.gains.boundary_layer", 0.004)])
    theta = tune.initial_theta(chattering)
    (_, aux), _ = jax.jit(tune.value_and_grad(chattering))(theta)
    probe = tune.diagnose(chattering, aux, tune_diagnostics.tangent_program(chattering), theta)
    assert probe["exponent_max"] > 10 and probe["grad_norm_max"] > 1e20, probe
    assert tune_diagnostics.decide(chattering, probe)[0] == "cmaes"
    strict = tune.resolve(path, overrides=[("optimizer.method", "auto"), ("optimizer.auto_max_exponent", -1e3)])
    chosen = tune.optimise(strict, tmp_path / "strict", progress=False)
    assert chosen["method"] == "cmaes" and "not informative" in chosen["reason"] and len(chosen["history"]) == 2


def _cli(*args):
    return subprocess.Popen([sys.executable, "-m", "tabjax.tune", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


CMAES = ["--set", 'optimizer.method="cmaes"', "--set", "optimizer.population=4"]


def test_cmaes_on_the_quick_problem(tmp_path):
    """tabjax tune --quick with CMA-ES: the defaults are member 0 of the first generation (its
    training loss is the Adam loss at the definition's gains), the result is the best member seen
    (never worse than the defaults), and the method, seed and sizes are in gains.json."""
    out = tmp_path / "out"
    proc = run_command("tune", "afsmc", "--quick", *CMAES, "--set", "optimizer.generations=2", "--out", out)
    assert proc.returncode == 0, proc.stderr
    gains = json.loads((out / "gains.json").read_text())
    m = gains["method"]
    assert m["used"] == "cmaes" and m["population"] == 4 and m["generations"] == 2 and m["seed"] == 0
    problem = tune.resolve("afsmc", quick=True)
    initial = float(jax.jit(lambda th: tune.make_loss(problem)(th)[0])(tune.initial_theta(problem)))
    assert abs(gains["training_loss"]["initial"] - initial) <= 1e-10 * initial
    assert gains["training_loss"]["refined"] <= gains["training_loss"]["initial"]
    history = (out / "history.csv").read_text().splitlines()
    assert len(history) == 3 and history[0].split(",")[:2] == ["step", "loss"]
    losses = [float(r.split(",")[1]) for r in history[1:]]
    assert losses == sorted(losses, reverse=True) and losses[0] <= initial
    assert "CMA-ES" in (out / "report.md").read_text() and "rollouts per generation" in (out / "report.md").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("start", ["defaults", "grid"])
def test_cmaes_resume_reproduces_the_uninterrupted_run(tmp_path, start):
    """kill -9 after two generations, then --resume: the same gains and history.csv as a run
    never interrupted; from the grid's best too (the grid runs again, the same)."""
    args = ["afsmc", "--quick", *CMAES, "--set", "optimizer.generations=6", "--set", "quick.generations=6",
            "--set", f'optimizer.start="{start}"']
    ref = run_command("tune", *args, "--out", tmp_path / "ref")
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "killed"
    proc = _cli(*args, "--out", out)
    state = out / tune.STATE_FILE
    deadline = time.time() + 300
    while time.time() < deadline:
        try:
            if state.exists() and int(np.load(state)["step"]) >= 2:
                break
        except (OSError, ValueError, KeyError):  # caught mid-write
            pass
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    stopped_at = int(np.load(state)["step"])
    assert 2 <= stopped_at < 6 and not (out / "gains.json").exists()
    resumed = run_command("tune", *args, "--out", out, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    a = json.loads((tmp_path / "ref" / "gains.json").read_text())
    b = json.loads((out / "gains.json").read_text())
    assert a["refined"] == b["refined"] and a["training_loss"] == b["training_loss"]
    assert a["selection"] == b["selection"] and a["tuned"] == b["tuned"]
    assert (tmp_path / "ref" / "history.csv").read_text() == (out / "history.csv").read_text()
    if start == "grid":
        assert a["method"]["start"] == "grid" and "grid" in (out / "history.csv").read_text()


@pytest.mark.slow
def test_every_member_failing_keeps_the_defaults(tmp_path):
    """True mass 0.1-0.15 x nominal: the time-delay estimate is unstable for every draw (it needs
    m / m_nom > 1/2), whatever the gains near the defaults; the defaults stay, no NaN is written."""
    out = tmp_path / "out"
    path = stable(tmp_path, tf=0.3, m_lo=0.1, m_hi=0.15, step_size=0.01, generations=1)
    proc = run_command("tune", path, "--out", out)
    assert proc.returncode == 0, proc.stderr
    gains = json.loads((out / "gains.json").read_text())
    assert gains["method"]["all_failed"] is True
    assert gains["refined"] == gains["initial"]
    assert "Every member failed" in (out / "report.md").read_text()
    for name in ("gains.json", "history.csv"):
        assert "nan" not in (out / name).read_text().lower().replace("\"nan\"", ""), name


def test_bad_optimizer_keys(tmp_path):
    for setting, message in [("optimizer.population=1", "optimizer.population"),
                             ("optimizer.generations=0", "optimizer.generations"),
                             ('optimizer.method="sideways"', "optimizer.method"),
                             ("optimizer.step_size=0", "optimizer.step_size"),
                             ("optimizer.auto_min_finite=2", "optimizer.auto_min_finite")]:
        proc = run_command("tune", "afsmc", "--set", setting, "--out", tmp_path / "o")
        assert proc.returncode == 2 and message in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr
    proc = run_command("tune", "afsmc", "--set", 'optimizer.method="es"', "--set", "optimizer.population=5",
                       "--out", tmp_path / "o")
    assert proc.returncode == 2 and "even" in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr
    assert not (tmp_path / "o").exists()


def test_without_evosax_the_line_names_the_extra(monkeypatch, tmp_path):
    from tabjax import cli

    monkeypatch.setitem(sys.modules, "evosax", None)
    with pytest.raises(cli.UsageError, match=r"tabjax\[tune\]"):
        tune_evolve._evosax()
    proc = run_command("tune", "afsmc", "--quick", "--set", 'optimizer.method="cmaes"', "--out", tmp_path / "o")
    assert proc.returncode == 2 and "tabjax[tune]" in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr
    assert not (tmp_path / "o").exists()
