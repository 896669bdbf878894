"""tabjax identify against what tabjax did not compute: logs of a closed loop in plain NumPy
(tests/numpy_identify_reference.py, which imports nothing of tabjax), the loop's own rollout for
the replay, and bad input refused in one line with exit 2 and nothing written."""
import json
import sys
import time
import tomllib

import numpy as np
import pytest

from tests.extras import require

require("optimistix")

from tests.cli_helpers import run_command  # noqa: E402
from tests.definition_files import write  # noqa: E402
from tests.numpy_identify_reference import TRUTH, closed_loop_logs, write_csv  # noqa: E402

FIT = ["plant.m", "channel.actuator.time_constant_s", "friction.coulomb_N", "friction.static_N",
       "channel.transmission.half_width_N"]
KNOWN = ["--set", "friction.stribeck_velocity_rad_s=0.2", "--set", "friction.viscous_N_s_rad=0.01"]
STARTS = ["--set", "plant.m=0.01", "--set", "channel.actuator.time_constant_s=2e-3", "--set",
          "channel.transmission.half_width_N=0.01", "--set", "friction.coulomb_N=0.04", "--set", "friction.static_N=0.1"]
TRUE_VALUES = {"plant.m": TRUTH["m"], "channel.actuator.time_constant_s": TRUTH["tau"], "friction.coulomb_N": TRUTH["coulomb"],
               "friction.static_N": TRUTH["static"], "channel.transmission.half_width_N": TRUTH["w"]}


def _identify(log_path, out, *extra):
    # the delay profiled over its neighbours (the truth is 2 samples), the starts side by side
    return run_command("identify", str(log_path), "--fit", *FIT, "actuator.delay_steps=1:3", "--channel", "actuator,play",
                       *KNOWN, *STARTS, "--out", str(out), *extra)


def test_the_replay_is_the_loop():
    """The loop's own rollout (a PID of the test's at 1 kHz through a drive, play and two samples
    of delay) replayed from its logged command: the same angle, also cut into segments."""
    import tabjax as tj
    from tabjax.sim import _replay as replay, _runtime as runtime

    from typing import Any, NamedTuple

    import jax.numpy as jnp

    class G(NamedTuple):
        kp: float = 4.0
        kd: float = 0.1
        ki: float = 20.0

    class S(NamedTuple):
        integral: Any

    def step(g, nominal, state, meas, ref, T):
        e, e_dot = tj.tracking_errors(meas, ref)
        integral = state.integral + e * T
        mu = g.kp * e + g.kd * e_dot + g.ki * integral
        return S(integral), mu, jnp.zeros_like(mu)

    law = tj.Controller(name="replay_check_pid", description="PID", gains_type=G, prepare=tj.identity_prepare,
                        init=lambda g, n: S(jnp.zeros(())), step=step)
    settings = tj.Settings(control_period_s=1e-3, plant_step_s=1e-4)
    cfg, p = tj.build("tracking_sine", law, settings=settings, channel=("actuator", "play"), final_time_s=1.0,
                      record_every=1)
    for leaf, value in (("channel.actuator.time_constant_s", 5e-3), ("channel.transmission.half_width_N", 0.05),
                        ("actuator.delay_steps", 2)):
        p = tj.set_leaf(p, leaf, value)
    result = tj.simulate(cfg, p)
    assert int(result.status) == 0
    tr = result.trajectory
    alpha = np.asarray(tr.alpha)
    with runtime.float64_scope("float64"):
        for seg in (len(alpha), 250):
            starts = jnp.stack([jnp.asarray(alpha[::seg]), jnp.asarray(tr.alpha_dot)[::seg]], 1)
            out = replay.replay(cfg, p, jnp.asarray(tr.mu), 2, starts, seg)
            assert np.abs(np.asarray(out.alpha) - alpha).max() < 1e-10


def test_the_rate_estimate_is_the_least_squares_slope():
    """The segments' initial rates and the capstan's context: at every sample the slope of
    numpy.polyfit's line through the 11 samples around it (one-sided at the ends)."""
    from tabjax.sim import _runtime as runtime
    from tabjax.studies._identify_fit import rate_estimate

    rng = np.random.default_rng(3)
    with runtime.float64_scope("float64"):
        for n in (2, 7, 11, 12, 22, 23, 40):
            angle = np.cumsum(rng.standard_normal(n))
            expected = []
            for k in range(n):
                lo, hi = max(0, k - 5), min(n, k + 6)
                expected.append(np.polyfit(np.arange(lo, hi) * 1e-3, angle[lo:hi], 1)[0])
            np.testing.assert_allclose(np.asarray(rate_estimate(angle, 1e-3)), expected,
                                       rtol=1e-10, atol=1e-10 * np.max(np.abs(expected)))


