"""The benchmark compares equal work: its NumPy loop computes the same metrics as the JAX engine."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from tabjax.bench import run as bench, numpy_loop

from sweep_helpers import ROOT

AMPS = np.array([0.0, 1.3, 2.9])
QUICK_STEPS = bench.QUICK["steps"]  # the two horizons of --quick


def _jax(controller, steps):
    """The program the benchmark times, at float64."""
    cfg, params = bench.problem(controller, "float64", steps)
    metrics, status = bench.engine_batch(cfg, params)((), (AMPS,))
    return {k: np.asarray(v) for k, v in metrics.items()}, np.asarray(status)


def test_numpy_afsmc_loop_matches_the_engine():
    m_jax, s_jax = _jax("afsmc", 3000)
    m_np, s_np = numpy_loop.afsmc(AMPS, 2e-5, 3000)
    assert set(m_jax) == set(m_np)  # equal work: the timed program computes every metric
    np.testing.assert_array_equal(s_np, s_jax)
    for name, v in m_jax.items():
        np.testing.assert_allclose(m_np[name], v, rtol=1e-9, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("controller", ["pid", "smpi", "lqr"])
def test_numpy_comparator_loops_match_the_engine(controller):
    # the same ROS2 steps with a hand-written Jacobian: agreement to 1e-8 relative
    m_jax, s_jax = _jax(controller, 1200)
    s = bench.SETTINGS[controller]
    m_np, s_np = numpy_loop.continuous(controller, AMPS, s["control_period_s"], 1200, s["startup_steps"], s["startup_growth"])
    assert set(m_jax) == set(m_np)
    np.testing.assert_array_equal(s_np, s_jax)
    for name, v in m_jax.items():
        np.testing.assert_allclose(m_np[name], v, rtol=1e-8, atol=1e-10, err_msg=name)


def _positive(x):
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.mark.slow
def test_quick_benchmark_writes_its_records(tmp_path):
    import jax

    proc = subprocess.run([sys.executable, "-m", "tabjax.bench", "--quick", "--out", str(tmp_path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "bench.json").read_text())
    assert data["quick"] is True
    records = data["records"]
    keys = {"engine", "controller", "dtype", "batch", "steps", "devices", "rollout_steps_per_s", "compile_s",
            "peak_memory_mb", "wall_s"}
    assert records and all(keys <= set(r) for r in records)
    tabjax_records = [r for r in records if r["engine"] == "tabjax"]
    numpy_records = [r for r in records if r["engine"] == "numpy"]
    assert len(tabjax_records) + len(numpy_records) == len(records)
    # every controller at float32, the proposed one at float64 too, each engine
    pairs = {(r["controller"], r["dtype"]) for r in records}
    assert pairs == {("afsmc", "float32"), ("pid", "float32"), ("smpi", "float32"), ("lqr", "float32"),
                     ("afsmc", "float64")}
    assert {(r["controller"], r["dtype"]) for r in numpy_records} == pairs
    # real measurements: every rate and time is a finite positive number, and the rate is the
    # work over the best wall time
    for r in records:
        assert _positive(r["rollout_steps_per_s"]) and _positive(r["wall_s"]), r
        assert math.isclose(r["rollout_steps_per_s"], r["batch"] * r["steps"] / r["wall_s"], rel_tol=1e-9), r
    # memory: NumPy's from tracemalloc always; tabjax's from XLA's analysis of each compiled
    # program wherever the backend gives one (the CPU backend the benchmark runs on does)
    reports_memory = jax.jit(lambda x: x + 1.0).lower(1.0).compile().memory_analysis() is not None
    measured = lambda v: _positive(v) if reports_memory else v is None
    assert all(_positive(r["peak_memory_mb"]) for r in numpy_records)
    for r in tabjax_records:
        assert measured(r["peak_memory_mb"]), r
        assert _positive(r["compile_s"]) and r["steps"] in QUICK_STEPS and r["devices"] >= 1, r
    assert all(r["compile_s"] == 0.0 for r in numpy_records)
    # every NumPy record has its tabjax counterpart (same controller, dtype and batch), and the
    # summary's ratio is the best tabjax rate over the best NumPy rate of that pair
    best = {}
    for r in records:
        key = (r["engine"], r["controller"], r["dtype"], r["batch"])
        best[key] = max(best.get(key, 0.0), r["rollout_steps_per_s"])
    expected = {(c, d, b): best[("tabjax", c, d, b)] / best[("numpy", c, d, b)]
                for (e, c, d, b) in best if e == "numpy"}
    assert all(("tabjax", c, d, b) in best for (c, d, b) in expected)
    got = {(r["controller"], r["dtype"], r["batch"]): r["ratio"] for r in data["ratios"]}
    assert set(got) == set(expected)
    for key, ratio in got.items():
        assert _positive(ratio) and math.isclose(ratio, expected[key], rel_tol=1e-12), (key, ratio, expected[key])
    # memory against the horizon: one entry per tabjax configuration, measured at both quick
    # horizons, equal (the metrics-only scan carries O(1) state)
    configurations = {(r["controller"], r["dtype"], r["batch"], r["devices"]) for r in tabjax_records}
    memory = data["memory_vs_horizon"]
    assert {(m["controller"], m["dtype"], m["batch"], m["devices"]) for m in memory} == configurations
    for m in memory:
        values = m["peak_memory_mb_by_steps"]
        assert sorted(int(k) for k in values) == sorted(QUICK_STEPS), m
        assert all(measured(v) for v in values.values()), m
        assert m["independent_of_horizon"] is True and len(set(values.values())) == 1, m
    # the gradient's cost: measured times, and ratios that are their quotients
    g = data["gradient"]
    assert g["gradient_mode"] == "forward"
    assert all(_positive(g[k]) for k in ("forward_s", "value_and_grad_s", "reverse_value_and_grad_s"))
    assert math.isclose(g["ratio"], g["value_and_grad_s"] / g["forward_s"], rel_tol=1e-12)
    assert math.isclose(g["ratio_reverse"], g["reverse_value_and_grad_s"] / g["forward_s"], rel_tol=1e-12)
    assert all(measured(g[k]) for k in ("peak_memory_mb_gradient", "peak_memory_mb_reverse", "peak_memory_mb_forward"))
    sweep = data["sweep_compile"]["friction_grid"]
    assert _positive(sweep["compile_s"]) and sweep["programs"] >= 1
    assert all(_positive(v) for v in sweep["per_program_s"].values()) and len(sweep["per_program_s"]) == sweep["programs"]
    # the input channel's cost: measured rates, each stage's relative to every stage off
    channel = data["channel"]
    assert [r["channel"] for r in channel] == ["off", "hardware"]
    off = channel[0]["rollout_steps_per_s"]
    for r in channel:
        assert _positive(r["rollout_steps_per_s"]) and r["controller"] == "afsmc", r
        assert math.isclose(r["relative_to_off"], r["rollout_steps_per_s"] / off, rel_tol=1e-12), r
    # the printed table has one row per ratio
    lines = proc.stdout.splitlines()
    assert lines[0].split() == ["controller", "dtype", "batch", "tabjax", "numpy", "ratio"]
    assert len(lines) > len(data["ratios"])
    for r, line in zip(data["ratios"], lines[1:]):
        assert line.split()[:3] == [r["controller"], r["dtype"], str(r["batch"])], line
