"""Worst-case search and sensitivities (tabjax.studies.worst): a synthetic problem with a known worst
case, projection onto the declared set, reverse-mode sensitivities against central finite
differences, and spec-breaking worst cases re-simulated by the NumPy reference
(tests/numpy_reference.py)."""
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tabjax.sim import _experiments as experiments
from tabjax.studies import worst
from tabjax.sim._loop import rollout
import numpy_reference as nr
from cli_helpers import run_command
from definition_files import edit, tiny_base, write

from cli_helpers import ROOT  # noqa: E402  (the repository, one definition)


def _synthetic_set():
    axes = (worst.BoxAxis("a", ("plant.m",), 0.5, 2.0, False),
            worst.BoxAxis("b", ("plant.E",), 100.0, 1000.0, True),
            worst.BoxAxis("c", ("friction.offset",), -1.0, 1.0, False))
    return worst.UncertaintySet(axes, worst.FunctionSpace("friction", 2.0, 3.0, 3))


def _run(uset, value_of_physical, steps, lr, starts=6, seed=0):
    def value(x):
        v = value_of_physical(uset.physical(x))
        return v, (jnp.asarray(True), v)

    vg = jax.jit(jax.vmap(jax.value_and_grad(value, has_aux=True)))
    x0 = uset.sample(np.random.default_rng(seed), starts)
    x0 = {k: jnp.asarray(v) for k, v in x0.items()}
    return worst.projected_ascent(vg, uset.project, x0, steps, lr)


def _inside(uset, iterates):
    u, z = iterates["u"], iterates["z"]
    assert np.all(u >= 0.0) and np.all(u <= 1.0)
    assert np.all(np.abs(z).sum(axis=-1) <= 1.0 + 1e-9)  # ||c||_1 <= radius_N


def test_search_finds_a_known_interior_worst_case_and_stays_in_the_set():
    uset = _synthetic_set()
    p_star = np.array([1.3, 420.0, -0.2])
    c_star = np.array([0.3, -0.4, 0.0, 0.5, 0.0, -0.2])  # ||c*||_1 = 1.4 < 2: inside the ball
    scale = np.array([1.5, math.log(10.0), 2.0])

    def value(phys):  # maximal (0) exactly at p*, c*; b measured in log space
        d = (phys["box"] - p_star) / scale
        d = d.at[1].set((jnp.log(phys["box"][1]) - math.log(420.0)) / scale[1])
        return -jnp.sum(d**2) - jnp.sum((phys["coefficients"] - c_star) ** 2)

    iterates, values, alive, aux = _run(uset, value, steps=300, lr=0.01)
    _inside(uset, iterates)
    best = np.argmax(values[-1])
    found = uset.physical({k: v[-1, best] for k, v in iterates.items()})
    # tolerance: Adam's steady oscillation at lr 0.01 in normalised units is ~1e-3 of the box
    np.testing.assert_allclose(np.asarray(found["box"]), p_star, rtol=5e-3)
    np.testing.assert_allclose(np.asarray(found["coefficients"]), c_star, atol=1e-2)
    assert values[-1, best] > -1e-4


def test_search_finds_a_vertex_worst_case_when_the_objective_is_linear():
    uset = _synthetic_set()
    w = np.array([0.2, -0.7, 0.1, 0.05, -0.3, 0.0])  # max of w.c over ||c||_1 <= 2: c = -2 e_2 (|w| largest)

    def value(phys):
        return phys["box"][0] - phys["box"][2] - phys["box"][1] / 1000.0 + jnp.dot(w, phys["coefficients"])

    iterates, values, *_ = _run(uset, value, steps=200, lr=0.05)
    _inside(uset, iterates)
    best = np.argmax(values[-1])
    found = uset.physical({k: v[-1, best] for k, v in iterates.items()})
    np.testing.assert_allclose(np.asarray(found["box"]), [2.0, 100.0, -1.0], rtol=1e-6)
    expected = np.zeros(6)
    expected[1] = -2.0
    np.testing.assert_allclose(np.asarray(found["coefficients"]), expected, atol=2e-2)


