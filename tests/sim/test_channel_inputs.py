"""Bad input to the input channel (docs/channel.md): every channel parameter is checked outside
jit, with one line naming the leaf and its allowed range.

- from the command line (``tabjax sweep``, ``tabjax paper``, run in-process through
  ``tabjax.cli.main_wrapper`` as ``python -m tabjax.<command>`` runs them, plus one pair of
  subprocesses): exit status 2, exactly one line on stderr, nothing on stdout, nothing written;
  every case fails while the definition is resolved, before anything compiles (the run itself is
  replaced by a trap, so a case that wrongly passes fails at once instead of simulating);
- from the library (``tabjax.build`` with a ``ChannelPreset``, ``tabjax.simulate_batch``):
  ValueError, one line, naming the leaf;
- a stage that drives one rollout of a batch to an invalid or non-finite state: that rollout's
  status says so, every metric stays finite but those the failed rollout never reached (NaN;
  the sweep statistics stay finite),
  and the other rollouts are those of the same batch without it.

"""
import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import tabjax
from tabjax import cli
from tabjax.model import channel
from tabjax.model.channel.actuator import ActuatorParams
from tabjax.model.channel.backlash_like import BacklashLikeParams
from tabjax.model.channel.bouc_wen import BoucWenParams
from tabjax.model.channel.capstan import CapstanParams
from tabjax.model.channel.play import PlayParams
from tabjax.model.channel.sensing import SensingParams
from tabjax.report import stats
from tabjax.sim import _channel_presets as channel_presets
from tabjax.sim._channel_presets import ChannelPreset
from tabjax.sim._experiments import Settings
from tabjax.sim._metrics import STATUS_NAMES, UNREACHED
from tabjax.studies import paper, sweep

from cli_helpers import ROOT  # noqa: E402  (the repository, one definition)
from definition_files import tiny_base, write
T = 2e-5  # s: the AFSMC period of the shipped channel sweeps
ALL_STAGES = ["actuator", "capstan", "play", "sensing"]


def definition(tmp_path, channel_spec=ALL_STAGES, leaf="friction.amplitude", values=(0.0, 1.0), fixed=None):
    """A sweep of two AFSMC rollouts of 0.05 s through ``channel_spec`` ([base] channel: a preset
    name or a list of stages; None: no channel key), one axis ``leaf`` over ``values``, and the
    ``fixed`` leaves under [base.set]."""
    base = tiny_base(0.05, "float32", channel=channel_spec,
                     settings={"afsmc": {"control_period_s": T, "plant_step_s": T}}, set=fixed or {})
    if channel_spec is None:
        del base["channel"]
    return write(tmp_path, {"description": "two rollouts through the input channel", "controllers": ["afsmc"],
                            "seed": 0, "base": base, "axis": [{"leaf": leaf, "values": list(values)}]}, "channel.toml")