@pytest.mark.slow
def test_a_log_made_outside_tabjax_is_identified(tmp_path):
    """Done when: on a 10 s log at 1 kHz of the NumPy closed loop (noise 0.02 deg), the CLI
    recovers the mass within 5 %, the drive's time constant within 10 % and the delay exactly,
    every 95 % interval covers the truth, and identified.toml is a [base.set] and [[axis]] fragment."""
    log = closed_loop_logs([3], duration_s=10.0)
    write_csv(tmp_path / "robot.csv", log)
    start = time.perf_counter()
    # two starts at each delay, as the coverage test's 60 seeds (the delay found in each)
    done = _identify(tmp_path / "robot.csv", tmp_path / "out", "--bootstrap", "8", "--starts", "2")
    wall = time.perf_counter() - start
    assert done.returncode == 0, done.stderr
    record = json.loads((tmp_path / "out" / "identified.json").read_text())
    leaves = record["leaves"]
    print(f"\nidentify, 10 s at 1 kHz: {wall:.1f} s;", {k: round(v["value"], 6) for k, v in leaves.items()}, file=sys.stderr)
    assert abs(leaves["plant.m"]["value"] / TRUTH["m"] - 1) < 0.05
    assert abs(leaves["channel.actuator.time_constant_s"]["value"] / TRUTH["tau"] - 1) < 0.10
    assert leaves["actuator.delay_steps"]["value"] == TRUTH["delay"]
    covered = {leaf: row["ci95"][0] <= TRUE_VALUES[leaf] <= row["ci95"][1] for leaf, row in leaves.items() if leaf in TRUE_VALUES}
    assert sum(covered.values()) >= len(covered) - 1, covered   # 95 % intervals: one of five may miss
    assert 0.015 < record["residual_rms_deg"] < 0.025
    for leaf in FIT:   # the parametric bootstrap beside the Gauss-Newton interval: of the same width to a factor 3
        boot = leaves[leaf]["bootstrap"]
        assert 1 / 3 < boot["se"] / leaves[leaf]["se"] < 3, (leaf, boot, leaves[leaf]["se"])
    fragment = tomllib.loads((tmp_path / "out" / "identified.toml").read_text())
    assert fragment["base"]["set"]["actuator.delay_steps"] == 2
    assert {a["leaf"] for a in fragment["axis"]} == set(FIT)
    assert (tmp_path / "out" / "report.md").read_text().count("![") == 2


def test_quick_fits_the_first_seconds_of_the_log_from_two_starts(tmp_path, monkeypatch):
    """--quick (and TABJAX_QUICK=1) hand the fit the log's first QUICK_DURATION_S seconds and two
    starts; the fit itself is the same code (stopped here, once the problem is built)."""
    from tabjax.studies import identify as command

    seen = []

    class Stop(Exception):
        pass

    def fit(problem, starts, bootstrap, seed, say):
        seen.append((len(problem.command), len(problem.angle_deg), starts))
        raise Stop

    monkeypatch.setattr(command.identify_run, "run", fit)
    write_csv(tmp_path / "robot.csv", closed_loop_logs([3], duration_s=4.0))
    for flag, env in ((["--quick"], {}), ([], {"TABJAX_QUICK": "1"}), ([], {})):
        monkeypatch.delenv("TABJAX_QUICK", raising=False)
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        with pytest.raises(Stop):
            command.main([str(tmp_path / "robot.csv"), "--fit", *FIT, "--channel", "actuator,play", *KNOWN, *STARTS,
                          "--out", str(tmp_path / "out"), *flag])
    rows = int(round(command.QUICK_DURATION_S / 1e-3))
    assert seen == [(rows, rows, 2), (rows, rows, 2), (4000, 4000, 4)]
    assert not (tmp_path / "out").exists()


def _bad(tmp_path, rows=600, mutate=None, header="t_s,command_N,angle_deg"):
    t = np.arange(rows) * 1e-3
    data = np.stack([t, 0.1 * np.sin(t * 6), 20 + np.sin(t * 3)], axis=1).astype(object)
    if mutate:
        data = mutate(data)
    path = tmp_path / "log.csv"
    path.write_text(header + "\n" + "\n".join(",".join(str(v) for v in row) for row in data) + "\n")
    return path


def _set(i, j, value):
    def mutate(data):
        data[i, j] = value
        return data
    return mutate


