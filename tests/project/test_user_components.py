"""A user's controller, friction family and channel stage from outside the package.

Each test writes the user's files into a temporary directory that is not on tabjax's path and
names them the three ways a user can: by file reference in a definition (relative to the
definition file), as objects in Python, and as an installed plugin (a distribution's entry
points). The sweep, the bad references and the plugin run as users run them, in a subprocess
from another working directory; tune, worst and margins on the user's law run in this process
(``cli_helpers.run_command``, from the user's directory), on the same loading code.
"""
import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import tabjax
from cli_helpers import run_command
from definition_files import DROP, edit, tiny_base, write
from user_components import SWEEP, write_components

def _run(command, *args, cwd, env=None, timeout=600):
    """``python -m tabjax.<command>`` from ``cwd`` (not the repository: the user's own directory)."""
    environment = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-m", f"tabjax.{command}", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env=environment, timeout=timeout)


@pytest.fixture(scope="module")
def user_dir(tmp_path_factory):
    """The user's project: their components under components/, their definitions beside it."""
    root = tmp_path_factory.mktemp("user_project")
    write_components(root / "components")
    return root


@pytest.fixture(scope="module")
def user_sweep(user_dir):
    """The user's sweep run from the command line (a subprocess, from another working directory):
    (its process, its output directory). Every test that reads the sweep's output asks for this
    fixture, so that each runs alone too (the sweep runs once per module)."""
    definition = write(user_dir, SWEEP, "mine.toml")
    out = user_dir / "out_sweep"
    return _run("sweep", definition, "--out", out, cwd=user_dir.parent), out


def test_sweep_runs_a_users_controller_friction_and_stage_from_a_definition(user_sweep):
    proc, out = user_sweep
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert len(rows) == 6 and {r["controller"] for r in rows} == {"pd_tde"}
    assert {float(r["gains.kp"]) for r in rows} == {2.0, 4.0, 6.0}
    assert all(r["status"] == "ok" for r in rows)
    manifest = json.loads((out / "manifest.json").read_text())
    origin = json.dumps(manifest)
    assert "my_laws.py:PD_TDE" in origin and "sha256" in origin and "my_friction.py:COULOMB" in origin


@pytest.fixture(scope="module", autouse=True)
def _importable(user_dir):
    """The test process imports the user's modules by name too (to compare the CLI's numbers
    with the Python API's, on the same objects)."""
    import importlib.util

    for module, file in (("my_laws_for_test", "my_laws.py"), ("my_friction_for_test", "my_friction.py"),
                         ("my_stage_for_test", "my_stage.py")):
        spec = importlib.util.spec_from_file_location(module, user_dir / "components" / file)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[module] = mod
        spec.loader.exec_module(mod)
    yield
    for module in ("my_laws_for_test", "my_friction_for_test", "my_stage_for_test"):
        sys.modules.pop(module, None)


def test_the_command_line_and_python_give_the_same_numbers(user_sweep):
    """The sweep's row (kp = 4, w = 0.05) is tabjax.build + simulate on the objects themselves."""
    import my_friction_for_test
    import my_laws_for_test
    import my_stage_for_test

    proc, out = user_sweep
    assert proc.returncode == 0, proc.stderr
    row = next(r for r in csv.DictReader(open(out / "metrics.csv"))
               if float(r["gains.kp"]) == 4.0 and float(r["channel.transmission.half_width_N"]) == 0.05)
    import dataclasses

    exp = dataclasses.replace(tabjax.EXPERIMENTS["tracking_step"], friction=my_friction_for_test.COULOMB)
    cfg, params = tabjax.build(exp, my_laws_for_test.PD_TDE, final_time_s=0.6,
                               channel=["actuator", my_stage_for_test.DEADZONE])
    assert cfg.controller == "pd_tde" and cfg.friction == "smooth_coulomb" and cfg.channel == ("actuator", "dead_zone")
    assert params.timing.control_period_s == 2e-5  # the law's declared settings
    params = tabjax.set_leaf(params, "gains.kp", 4.0)
    params = tabjax.set_leaf(params, "channel.transmission.half_width_N", 0.05)
    params = tabjax.set_leaf(params, "channel.actuator.time_constant_s", 1e-4)
    result = tabjax.simulate(cfg, params)
    for name in ("itae", "iae", "tv_u", "settling_time_s"):
        got, want = float(row[name]), float(result.metrics[name])
        assert abs(got - want) <= 1e-9 * max(abs(want), 1e-12), (name, got, want)


def test_a_law_without_settings_runs_sampled_at_the_proposed_controllers_period():
    import my_laws_for_test

    cfg, params = tabjax.build("tracking_step", my_laws_for_test.PLAIN, final_time_s=0.1)
    assert cfg.loop == "sampled" and params.timing.control_period_s == 1e-5 == tabjax.PAPER_SETTINGS["afsmc"].control_period_s


