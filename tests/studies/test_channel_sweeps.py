"""The input channel's shipped sweeps, the paper under the hardware preset, and the preset itself."""
import json
import math

import numpy as np
import pytest

import tabjax
from tabjax.definitions import _sweep as sweepdef
from tabjax.sim import _channel_presets as channel_presets

from sweep_helpers import run_cli

CHANNEL_SWEEPS = {
    "transmission_grid": ("capstan", "play"),
    "actuator_grid": ("actuator",),
    "sensing_grid": ("sensing",),
    "hardware_monte_carlo": ("actuator", "capstan", "play", "sensing"),
}


def test_channel_sweeps_resolve_with_their_stages_and_sizes():
    for name, stages in CHANNEL_SWEEPS.items():
        plan = sweepdef.resolve(name)
        assert {j.controller for j in plan.jobs} == {"afsmc", "pid", "smpi", "lqr"}, name
        for job in plan.jobs:
            assert job.cfg.channel == stages, (name, job.controller)
    sizes = {name: {j.controller: j.size for j in sweepdef.resolve(name).jobs} for name in CHANNEL_SWEEPS}
    assert set(sizes["transmission_grid"].values()) == {144}
    assert set(sizes["actuator_grid"].values()) == {100}
    assert set(sizes["sensing_grid"].values()) == {64}
    assert min(sizes["hardware_monte_carlo"].values()) >= 4096


def test_hardware_monte_carlo_draws_every_stage_over_its_range_and_sizes_its_lines():
    plan = sweepdef.resolve("hardware_monte_carlo")
    job = next(j for j in plan.jobs if j.controller == "afsmc")
    values = dict(job.assignments)
    ranges = {
        "actuator.delay_steps": (0, 2),
        "channel.actuator.time_constant_s": (1e-4, 3e-2),
        "channel.actuator.force_limit_N": (5.0, 20.0),
        "channel.sheath.friction_coefficient": (0.05, 0.3),
        "channel.sheath.wrap_rad": (0.0, 4 * math.pi),
        "channel.transmission.half_width_N": (0.0, 0.2),
        "channel.sensing.period_samples": (1, 10),
        "channel.sensing.latency_samples": (0, 10),
    }
    for leaf, (lo, hi) in ranges.items():
        v = np.asarray(values[leaf], float)
        assert v.min() >= lo and v.max() <= hi, leaf
        assert v.max() - v.min() > 0.5 * (hi - lo), leaf  # the draws span the range
    # the delay and latency lines fit the largest draws, and the preset's control rate applies
    assert job.cfg.max_delay_steps == 2 and job.cfg.max_latency_steps == 10
    assert job.settings["control_period_s"] == pytest.approx(1e-4)
    assert job.cfg.substeps == 10   # the proposed controller's plant step stays 1e-5 s


def test_the_hardware_preset_is_what_the_docs_say():
    preset = tabjax.CHANNEL_PRESETS["hardware"]
    assert preset.stages == ("actuator", "capstan", "play", "sensing")
    p = preset.params
    assert (p.actuator.time_constant_s, p.actuator.force_limit_N) == (1e-3, 10.0)
    assert (p.sheath.friction_coefficient, p.sheath.wrap_rad) == (0.1, pytest.approx(math.pi))
    assert p.transmission.half_width_N == 0.05
    assert (p.sensing.period_samples, p.sensing.latency_samples) == (1, 1)
    assert (preset.delay_steps, preset.control_period_s) == (1, 1e-4)
    cfg, params = tabjax.build("tracking_step", "afsmc", channel="hardware")
    assert cfg.channel == preset.stages and cfg.max_delay_steps == 1 and cfg.max_latency_steps == 1
    assert params.timing.control_period_s == 1e-4 and cfg.substeps == 10
    assert params.actuator.delay_steps == 1
    # the ideal preset is the paper: the same config and parameters as no channel at all
    assert tabjax.build("tracking_step", "afsmc", channel="ideal") == tabjax.build("tracking_step", "afsmc")
    assert channel_presets.resolve(None) is channel_presets.IDEAL


@pytest.mark.slow
def test_a_channel_sweep_runs_with_heatmaps(tmp_path):
    out = tmp_path / "tg"
    r = run_cli("transmission_grid", "--quick", "--out", out)
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary and (out / "metrics.csv").exists()
    assert list(out.glob("heatmap_*.png"))
    header = (out / "metrics.csv").read_text().splitlines()[0]
    assert "channel.transmission.half_width_N" in header and "channel.sheath.wrap_rad" in header


@pytest.mark.slow
def test_paper_under_the_hardware_channel_writes_the_claims_judged_again(tmp_path):
    from cli_helpers import run_command

    out = tmp_path / "ph"
    r = run_command("paper", "--channel", "hardware", "--quick", "--out", out)
    assert r.returncode == 0, r.stderr
    claims = (out / "claims.md").read_text()
    assert "--channel hardware" in claims and "input channel 'hardware'" in claims
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["channel"] == "hardware"
    info = metrics["settings"]["tracking_step"]["afsmc"]
    assert info["control_period_s"] == 1e-4 and info["channel_stages"] == ["actuator", "capstan", "play", "sensing"]
    assert set(metrics["experiments"]["tracking_step"]) == {"afsmc", "pid", "smpi", "lqr"}