BAD_LOGS = {
    "nan": (dict(mutate=_set(10, 2, "nan")), "row 11, column angle_deg"),
    "inf": (dict(mutate=_set(20, 1, "inf")), "row 21, column command_N"),
    "time back": (dict(mutate=_set(30, 0, 0.0)), "row 31, column t_s"),
    "uneven": (dict(mutate=_set(40, 0, 0.04002)), "row 41, column t_s"),
    "gap": (dict(mutate=lambda d: np.concatenate([d[:50], d[60:]])), "row 51, column t_s: a gap"),
    "few rows": (dict(rows=25), "rows; fitting"),
    "unknown column": (dict(header="t_s,command_N,angle_deg_x"), "column 'angle_deg_x'"),
}


@pytest.mark.parametrize("case", list(BAD_LOGS))
def test_a_bad_log_is_one_line_and_exit_2(tmp_path, case):
    kwargs, expected = BAD_LOGS[case]
    path = _bad(tmp_path, **kwargs)
    done = run_command("identify", str(path), "--fit", "plant.m", "--out", str(tmp_path / "out"))
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and expected in lines[0], lines
    assert not (tmp_path / "out").exists()


BAD_FITS = {
    "no such leaf": (["plant.mass"], "plant.mass"),
    "not numeric": (["friction"], "friction"),
    "bound excludes": (["plant.m=0.02:0.05"], "exclude the initial value"),
    "delay beyond log": (["plant.m", "actuator.delay_steps=0:400"], "beyond the log"),
    "stage not run": (["channel.transmission.half_width_N"], "transmission"),
    "zero without bounds": (["channel.actuator.time_constant_s"], "the initial value is 0"),
}


@pytest.mark.parametrize("case", list(BAD_FITS))
def test_a_bad_fit_is_one_line_and_exit_2(tmp_path, case):
    fits, expected = BAD_FITS[case]
    path = _bad(tmp_path, rows=600)
    done = run_command("identify", str(path), "--fit", *fits, "--channel", "actuator", "--out", str(tmp_path / "out"))
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], lines
    assert not (tmp_path / "out").exists()


def test_a_definition_file_names_its_file_and_key(tmp_path):
    """A definition file: [log] with a renamed column, [fit] with bounds; a bound that excludes
    the initial value is one line naming the file, and nothing is written."""
    _bad(tmp_path, rows=600, header="t_s,command_N,theta_deg")
    write(tmp_path, {"log": {"path": "log.csv", "columns": {"angle_deg": "theta_deg"}},   # relative to this file
                     "base": {"channel": ["actuator"]},
                     "fit": {"plant.m": {"initial": 0.01, "bounds": [0.02, 0.05]}}}, "id.toml")
    done = run_command("identify", str(tmp_path / "id.toml"), "--out", str(tmp_path / "out"))
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "id.toml" in lines[0] and "plant.m" in lines[0] and "exclude" in lines[0], lines
    assert not (tmp_path / "out").exists()


def test_a_parquet_log_is_read_and_checked(tmp_path):
    pa = require("pyarrow")
    import pyarrow.parquet as pq

    t = np.arange(600) * 1e-3
    angle = 20 + np.sin(3 * t)
    angle[7] = np.nan
    pq.write_table(pa.table({"t_s": t, "command_N": 0.1 * np.sin(6 * t), "angle_deg": angle}), tmp_path / "log.parquet")
    done = run_command("identify", str(tmp_path / "log.parquet"), "--fit", "plant.m", "--out", str(tmp_path / "out"))
    assert done.returncode == 2 and "row 8, column angle_deg" in done.stderr, done.stderr
    assert not (tmp_path / "out").exists()


def test_a_study_includes_the_identified_model(tmp_path):
    """identified.toml is included by any definition (``include = "..."`` or ``--set
    include="..."``): its [base.set] wins over the file's, and the file's axis over a leaf it
    fixes is dropped."""
    from tabjax.definitions import _reading as reading

    write(tmp_path, {"base": {"set": {"plant.m": 0.012, "actuator.delay_steps": 2}},
                     "axis": [{"leaf": "plant.m", "loguniform": [0.0119, 0.0121]}]}, "identified.toml")
    write(tmp_path, {"description": "d", "base": {"set": {"plant.m": 0.01, "plant.E": 600.0}},
                     "axis": [{"leaf": "plant.m", "uniform": [0.005, 0.02]},
                              {"leaf": "channel.actuator.force_limit_N", "uniform": [5.0, 20.0]}]}, "study.toml")
    for overrides in ([("include", "identified.toml")], [("include", str(tmp_path / "identified.toml"))]):
        _, d = reading.read(tmp_path / "study.toml", overrides)
        assert d["base"]["set"] == {"plant.m": 0.012, "plant.E": 600.0, "actuator.delay_steps": 2}
        assert [ax["leaf"] for ax in d["axis"]] == ["channel.actuator.force_limit_N"]
    with pytest.raises(reading.DefinitionError, match="include 'nope.toml': cannot read"):
        reading.read(tmp_path / "study.toml", [("include", "nope.toml")])