def test_a_users_gains_are_leaves_one_program_serves_any_value():
    import my_laws_for_test
    from tabjax.sim import _batch as batch
    from tabjax.sim._loop import rollout

    cfg, params = tabjax.build("tracking_step", my_laws_for_test.PLAIN, final_time_s=0.05)
    first = tabjax.simulate_batch(cfg, params, {"gains.kp": np.array([1.0, 3.0, 9.0])})
    assert len(set(np.round(np.asarray(first.metrics["itae"]), 12))) == 3  # the gain moved the result
    size = batch.run_batch._cache_size(), rollout._cache_size()
    again = tabjax.simulate_batch(cfg, params, {"gains.kp": np.array([2.0, 4.0, 8.0])})
    single = [float(tabjax.simulate(cfg, tabjax.set_leaf(params, "gains.kp", k)).metrics["itae"]) for k in (2.0, 5.0)]
    assert (batch.run_batch._cache_size(), rollout._cache_size()) == (size[0], size[1] + 1)  # one rollout program
    assert abs(single[0] - float(again.metrics["itae"][0])) <= 1e-12 * single[0] and single[0] != single[1]


@pytest.mark.slow
def test_tune_worst_and_margins_run_a_users_controller(user_dir):
    write(user_dir, {
        "description": "tune the user's PD gains", "controller": "components/my_laws.py:PD_TDE",
        "base": tiny_base(0.4),
        "train": {"count": 2, "axis": [{"leaf": "plant.m", "relative": True, "uniform": [0.8, 1.2]}]},
        "heldout": {"count": 3, "seed": 7},
        "objective": {"metric": "itae", "overshoot_weight": 0.0},
        "params": {"tune": ["gains.kp", "gains.kd"]},
        "optimizer": {"steps": 3, "learning_rate": 0.1},
    }, "tune_mine.toml")
    out = user_dir / "out_tune"
    proc = run_command("tune", user_dir / "tune_mine.toml", "--out", out, cwd=user_dir)
    assert proc.returncode == 0, proc.stderr
    gains = json.loads((out / "gains.json").read_text())
    assert gains["controller"] == "pd_tde"
    history = list(csv.DictReader(open(out / "history.csv")))
    assert len(history) == 4 and float(history[-1]["loss"]) < float(history[0]["loss"])  # initial + 3 steps
    assert "pd_tde" in (out / "report.md").read_text()

    write(user_dir, {
        "description": "worst ITAE of the user's law over the mass", "controllers": ["components/my_laws.py:PD_TDE"],
        "base": tiny_base(0.4),
        "objective": {"metric": "itae"},
        "axis": [{"leaf": "plant.m", "relative": True, "uniform": [0.7, 1.3]}],
    }, "worst_mine.toml")
    out = user_dir / "out_worst"
    proc = run_command("worst", user_dir / "worst_mine.toml", "--out", out, "--quick", cwd=user_dir)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "worst.json").read_text()) if (out / "worst.json").exists() else None
    listing = sorted(p.name for p in out.iterdir())
    assert report is not None, listing
    assert "pd_tde" in json.dumps(report)

    write(user_dir, {
        "description": "margins of the user's law", "controllers": ["components/my_laws.py:PD_TDE"],
        "experiments": ["tracking_step"],
        "spec": {"settling_time_s": 1e9, "overshoot_deg": 1e9, "final_error_deg": 1e9},
        "base": {"final_time_s": 0.4, "dtype": "float64"},
        "search": {"points": 4, "rounds": 1},
    }, "margins_mine.toml")
    out = user_dir / "out_margins"
    proc = run_command("margins", "--definition", user_dir / "margins_mine.toml", "--out", out, "--quick", cwd=user_dir)
    assert proc.returncode == 0, proc.stderr
    margins = json.loads((out / "margins.json").read_text())
    assert "pd_tde" in json.dumps(margins)


BAD = [
    ("missing file", "components/nope.py:PD_TDE", ["no such file", "nope.py"]),
    ("missing attribute", "components/my_laws.py:NOPE", ["no attribute 'NOPE'", "my_laws.py"]),
    ("wrong type", "components/my_laws.py:NOT_A_CONTROLLER", ["is a dict, not a tabjax.Controller"]),
    ("clash with a shipped name", "components/my_laws.py:SHADOW", ["'pid' clashes with the shipped controller"]),
    ("wrong output structure", "components/my_laws.py:TWO_OUTPUTS", ["step must return (state, mu, friction_estimate)"]),
    ("state changes shape", "components/my_laws.py:GROWING_STATE", ["step's new state must have the leaf shapes"]),
    ("missing module", "no_such_package.laws:STA", ["no module named 'no_such_package'"]),
]