def test_projection_is_the_nearest_point_of_the_set():
    uset = _synthetic_set()
    rng = np.random.default_rng(5)
    for _ in range(20):
        x = {"u": jnp.asarray(rng.normal(0.5, 1.0, 3)), "z": jnp.asarray(rng.normal(0.0, 1.0, 6))}
        p = uset.project(x)
        assert np.abs(np.asarray(p["z"])).sum() <= 1 + 1e-12
        # no member drawn from the set is closer than the projection
        draws = uset.sample(rng, 2000)
        d_proj = np.sum((np.asarray(p["z"]) - np.asarray(x["z"])) ** 2)
        assert np.all(np.sum((draws["z"] - np.asarray(x["z"])) ** 2, axis=1) >= d_proj - 1e-12)
        np.testing.assert_array_equal(np.asarray(p["u"]), np.clip(np.asarray(x["u"]), 0, 1))
    draws = uset.sample(rng, 5000)  # Monte Carlo members lie in the set too
    assert np.all(np.abs(draws["z"]).sum(axis=1) <= 1.0) and np.all((draws["u"] >= 0) & (draws["u"] <= 1))


SMALL = {
    "description": "test set", "controllers": ["pid"], "seed": 3,
    "base": tiny_base(0.5, friction="fourier",
                      settings={"afsmc": {"control_period_s": 1e-4, "plant_step_s": 1e-4},
                                "pid": {"control_period_s": 2e-4, "plant_step_s": 2e-4, "startup_steps": 400,
                                        "startup_growth": 1.01}}),
    "objective": {"metric": "itae"},
    "axis": [{"leaf": "plant.m", "relative": True, "uniform": [0.7, 1.3]},
             {"leaf": "friction.offset", "uniform": [-0.5, 0.5]}],
    "function": {"radius_N": 2.0, "bandwidth_rad_s": 3.0, "terms": 3},
    "search": {"starts": 4, "steps": 4, "learning_rate": 0.1},
    "sensitivity": {"count": 2, "metrics": ["itae", "final_error_deg", "settling_time_s"]},
    "spec": {"settling_time_s": 1e9, "final_error_deg": 1e9, "overshoot_deg": 0.5},
}


# AFSMC loses stability below half the nominal mass (TDE: m/m_nom > 1/2), so a set reaching
# m/m_nom = 0.4 holds failing members; the PID overshoots more than 0.5 deg everywhere
CLI_SET = dict(controllers=["afsmc", "pid"], tf=0.4, m_low=0.4)


def _write(tmp_path, controllers=("pid",), tf=0.5, metric="itae", m_low=0.7):
    definition = edit(SMALL, {"controllers": list(controllers), "base.final_time_s": tf, "objective.metric": metric,
                              "axis.0.uniform": [m_low, 1.3]})
    return write(tmp_path, definition, "worst_small.toml")


@pytest.mark.slow
def test_sensitivities_match_central_finite_differences(tmp_path):
    # the set of the command-line test below, so that the two compile the same programs (the
    # derivatives are taken at the nominal point, vectors[0])
    plan = worst.resolve(str(_write(tmp_path, **CLI_SET)))
    for problem in plan.problems:
        s = worst.sensitivities(plan, problem)
        v0 = s["vectors"][0]
        names = [worst.SURROGATE.get(m, m) for m in s["metrics"]]

        def metrics_at(vector):
            r = rollout(problem.cfg, plan.uset.apply(problem.params, plan.uset.unflat(jnp.asarray(vector))))
            return np.array([float(r.metrics[k]) for k in names])

        half = plan.uset.half_ranges()
        fd = np.zeros_like(s["jacobian"][0])
        for j in range(v0.size):
            h = 1e-5 * half[j]
            e = np.zeros_like(v0)
            e[j] = h
            fd[:, j] = (metrics_at(v0 + e) - metrics_at(v0 - e)) / (2 * h)
        scaled = lambda J: J * half[None, :]  # both in metric units per half-range
        for i, name in enumerate(names):
            err = np.abs(scaled(s["jacobian"][0])[i] - scaled(fd)[i])
            tol = 1e-5 * max(np.abs(scaled(fd)[i]).max(), abs(s["values"][0, i]) * 1e-3, 1e-12)
            assert np.all(err <= tol), (problem.controller, name, scaled(s["jacobian"][0])[i], scaled(fd)[i])


