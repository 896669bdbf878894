"""The benchmark compares equal work: its NumPy loop computes the same metrics as the JAX engine."""
import json
import subprocess
import sys

import numpy as np
import pytest

from tabjax.bench import run as bench, numpy_loop

from sweep_helpers import ROOT

AMPS = np.array([0.0, 1.3, 2.9])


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


@pytest.mark.slow
def test_quick_benchmark_writes_its_records(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tabjax.bench", "--quick", "--out", str(tmp_path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "bench.json").read_text())
    keys = {"engine", "controller", "dtype", "batch", "steps", "devices", "rollout_steps_per_s", "compile_s", "peak_memory_mb"}
    assert data["records"] and all(keys <= set(r) for r in data["records"])
    assert {r["engine"] for r in data["records"]} == {"tabjax", "numpy"}
    assert {r["dtype"] for r in data["records"]} == {"float32", "float64"}
    assert {r["controller"] for r in data["records"]} == {"afsmc", "pid", "smpi", "lqr"}
    assert any(r["ratio"] > 0 for r in data["ratios"])
    assert data["gradient"]["ratio"] > 1 and data["gradient"]["ratio_reverse"] > 1
    assert data["gradient"]["gradient_mode"] == "forward"
    assert data["sweep_compile"]["friction_grid"]["compile_s"] > 0
    assert all(m["independent_of_horizon"] for m in data["memory_vs_horizon"])
    assert "ratio" in proc.stdout