@pytest.mark.slow
def test_a_bad_reference_is_one_line_naming_what_and_where_and_exit_2(user_dir):
    """Each bad reference (started side by side): exit 2, one line naming the file or module and
    what was looked for, and nothing written."""
    running = []
    for label, ref, needles in BAD:
        definition = write(user_dir, edit(SWEEP, {"controllers": [ref]}), f"bad_{label.replace(' ', '_')}.toml")
        out = user_dir / f"out_bad_{label.replace(' ', '_')}"
        proc = subprocess.Popen([sys.executable, "-m", "tabjax.sweep", str(definition), "--out", str(out)], cwd=user_dir,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        running.append((label, ref, needles, definition, out, proc))
    for label, ref, needles, definition, out, proc in running:
        _, stderr = proc.communicate(timeout=300)
        lines = stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1, (label, stderr)
        assert definition.name in lines[0] and ref.split(":")[0] in lines[0], (label, lines[0])
        for needle in needles:
            assert needle in lines[0], (label, lines[0])
        assert not out.exists(), label


@pytest.mark.slow
def test_bad_friction_and_stage_references_are_one_line(user_dir):
    write(user_dir, edit(SWEEP, {"controllers": ["afsmc"], "base.friction": "components/my_friction.py:MISSING"}),
          "bad_friction.toml")
    proc = _run("sweep", user_dir / "bad_friction.toml", "--out", user_dir / "x", cwd=user_dir)
    assert proc.returncode == 2 and "base.friction" in proc.stderr and "no attribute 'MISSING'" in proc.stderr
    stage = ["actuator", "components/my_laws.py:PD_TDE"]   # a law where a stage belongs
    write(user_dir, edit(SWEEP, {"controllers": ["afsmc"], "base.channel": stage}), "bad_stage.toml")
    proc = _run("sweep", user_dir / "bad_stage.toml", "--out", user_dir / "x", cwd=user_dir)
    assert proc.returncode == 2 and "base.channel" in proc.stderr and "not a tabjax.ChannelStage" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not (user_dir / "x").exists()


PLUGIN = '''
import tabjax
from my_friction import COULOMB
from my_laws import PD_TDE
from my_stage import DEADZONE
PLUGGED = PD_TDE._replace(name="plugged_pd")
PLUGGED_FRICTION = COULOMB._replace(name="plugged_coulomb")
PLUGGED_STAGE = DEADZONE._replace(name="plugged_dead_zone")
'''


@pytest.mark.slow
def test_an_installed_plugin_is_found_by_its_entry_point_name(tmp_path):
    """A distribution on the path whose entry points (tabjax.controllers, tabjax.frictions,
    tabjax.transmissions) name a law, a friction family and a stage: the definition names them
    like shipped ones."""
    site = tmp_path / "site"
    write_components(site)
    (site / "my_plugin.py").write_text(PLUGIN)
    info = site / "my_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[tabjax.controllers]\nplugged_pd = my_plugin:PLUGGED\n"
                                           "[tabjax.frictions]\nplugged_coulomb = my_plugin:PLUGGED_FRICTION\n"
                                           "[tabjax.transmissions]\nplugged_dead_zone = my_plugin:PLUGGED_STAGE\n")
    write(tmp_path, edit(SWEEP, {"controllers": ["plugged_pd"], "base.friction": "plugged_coulomb",
                                 "base.channel": ["actuator", "plugged_dead_zone"]}), "p.toml")
    env = {"PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
    proc = _run("sweep", tmp_path / "p.toml", "--out", tmp_path / "out", cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(open(tmp_path / "out" / "metrics.csv")))
    assert {r["controller"] for r in rows} == {"plugged_pd"} and all(r["status"] == "ok" for r in rows)
    manifest = (tmp_path / "out" / "manifest.json").read_text()
    for attr in ("PLUGGED", "PLUGGED_FRICTION", "PLUGGED_STAGE"):
        assert f"plugin my_plugin:{attr} (my-plugin 0.1)" in manifest


BOTH = {
    "description": "the paper's controller and a user's PD + TDE over the actuator lag",
    "controllers": ["afsmc", "components/my_laws.py:PD_TDE"],
    "base": tiny_base(0.3, channel=["actuator"], settings={"pd_tde": {"control_period_s": 2e-5}},
                      set={"pd_tde": {"gains.kd": 0.5}}),
    "axis": [{"leaf": "channel.actuator.time_constant_s", "values": [1e-5, 1e-3]},
             {"leaf": "gains.kp", "values": [2.0, 6.0], "controllers": ["components/my_laws.py:PD_TDE"]}],
}


@pytest.mark.slow  # (subprocesses: a fresh registry, as a user's run has)
def test_an_axis_of_the_users_gain_beside_the_papers_controller(user_dir):
    """An axis with ``controllers = [...]`` varies those controllers' rows only; the others run
    their base value once per point of the other axes, the column empty. Without the key the
    file is refused with the line that names it; with the user's law dropped by --set, its
    per-controller tables are ignored."""
    definition = write(user_dir, BOTH, "both.toml")
    out = user_dir / "out_both"
    proc = _run("sweep", definition, "--out", out, cwd=user_dir)
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    mine = [r for r in rows if r["controller"] == "pd_tde"]
    paper = [r for r in rows if r["controller"] == "afsmc"]
    assert sorted((float(r["channel.actuator.time_constant_s"]), float(r["gains.kp"])) for r in mine) == [
        (1e-5, 2.0), (1e-5, 6.0), (1e-3, 2.0), (1e-3, 6.0)]
    assert sorted(float(r["channel.actuator.time_constant_s"]) for r in paper) == [1e-5, 1e-3]
    assert all(r["gains.kp"] == "" for r in paper) and all(r["status"] == "ok" for r in rows)
    # the law's rows are those of the Python API at the same values (kd fixed by its own table)
    import my_laws_for_test

    cfg, params = tabjax.build("tracking_step", my_laws_for_test.PD_TDE, final_time_s=0.3, channel=["actuator"])
    params = tabjax.set_leaf(params, "gains.kd", 0.5)
    batch = tabjax.simulate_batch(cfg, params, {"channel.actuator.time_constant_s": np.array([1e-5, 1e-5, 1e-3, 1e-3]),
                                                "gains.kp": np.array([2.0, 6.0, 2.0, 6.0])})
    by_point = {(float(r["channel.actuator.time_constant_s"]), float(r["gains.kp"])): float(r["itae"]) for r in mine}
    for i, point in enumerate([(1e-5, 2.0), (1e-5, 6.0), (1e-3, 2.0), (1e-3, 6.0)]):
        assert by_point[point] == float(batch.metrics["itae"][i])
    report = (out / "report.md").read_text()
    assert "varies the rows of `components/my_laws.py:PD_TDE` only" in report

    write(user_dir, edit(BOTH, {"axis.1.controllers": DROP}), "both.toml")
    proc = _run("sweep", definition, "--out", user_dir / "out_refused", cwd=user_dir)
    assert proc.returncode == 2 and not (user_dir / "out_refused").exists()
    assert proc.stderr.strip().splitlines() == [
        f"tabjax: error: {definition}: axis[1].leaf: afsmc has no leaf 'gains.kp'; to sweep it for the controllers "
        "that have it, add controllers = [\"components/my_laws.py:PD_TDE\"] to the axis"]

    # --set controllers=[...] drops the law: its settings and fixed-leaf tables are ignored, and
    # its axis varies nothing
    write(user_dir, BOTH, "both.toml")
    out = user_dir / "out_dropped"
    proc = _run("sweep", definition, "--out", out, "--set", 'controllers=["afsmc"]', cwd=user_dir)
    assert proc.returncode == 0, proc.stderr
    dropped = list(csv.DictReader(open(out / "metrics.csv")))
    assert [(r["controller"], r["channel.actuator.time_constant_s"]) for r in dropped] == [
        (r["controller"], r["channel.actuator.time_constant_s"]) for r in paper]
    assert [r["itae"] for r in dropped] == [r["itae"] for r in paper]   # the same rollouts, bit for bit


@pytest.mark.slow  # (subprocesses: a fresh registry, as a user's run has)
def test_margins_ignore_the_tables_of_a_controller_dropped_by_set(user_dir):
    write(user_dir, {
        "description": "margins of PID and the user's law", "controllers": ["pid", "components/my_laws.py:PD_TDE"],
        "experiments": ["tracking_step"],
        "spec": {"settling_time_s": 1e9, "overshoot_deg": 1e9, "final_error_deg": 1e9,
                 "pd_tde": {"settling_time_s": 1.0}},
        "base": {"final_time_s": 0.2, "dtype": "float64", "settings": {"pd_tde": {"control_period_s": 2e-5}}},
        "only": {"pid": ["gain_scale_upper"], "pd_tde": ["gain_scale_upper"]},
        "search": {"points": 4, "rounds": 1},
    }, "margins_both.toml")
    out = user_dir / "out_margins_dropped"
    proc = _run("margins", "--definition", user_dir / "margins_both.toml", "--out", out, "--quick",
                "--set", 'controllers=["pid"]', cwd=user_dir)
    assert proc.returncode == 0, proc.stderr
    margins = json.loads((out / "margins.json").read_text())
    assert set(margins["nominal"]) == {"pid"} and set(margins["specs"]) == {"pid"}