def _numpy_rollout(entry: dict, manifest: dict, controller: str, tf: float):
    """The member of worst.json's coordinates re-simulated by the NumPy reference
    (tests/numpy_reference.py, importing nothing of tabjax): the true plant's tip mass, the
    friction offset + sum_k c_k cos(k w0 t) + s_k sin(k w0 t) with w0 = bandwidth / terms
    (docs/model.md); the AFSMC as the sampled loop at T = 1e-4 s (the set's settings), the PID as
    the continuous law (SciPy's Radau). (metrics, whether the loop failed)."""
    coords, function = entry["coordinates"], manifest["set"]["function"]
    assert [leaf for ax in manifest["set"]["axes"] for leaf in ax["leaves"]] == ["plant.m", "friction.offset"]
    terms, w0 = function["terms"], function["bandwidth_rad_s"] / function["terms"]
    cos = [coords[f"friction.cos_N[{k}]"] for k in range(terms)]
    sin = [coords[f"friction.sin_N[{k}]"] for k in range(terms)]

    def friction(t):
        return coords["friction.offset"] + sum(c * math.cos((k + 1) * w0 * t) + s_ * math.sin((k + 1) * w0 * t)
                                              for k, (c, s_) in enumerate(zip(cos, sin)))

    target, alpha0 = 20 * nr.DEG, 5 * nr.DEG
    with np.errstate(all="ignore"):
        if controller == "afsmc":
            period = 1e-4
            try:
                r = nr.afsmc_rollout(tf=tf, period=period, plant_m_kg=coords["plant.m"], friction_of_t=friction)
            except OverflowError:    # the state grew past a float: the loop failed
                return {}, True
            t, dt, alpha, mu = r["t"], np.full(len(r["t"]), period), r["alpha"], r["mu"]
        else:
            dt = np.full(int(round(tf / 1e-4)), 1e-4)
            t = np.arange(len(dt)) * 1e-4
            try:
                alpha, mu = nr.comparator_step_response(controller, t, plant_m_kg=coords["plant.m"], friction_of_t=friction)
            except AssertionError:   # the solver gave up: the loop failed
                return {}, True
        rate = r["rate"] if controller == "afsmc" else np.gradient(alpha, t)
        # a failed rollout as docs/model.md defines it: non-finite, |rate| > 1e4 deg/s, or alpha
        # out of (0.5 deg, 180 deg)
        failed = not (np.all(np.isfinite(alpha)) and np.all(np.isfinite(mu)) and np.all(np.abs(rate) <= 1e4 * nr.DEG)
                      and np.all((alpha > 0.5 * nr.DEG) & (alpha < math.pi)))
        if failed:
            return {}, True
        return nr.metrics_from_samples(t, dt, tf, alpha, np.full_like(alpha, target), mu, target=target,
                                       alpha0=alpha0), False


@pytest.mark.slow
def test_cli_worst_cases_that_break_the_spec_do_break_it_at_float64(tmp_path):
    path = _write(tmp_path, **CLI_SET)   # failing members in the set (see CLI_SET)
    out = tmp_path / "out"
    before = _results_snapshot()
    proc = run_command("worst", path, "--out", out, "--seed", "3")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _results_snapshot() == before  # it wrote under --out only
    data = json.loads((out / "worst.json").read_text())
    assert {p.name for p in out.iterdir()} >= {"worst.json", "sensitivities.csv", "report.md", "worst_response.png",
                                               "sensitivity_ranking.png", "search_vs_monte_carlo.png"}
    checked = 0
    for c in data["controllers"]:
        for label in ("search", "monte_carlo"):
            entry = c[label]["worst"]
            if not entry["float64"]["breaks_spec"]:
                continue
            metrics, failed = _numpy_rollout(entry, data, c["controller"], 0.4)
            breaks = failed or any(metrics[k] > v for k, v in c["spec"].items())
            assert breaks, (c["controller"], label, metrics, entry["float64"])
            checked += 1
        coords = c["search"]["worst"]["coordinates"]  # the reported member lies in the declared set
        assert 0.4 * 0.01 - 1e-12 <= coords["plant.m"] <= 1.3 * 0.01 + 1e-12
        assert sum(abs(v) for k, v in coords.items() if "_N[" in k) <= 2.0 + 1e-9
    afsmc = next(c for c in data["controllers"] if c["controller"] == "afsmc")
    assert afsmc["search"]["worst"]["float64"]["breaks_spec"]  # the search finds the failure region
    assert afsmc["nominal"]["status"] == 0 and not afsmc["nominal"]["breaks_spec"]
    assert checked >= 2
    # the re-simulation tells the two apart: the AFSMC's nominal member meets the specification there
    metrics, failed = _numpy_rollout(afsmc["nominal"], data, "afsmc", 0.4)
    assert not failed and not any(metrics[k] > v for k, v in afsmc["spec"].items()), metrics
    report = (out / "report.md").read_text()
    assert "worst by search" in report and "worst by Monte Carlo" in report
    header = (out / "sensitivities.csv").read_text().splitlines()[0]
    assert header.startswith("controller,metric,parameter,rank")


