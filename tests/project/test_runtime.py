"""Float64 without global configuration, and the one console script: `tabjax <command>` runs
every command with the flags of `python -m tabjax.<command>`."""
import json
import subprocess
import sys
import tomllib

import numpy as np
import pytest

import tabjax as tj
from sweep_helpers import ROOT

FLOAT64_IN_32_BIT_MODE = """
import json, jax, numpy as np, tabjax as tj
assert not jax.config.jax_enable_x64
cfg, p = tj.build("tracking_step", "afsmc", tj.Settings(2e-5, 2e-5), final_time_s=0.2)
one = tj.simulate(cfg, p)
batch = tj.simulate_batch(cfg, p, {"plant.m": np.array([0.009, 0.011])})
try:
    tj.rollout(cfg, p)
    refused = ""
except ValueError as exc:
    refused = str(exc)
print(json.dumps({"iae": float(one.metrics["iae"]), "dtype": str(one.metrics["iae"].dtype),
                  "batch_iae": np.asarray(batch.metrics["iae"]).tolist(), "refused": refused,
                  "x64_after": bool(jax.config.jax_enable_x64)}))
"""


@pytest.mark.slow
def test_float64_rollouts_work_without_global_configuration():
    proc = subprocess.run([sys.executable, "-c", FLOAT64_IN_32_BIT_MODE], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    # the same numbers as in this process, which runs in 64-bit mode as the commands do
    cfg, p = tj.build("tracking_step", "afsmc", tj.Settings(2e-5, 2e-5), final_time_s=0.2)
    assert out["dtype"] == "float64" and out["iae"] == float(tj.simulate(cfg, p).metrics["iae"])
    here = tj.simulate_batch(cfg, p, {"plant.m": np.array([0.009, 0.011])})
    assert out["batch_iae"] == np.asarray(here.metrics["iae"]).tolist()
    # the jitted rollout cannot switch modes inside a caller's trace: it says what to enable
    assert "jax_enable_x64" in out["refused"] and "\n" not in out["refused"]
    assert out["x64_after"] is False


def test_simulate_batch_shards_over_devices_with_the_same_results():
    import jax

    if len(jax.devices()) < 2:
        pytest.skip("needs two host devices (tabjax.configure_cpu on a one-core machine gives one)")
    cfg, p = tj.build("tracking_step", "afsmc", tj.Settings(2e-5, 2e-5), final_time_s=0.2)
    masses = np.linspace(0.008, 0.014, 4)
    one = tj.simulate_batch(cfg, p, {"plant.m": masses})
    two = tj.simulate_batch(cfg, p, {"plant.m": masses}, devices=2)
    for name, v in one.metrics.items():
        np.testing.assert_allclose(np.asarray(two.metrics[name]), np.asarray(v), rtol=1e-12, atol=1e-15, err_msg=name)
    with pytest.raises(ValueError, match="devices: 3 must divide the batch size 4"):
        tj.simulate_batch(cfg, p, {"plant.m": masses}, devices=3)


def _tabjax(*args):
    return subprocess.run([sys.executable, "-m", "tabjax", *args], capture_output=True, text=True, cwd=ROOT, timeout=300)


@pytest.mark.slow
def test_console_script_is_the_cli_main():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"tabjax": "tabjax.cli:main"}
    proc = _tabjax("--help")
    assert proc.returncode == 0
    for command in ("sweep", "paper", "tune", "worst", "margins", "bench"):
        assert f"  {command} " in proc.stdout
    proc = _tabjax("swep")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "unknown command 'swep'" in proc.stderr


@pytest.mark.parametrize("command,named", [("sweep", True), ("tune", True), ("worst", True), ("paper", False),
                                           ("margins", False), ("bench", False)])
@pytest.mark.slow
def test_every_command_has_the_shared_flags(command, named, monkeypatch):
    """``python -m tabjax.<command>`` in a fresh interpreter (its ``__main__`` block is the point)
    against ``tabjax.cli.main``, the console script's function (test_console_script_is_the_cli_main
    starts that one as a process), here in this process: the help texts must be the same bytes."""
    from cli_helpers import run_console_script

    monkeypatch.setenv("COLUMNS", "100")  # argparse wraps the help to the terminal's width
    via_module = subprocess.run([sys.executable, "-m", f"tabjax.{command}", "--help"], capture_output=True, text=True,
                                cwd=ROOT, timeout=300)
    via_script = run_console_script(command, "--help")
    assert via_script.returncode == via_module.returncode == 0
    assert via_script.stdout == via_module.stdout  # the same parser, the same flags
    for flag in ("--out", "--quick") + (("--list",) if named else ()):
        assert flag in via_script.stdout, (command, flag)
    if named:
        listed = run_console_script(command, "--list")
        assert listed.returncode == 0 and listed.stdout.strip()