def _files(root: Path) -> dict:
    return {p: p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def no_run(monkeypatch):
    """Replace what comes after validation (the sweep's run, the paper's experiments) by a trap."""
    def trap(*args, **kwargs):
        raise AssertionError("the input was accepted: the run started")

    monkeypatch.setattr(sweep, "run", trap)
    monkeypatch.setattr(paper, "run_all", trap)


def refused(tmp_path, capsys, main, args, *expected):
    """Run ``main(args + --out tmp_path/out)`` as the command line does: exit status 2, one line
    on stderr holding every ``expected`` text, nothing on stdout, nothing written."""
    out = tmp_path / "out"
    before = _files(tmp_path)
    capsys.readouterr()
    rc = cli.main_wrapper(main, [*map(str, args), "--out", str(out)])
    captured = capsys.readouterr()
    err = captured.err
    where = f"{' '.join(map(str, args))}: {err!r}"
    assert rc == 2, where
    assert err.count("\n") == 1 and err.endswith("\n") and len(err.splitlines()) == 1, where
    line = err.strip()
    assert line.startswith("tabjax: error: ") and "Traceback" not in err, where
    for text in expected:
        assert text in line, where
    assert not captured.out.strip(), (where, captured.out)
    assert not out.exists() or not any(out.iterdir()), where
    assert _files(tmp_path) == before, where
    return line


# ----------------------------------------------------------------------------- tabjax sweep

def S(key, value):
    """--set of a fixed channel leaf: ``base.set.channel.<key>=<value>``."""
    return ["--set", f"base.set.channel.{key}={value}"]


# (id, [base] channel, --set arguments, texts the error line must hold)
FIXED = [
    ("negative time constant", ["actuator"], S("actuator.time_constant_s", -1e-3),
     ["channel.actuator.time_constant_s: must be >= 0", "got -0.001"]),
    ("negative force limit", ["actuator"], S("actuator.force_limit_N", -1.0),
     ["channel.actuator.force_limit_N: must be >= 0", "got -1"]),
    ("negative rate limit", ["actuator"], S("actuator.rate_limit_N_s", -5.0),
     ["channel.actuator.rate_limit_N_s: must be >= 0", "got -5"]),
    ("rate limit without lag", ["actuator"], S("actuator.rate_limit_N_s", 50.0) + S("actuator.time_constant_s", 0.0),
     ["channel.actuator.rate_limit_N_s:", "channel.actuator.time_constant_s > 0"]),
    ("non-finite time constant", ["actuator"], S("actuator.time_constant_s", "nan"),
     ["channel.actuator.time_constant_s", "finite"]),
    ("negative half-width", ["play"], S("transmission.half_width_N", -0.1),
     ["channel.transmission.half_width_N: must be >= 0", "got -0.1"]),
    ("negative wrap", ["capstan"], S("sheath.wrap_rad", -1.0), ["channel.sheath.wrap_rad: must be >= 0", "got -1"]),
    ("negative sheath friction", ["capstan"], S("sheath.friction_coefficient", -0.1),
     ["channel.sheath.friction_coefficient: must be >= 0"]),
    ("zero smoothing rate", ["capstan"], S("sheath.smoothing_rate_rad_s", 0.0),
     ["channel.sheath.smoothing_rate_rad_s: must be > 0", "got 0"]),
    ("non-integer latency", ["sensing"], S("sensing.latency_samples", 1.5),
     ["channel.sensing.latency_samples: must be a whole number >= 0", "got 1.5"]),
    ("negative latency", ["sensing"], S("sensing.latency_samples", -1),
     ["channel.sensing.latency_samples: must be a whole number >= 0", "got -1"]),
    ("sensing period 0", ["sensing"], S("sensing.period_samples", 0),
     ["channel.sensing.period_samples: must be a whole number >= 1", "got 0"]),
    ("sensing period 1.5", ["sensing"], S("sensing.period_samples", 1.5),
     ["channel.sensing.period_samples: must be a whole number >= 1", "got 1.5"]),
    ("backlash-like c_h = b_h", ["backlash_like"], S("transmission.c_h", 0.5) + S("transmission.b_h", 0.5),
     ["channel.transmission.c_h: must be > b_h", "c_h > b_h > 0"]),
    ("backlash-like c_h < b_h", ["backlash_like"], S("transmission.c_h", 0.4) + S("transmission.b_h", 0.5),
     ["channel.transmission.c_h: must be > b_h", "c_h = 0.4, b_h = 0.5"]),
    ("backlash-like a_h = 0", ["backlash_like"], S("transmission.a_h", 0.0), ["channel.transmission.a_h: must be > 0"]),
    ("Bouc-Wen n < 1", ["bouc_wen"], S("transmission.n", 0.5), ["channel.transmission.n: must be >= 1", "got 0.5"]),
    ("Bouc-Wen alpha_bw > 1", ["bouc_wen"], S("transmission.alpha_bw", 1.5),
     ["channel.transmission.alpha_bw: must be in [0, 1]", "got 1.5"]),
    ("Bouc-Wen A = 0", ["bouc_wen"], S("transmission.A", 0.0), ["channel.transmission.A: must be > 0"]),
    ("hardware preset, negative force limit", "hardware", S("actuator.force_limit_N", -1.0),
     ["channel.actuator.force_limit_N: must be >= 0"]),
    ("hardware preset, fractional latency", "hardware", S("sensing.latency_samples", 0.5),
     ["channel.sensing.latency_samples: must be a whole number >= 0"]),
    # the stages themselves
    ("unknown stage", ["actuator", "nope"], [], ["base.channel", "unknown stage 'nope'", "bouc_wen"]),
    ("unknown preset", "nope", [], ["base.channel", "unknown preset or stage 'nope'", "hardware"]),
    ("two transmission stages", ["play", "bouc_wen"], [], ["base.channel", "at most one transmission stage", "play, bouc_wen"]),
    ("one stage twice", ["play", "play"], [], ["base.channel", "at most one transmission stage"]),
    ("not a list of names", ["play", 3], [], ["base.channel", "preset name or a list of stage names"]),
    # a leaf of a stage the channel does not run
    ("transmission leaf set without a transmission", ["actuator", "capstan"], S("transmission.half_width_N", 0.1),
     ["base.set", "'channel.transmission.half_width_N'", "does not run", "stages: actuator, capstan"]),
    ("sheath leaf set without a sheath", ["actuator"], S("sheath.wrap_rad", 1.0),
     ["'channel.sheath.wrap_rad'", "does not run"]),
    ("sensing leaf set without a channel", None, S("sensing.latency_samples", 1),
     ["'channel.sensing.latency_samples'", "does not run", "stages: none"]),
    ("transmission leaf set on the ideal preset", "ideal", S("transmission.half_width_N", 0.1),
     ["'channel.transmission.half_width_N'", "does not run"]),
]


@pytest.mark.parametrize("spec,sets,expected", [c[1:] for c in FIXED], ids=[c[0] for c in FIXED])
def test_sweep_refuses_bad_fixed_channel_values(tmp_path, capsys, no_run, spec, sets, expected):
    refused(tmp_path, capsys, sweep.main, [definition(tmp_path, spec), *sets], *expected)


# (id, [base] channel, axis leaf, axis values, [base.set] leaves, texts)
SWEPT = [
    ("negative half-width", ["play"], "channel.transmission.half_width_N", [-0.1, 0.1], {},
     ["channel.transmission.half_width_N: must be >= 0", "values from -0.1 to 0.1"]),
    ("negative time constant", ["actuator"], "channel.actuator.time_constant_s", [1e-3, -1e-3], {},
     ["channel.actuator.time_constant_s: must be >= 0"]),
    ("rate limit with one zero time constant", ["actuator"], "channel.actuator.time_constant_s", [0.0, 1e-3],
     {"channel.actuator.rate_limit_N_s": 50.0}, ["channel.actuator.rate_limit_N_s:", "time_constant_s > 0"]),
    ("negative wrap", ["capstan"], "channel.sheath.wrap_rad", [3.0, -3.0], {}, ["channel.sheath.wrap_rad: must be >= 0"]),
    ("backlash-like c_h <= b_h", ["backlash_like"], "channel.transmission.c_h", [2.0, 0.3], {},
     ["channel.transmission.c_h: must be > b_h"]),
    ("Bouc-Wen alpha_bw > 1", ["bouc_wen"], "channel.transmission.alpha_bw", [0.5, 1.5], {},
     ["channel.transmission.alpha_bw: must be in [0, 1]"]),
    ("Bouc-Wen n < 1", ["bouc_wen"], "channel.transmission.n", [1.0, 0.5], {}, ["channel.transmission.n: must be >= 1"]),
    ("sheath leaf swept without a sheath", ["actuator"], "channel.sheath.wrap_rad", [0.0, 1.0], {},
     ["axis", "'channel.sheath.wrap_rad'", "does not run"]),
    ("transmission leaf swept without a transmission", ["actuator", "capstan"], "channel.transmission.half_width_N",
     [0.0, 0.1], {}, ["channel.transmission.half_width_N"]),
    ("transmission leaf swept without a channel", None, "channel.transmission.half_width_N", [0.0, 0.1], {},
     ["channel.transmission.half_width_N"]),
    ("a leaf of another transmission", ["bouc_wen"], "channel.transmission.half_width_N", [0.0, 0.1], {},
     ["channel.transmission.half_width_N", "alpha_bw"]),
]


@pytest.mark.parametrize("spec,leaf,values,fixed,expected", [c[1:] for c in SWEPT], ids=[c[0] for c in SWEPT])
def test_sweep_refuses_bad_swept_channel_values(tmp_path, capsys, no_run, spec, leaf, values, fixed, expected):
    refused(tmp_path, capsys, sweep.main, [definition(tmp_path, spec, leaf, values, fixed)], *expected)


def test_sweep_says_the_swept_transmission_stage_is_not_run(tmp_path, capsys, no_run):
    refused(tmp_path, capsys, sweep.main, [definition(tmp_path, ["actuator"], "channel.transmission.half_width_N")],
            "'channel.transmission.half_width_N'", "does not run")


@pytest.mark.parametrize("leaf,values", [("channel.sensing.period_samples", [0, 1]),
                                         ("channel.sensing.latency_samples", [0.5, 1]),
                                         ("channel.sensing.latency_samples", [-1, 1])], ids=str)
def test_sweep_refuses_bad_swept_sensing_values(tmp_path, capsys, no_run, leaf, values):
    refused(tmp_path, capsys, sweep.main, [definition(tmp_path, ["sensing"], leaf, values)], leaf, "whole number")


# Overrides of the shipped channel sweeps; every one is invalid (the trap catches one that is not).
SHIPPED = [
    ("transmission_grid", ["--set", "axis.channel.transmission.half_width_N.linspace=[-0.1, 0.3, 4]"],
     ["transmission_grid.toml", "channel.transmission.half_width_N: must be >= 0"]),
    ("transmission_grid", S("sheath.friction_coefficient", -0.1), ["channel.sheath.friction_coefficient: must be >= 0"]),
    ("transmission_grid", ["--set", 'base.channel=["capstan", "play", "bouc_wen"]'], ["at most one transmission stage"]),
    ("actuator_grid", S("actuator.rate_limit_N_s", -1.0), ["channel.actuator.rate_limit_N_s: must be >= 0"]),
    ("actuator_grid", S("transmission.half_width_N", 0.1), ["'channel.transmission.half_width_N'", "does not run"]),
    ("sensing_grid", S("actuator.time_constant_s", 1e-3), ["'channel.actuator.time_constant_s'", "does not run"]),
    ("hardware_monte_carlo", ["--set", "axis.channel.transmission.half_width_N.uniform=[-0.2, 0.2]"],
     ["channel.transmission.half_width_N: must be >= 0"]),
    ("hardware_monte_carlo", S("actuator.rate_limit_N_s", -1.0), ["channel.actuator.rate_limit_N_s: must be >= 0"]),
    ("hardware_monte_carlo", ["--set", 'base.channel=["actuator", "capstan", "sensing"]'],
     ["channel.transmission.half_width_N"]),
]


@pytest.mark.parametrize("name,sets,expected", SHIPPED, ids=[f"{c[0]}-{i}" for i, c in enumerate(SHIPPED)])
def test_shipped_channel_sweeps_refuse_bad_overrides(tmp_path, capsys, no_run, name, sets, expected):
    refused(tmp_path, capsys, sweep.main, [name, *sets], *expected)


# ----------------------------------------------------------------------------- tabjax paper

def test_paper_refuses_an_unknown_channel(tmp_path, capsys, no_run):
    refused(tmp_path, capsys, paper.main, ["--channel", "nope"], "--channel", "'nope'", "hardware")


def test_paper_lists_the_channels(capsys):
    assert cli.main_wrapper(paper.main, ["--list"]) == 0
    captured = capsys.readouterr()
    names = [line.split()[0] for line in captured.out.splitlines() if line.strip()]
    assert {"hardware", "ideal"} <= set(names) and set(names) == set(channel_presets.PRESETS)
    assert not captured.err


@pytest.mark.slow
def test_the_command_lines_as_subprocesses(tmp_path):
    """The same refusals through ``python -m``: what a user sees (both at once)."""
    path = definition(tmp_path, ["actuator"])
    procs = [subprocess.Popen([sys.executable, "-m", f"tabjax.{module}", *args, "--out", str(tmp_path / "out")],
                              cwd=ROOT, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for module, args in [("sweep", [str(path), *S("actuator.time_constant_s", -1)]),
                                  ("paper", ["--channel", "nope"])]]
    (sweep_out, sweep_err), (paper_out, paper_err) = [p.communicate(timeout=120) for p in procs]
    for proc, out, err in [(procs[0], sweep_out, sweep_err), (procs[1], paper_out, paper_err)]:
        assert proc.returncode == 2 and err.count("\n") == 1 and "Traceback" not in err and not out.strip(), err
    assert "channel.actuator.time_constant_s: must be >= 0" in sweep_err
    assert "--channel: unknown input channel 'nope'" in paper_err
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- the library

SETTINGS = Settings(control_period_s=T, plant_step_s=T)


def preset(stages, **slots):
    """A ChannelPreset running ``stages`` with the given parameter slots (defaults elsewhere)."""
    return ChannelPreset(name="bad", description="a bad channel", stages=tuple(stages),
                         params=channel.default_params()._replace(**slots))


HARDWARE = channel_presets.HARDWARE
LIBRARY = [
    ("negative time constant", preset(["actuator"], actuator=ActuatorParams(time_constant_s=-1e-3)),
     ["channel.actuator.time_constant_s", ">= 0"]),
    ("negative force limit", preset(["actuator"], actuator=ActuatorParams(force_limit_N=-1.0)),
     ["channel.actuator.force_limit_N", ">= 0"]),
    ("negative rate limit", preset(["actuator"], actuator=ActuatorParams(time_constant_s=1e-3, rate_limit_N_s=-1.0)),
     ["channel.actuator.rate_limit_N_s", ">= 0"]),
    ("rate limit without lag", preset(["actuator"], actuator=ActuatorParams(rate_limit_N_s=50.0)),
     ["channel.actuator.rate_limit_N_s", "time_constant_s > 0"]),
    ("negative half-width", preset(["play"], transmission=PlayParams(half_width_N=-0.1)),
     ["channel.transmission.half_width_N", ">= 0"]),
    ("NaN half-width", preset(["play"], transmission=PlayParams(half_width_N=float("nan"))),
     ["channel.transmission.half_width_N", "finite"]),
    ("negative wrap", preset(["capstan"], sheath=CapstanParams(wrap_rad=-1.0)), ["channel.sheath.wrap_rad", ">= 0"]),
    ("zero smoothing rate", preset(["capstan"], sheath=CapstanParams(smoothing_rate_rad_s=0.0)),
     ["channel.sheath.smoothing_rate_rad_s", "> 0"]),
    ("non-integer latency", preset(["sensing"], sensing=SensingParams(latency_samples=1.5)),
     ["channel.sensing.latency_samples", "whole number >= 0"]),
    ("sensing period 0", preset(["sensing"], sensing=SensingParams(period_samples=0)),
     ["channel.sensing.period_samples", "whole number >= 1"]),
    ("sensing period 1.5", preset(["sensing"], sensing=SensingParams(period_samples=1.5)),
     ["channel.sensing.period_samples", "whole number >= 1"]),
    ("backlash-like c_h <= b_h", preset(["backlash_like"], transmission=BacklashLikeParams(c_h=0.4, b_h=0.5)),
     ["channel.transmission.c_h", "> b_h"]),
    ("Bouc-Wen n < 1", preset(["bouc_wen"], transmission=BoucWenParams(n=0.5)), ["channel.transmission.n", ">= 1"]),
    ("Bouc-Wen alpha_bw > 1", preset(["bouc_wen"], transmission=BoucWenParams(alpha_bw=1.5)),
     ["channel.transmission.alpha_bw", "[0, 1]"]),
    ("hardware with a negative half-width",
     dataclasses.replace(HARDWARE, params=HARDWARE.params._replace(transmission=PlayParams(-0.05))),
     ["channel.transmission.half_width_N", ">= 0"]),
    ("unknown stage name", "nope", ["channel", "'nope'", "hardware", "bouc_wen"]),
    ("unknown stage in a list", ["play", "nope"], ["channel", "unknown stage 'nope'"]),
    ("two transmission stages", ["play", "bouc_wen"], ["channel", "at most one transmission stage", "play, bouc_wen"]),
    ("a preset of two transmission stages", preset(["play", "bouc_wen"], transmission=PlayParams()),
     ["at most one transmission stage"]),
    ("a preset of an unknown stage", preset(["nope"]), ["unknown stage 'nope'"]),
]


def _one_line(info, expected):
    message = str(info.value)
    assert "\n" not in message, message
    for text in expected:
        assert text in message, message


@pytest.mark.parametrize("spec,expected", [c[1:] for c in LIBRARY], ids=[c[0] for c in LIBRARY])
def test_build_refuses_bad_channel_values(spec, expected):
    with pytest.raises(ValueError) as info:
        tabjax.build("tracking_step", "afsmc", SETTINGS, channel=spec, final_time_s=0.05)
    _one_line(info, expected)


def test_build_names_the_latency_leaf_when_negative():
    with pytest.raises(ValueError) as info:
        tabjax.build("tracking_step", "afsmc", SETTINGS, channel=preset(["sensing"], sensing=SensingParams(latency_samples=-1)),
                     final_time_s=0.05)
    _one_line(info, ["channel.sensing.latency_samples"])


def test_build_refuses_a_preset_whose_parameters_are_another_stages():
    with pytest.raises(ValueError) as info:
        tabjax.build("tracking_step", "afsmc", SETTINGS, channel=preset(["play"], transmission=BoucWenParams()),
                     final_time_s=0.05)
    _one_line(info, ["channel.transmission", "PlayParams", "BoucWenParams"])


def test_build_fills_an_empty_slot_with_its_stages_defaults():
    cfg, params = tabjax.build("tracking_step", "afsmc", SETTINGS, channel=preset(["play"], transmission=()),
                               final_time_s=0.05)
    assert cfg.channel == ("play",) and params.channel.transmission == PlayParams()


BATCHED = [
    ("Bouc-Wen A <= 0", ["bouc_wen"], {"channel.transmission.A": [1.0, -1.0]}, ["channel.transmission.A", "> 0"]),
    ("Bouc-Wen alpha_bw > 1", ["bouc_wen"], {"channel.transmission.alpha_bw": [0.5, 1.5]},
     ["channel.transmission.alpha_bw", "[0, 1]"]),
    ("negative force limit", ["actuator"], {"channel.actuator.force_limit_N": [1.0, -1.0]},
     ["channel.actuator.force_limit_N", ">= 0"]),
    ("a leaf of another stage", ["play"], {"channel.transmission.A": [1.0, 2.0]}, ["A"]),
]
# (a latency beyond the config's line is not refused: simulate_batch lengthens the line to the
# batch's largest value, tests/sim/test_validation.py)


@pytest.mark.parametrize("stages,batched,expected", [c[1:] for c in BATCHED], ids=[c[0] for c in BATCHED])
def test_simulate_batch_refuses_bad_channel_values_before_compiling(stages, batched, expected):
    cfg, params = tabjax.build("tracking_step", "afsmc", SETTINGS, channel=stages, final_time_s=0.05)
    with pytest.raises(ValueError) as info:
        tabjax.simulate_batch(cfg, params, {k: np.asarray(v) for k, v in batched.items()})
    _one_line(info, expected)


def test_simulate_batch_refuses_a_batch_of_fractional_latencies():
    cfg, params = tabjax.build("tracking_step", "afsmc", SETTINGS, channel=["sensing"], final_time_s=0.05)
    with pytest.raises(ValueError) as info:
        tabjax.simulate_batch(cfg, params, {"channel.sensing.latency_samples": np.array([0.5, 1.0])})
    _one_line(info, ["channel.sensing.latency_samples"])


# ----------------------------------------------------------------------------- failing stages

@pytest.mark.slow
def test_a_stage_that_breaks_one_rollout_is_flagged_and_harms_no_other():
    """Two Bouc-Wen transmissions that throw the tip out among three normal ones: a purely
    hysteretic one (alpha_bw = 0) with A = 1e6, whose z jumps to its bound A / (beta + gamma) =
    2e5 N, and an unbounded one (beta = gamma = 0) with A = 1e308, whose force overflows. Their
    status says so, every number stays finite but what they never reached (NaN), and the normal members equal the same batch
    without the broken ones."""
    cfg, params = tabjax.build("tracking_step", "afsmc", SETTINGS, channel=["bouc_wen"], final_time_s=0.05)
    batched = {"channel.transmission.A": np.array([1.0, 1e6, 0.5, 1e308, 2.0]),
               "channel.transmission.alpha_bw": np.array([0.8, 0.0, 0.8, 0.0, 0.8]),
               "channel.transmission.beta": np.array([2.5, 2.5, 2.5, 0.0, 2.5]),
               "channel.transmission.gamma": np.array([2.5, 2.5, 2.5, 0.0, 2.5])}
    normal, broken = np.array([0, 2, 4]), np.array([1, 3])
    mixed = tabjax.simulate_batch(cfg, params, batched)
    alone = tabjax.simulate_batch(cfg, params, {k: v[normal] for k, v in batched.items()})

    status = [STATUS_NAMES[int(s)] for s in np.asarray(mixed.status)]
    assert all(status[i] in ("diverged", "left_model", "nonfinite") for i in broken), status
    assert [status[i] for i in normal] == ["ok"] * 3, status
    assert [STATUS_NAMES[int(s)] for s in np.asarray(alone.status)] == ["ok"] * 3
    for name, values in {**mixed.metrics, **mixed.diagnostics}.items():
        values = np.asarray(values)
        if name in UNREACHED:  # what the broken members never reached is missing, not a number
            assert np.all(np.isfinite(values[normal])) and np.all(np.isnan(values[broken])), (name, values)
        else:
            assert np.all(np.isfinite(values)), (name, values)
    for values in (mixed.final_flow.alpha, mixed.final_flow.alpha_dot):
        assert np.all(np.isfinite(np.asarray(values)))
    assert set(mixed.metrics) == set(alone.metrics)
    for name in mixed.metrics:
        np.testing.assert_allclose(np.asarray(mixed.metrics[name])[normal], np.asarray(alone.metrics[name]),
                                   rtol=1e-12, atol=0, err_msg=name)

    # the sweep statistics (tabjax.report.stats, what summary.json holds): finite, over the ok rollouts only
    def summary(result, names):
        return stats.summarize(np.array(names), {k: np.asarray(v) for k, v in result.metrics.items()})

    with_broken, without = summary(mixed, status), summary(alone, ["ok"] * 3)
    assert with_broken["count"] == 5 and with_broken["valid"] == 3 and sum(with_broken["failures"].values()) == 2
    for name, described in with_broken["metrics"].items():
        for key, value in described.items():
            assert value is not None and np.isfinite(value), (name, key, value)
            assert value == pytest.approx(without["metrics"][name][key], rel=1e-12, abs=1e-300), (name, key)