def _results_snapshot():
    """Every path under results/worst with its size and modification time (None if absent)."""
    top = ROOT / "results" / "worst"
    if not top.exists():
        return None
    return sorted((str(f.relative_to(top)), f.stat().st_size, f.stat().st_mtime_ns) for f in top.rglob("*"))


@pytest.mark.slow
def test_cli_list_help_and_bad_input(tmp_path):
    before = _results_snapshot()
    # every invocation names an output directory under tmp_path: none may fall back to results/
    run = lambda *a, out: run_command("worst", *a, "--out", tmp_path / out)
    listed = run("--list", out="list")
    assert listed.returncode == 0 and "step" in listed.stdout
    assert run("--help", out="help").returncode == 0
    bad = run("step", "--set", "search.starts=0", out="x")
    assert bad.returncode == 2 and "search.starts" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    bad = run("step", "--set", "base.experiment=tracking_sine", "--set", "objective.metric=overshoot_deg", out="z")
    assert bad.returncode == 2 and "objective.metric" in bad.stderr and "tracking_sine" in bad.stderr
    bad = run("nosuchset", out="w")
    assert bad.returncode == 2 and "unknown uncertainty set" in bad.stderr
    path = _write(tmp_path, m_low=1.2)  # the box must contain the nominal point
    bad = run(str(path), out="y")
    assert bad.returncode == 2 and "plant.m" in bad.stderr
    # bad input writes nothing, neither where it was told nor in results/
    assert not any((tmp_path / d).exists() for d in ("list", "help", "x", "z", "w", "y"))
    assert _results_snapshot() == before


@pytest.mark.slow
def test_smooth_settling_surrogate_matches_its_formula_and_tracks_the_settling_time():
    import dataclasses

    settings = experiments.Settings(1e-4, 1e-4, "semi_implicit_euler", "sampled", "float64")
    cfg, params = experiments.build("tracking_step", "afsmc", settings, final_time_s=3.0)
    cfg = dataclasses.replace(cfg, smooth_settling=True, record_every=1)
    r = rollout(cfg, params)
    tr, m = r.trajectory, params.metrics
    t, e = np.asarray(tr.t), np.abs(np.asarray(tr.alpha_ref) - np.asarray(tr.alpha))
    T = 1e-4
    z = (e - m.settling_band_rad) / m.smooth_settling_width_rad
    terms = np.log(T) + m.smooth_settling_rate_1_s * (t + T) / (1 + np.exp(-z))
    top = terms.max()
    expected = (top + np.log(np.exp(terms - top).sum()) - np.log(3.0)) / m.smooth_settling_rate_1_s
    assert math.isclose(float(r.metrics["settling_time_smooth_s"]), expected, rel_tol=1e-9)
    # a surrogate, not the metric: below it by the soft gate's lead and log(beta tf)/beta
    assert 0 < float(r.metrics["settling_time_s"]) - expected < 0.2
    g = jax.grad(lambda mass: rollout(dataclasses.replace(cfg, record_every=0),
                                      params._replace(plant=params.plant._replace(m=mass))).metrics["settling_time_smooth_s"])
    assert np.isfinite(float(g(params.plant.m)))
