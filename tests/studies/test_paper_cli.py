"""``python -m tabjax.paper``: output schema, figures, claims, bad input."""
import json

import pytest

from tabjax.sim import _experiments as experiments, _metrics as metrics

from cli_helpers import run_command

SETTINGS_KEYS = {"control_period_s", "plant_step_s", "integrator", "dtype", "accel_measurement", "boundary_layer"}


def run(*args, env=None):
    return run_command("paper", *args, env=env)


@pytest.mark.slow
def test_quick_run_writes_the_documented_files(tmp_path):
    out = tmp_path / "paper"
    proc = run("--out", str(out), env={"TABJAX_QUICK": "1"})
    assert proc.returncode == 0, proc.stderr
    data = json.loads((out / "metrics.json").read_text())
    assert set(data["experiments"]) == set(experiments.EXPERIMENTS)
    assert set(data["settings"]) == set(experiments.EXPERIMENTS)
    for exp, per_controller in data["experiments"].items():
        assert list(per_controller) == ["afsmc", "pid", "smpi", "lqr"]
        for ctrl, values in per_controller.items():
            assert values["status"] == "ok"
            assert set(values) - {"status"} <= set(metrics.METRIC_NAMES)
            assert {"iae", "ise", "itae", "settling_time_s", "final_error_deg", "effort", "max_abs_u", "tv_u"} <= set(values)
            assert SETTINGS_KEYS <= set(data["settings"][exp][ctrl])
    assert "max_tde_error" in data["experiments"]["tracking_step"]["afsmc"]
    assert "overshoot_deg" in data["experiments"]["tracking_step"]["pid"]
    assert "overshoot_deg" not in data["experiments"]["tracking_sine"]["pid"]
    assert data["settings"]["tracking_step"]["afsmc"]["boundary_layer"] == 0.1
    for exp in experiments.EXPERIMENTS.values():
        png = out / exp.figure
        assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    claims = (out / "claims.md").read_text()
    assert "## Claim 1" in claims and "## Claim 5" in claims
    assert not list(out.glob(".staging-*"))


@pytest.mark.slow
def test_help_and_bad_output_directory(tmp_path):
    proc = run("--help")
    assert proc.returncode == 0 and "--out" in proc.stdout and "--quick" in proc.stdout
    blocker = tmp_path / "file"
    blocker.write_text("x")
    proc = run("--out", str(blocker / "sub"))
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "not a directory" in proc.stderr
    assert blocker.read_text() == "x"
