"""Sweep definitions: parsing, shipped sweeps, and every bad-input case of the CLI."""

import math

import numpy as np
import pytest

from tabjax.definitions import _reading as reading
from tabjax.definitions import _sweep as sweepdef
from tabjax.definitions._sweep import DefinitionError

from definition_files import DROP, edit, toml_document
from sweep_helpers import TINY, run_cli, write


def test_shipped_sweeps_resolve_with_the_promised_sizes():
    names = set(sweepdef.shipped())
    assert {"friction_grid", "mass_modulus", "gains", "monte_carlo", "paper"} <= names
    sizes = {name: {j.controller: 0 for j in sweepdef.resolve(name).jobs} for name in names}
    for name in names:
        for job in sweepdef.resolve(name).jobs:
            sizes[name][job.controller] += job.size
    assert all(n >= 1024 for n in sizes["friction_grid"].values()) and len(sizes["friction_grid"]) == 4
    assert all(n >= 4096 for n in sizes["monte_carlo"].values()) and len(sizes["monte_carlo"]) == 4
    assert sizes["paper"] == {c: 5 for c in ("afsmc", "pid", "smpi", "lqr")}
    assert set(sizes["gains"]) == {"afsmc"}
    mm = sweepdef.resolve("mass_modulus")
    ratios = mm.jobs[0].coords["plant.m_ratio"]
    assert ratios.min() <= 0.1 + 1e-12 and ratios.max() >= 4 - 1e-12
    assert mm.jobs[0].coords["plant.E"].max() == pytest.approx(1e9)


def test_grid_product_and_units(tmp_path):
    plan = sweepdef.resolve(str(write(tmp_path)))
    job = plan.jobs[0]
    assert job.size == 24
    amps = job.coords["friction.amplitude"]
    freqs = job.coords["friction.frequency_rad_s"]
    assert sorted(set(amps)) == [0.0, 1.0, 2.0, 3.0]
    np.testing.assert_allclose(sorted(set(freqs)), np.geomspace(0.5, 50, 6))


def test_random_axes_are_seeded_and_zipped(tmp_path):
    definition = {
        "description": "random", "controllers": ["afsmc"], "seed": 11, "combine": "zip", "count": 50,
        "base": {"final_time_s": 0.1},
        "axis": [{"leaf": "plant.m", "relative": True, "lhs": [0.5, 1.5]},
                 {"leaf": "nominal.E", "loguniform": [100.0, 1e6]},
                 {"name": "measurement",
                  "choice": [{"sensor.accel_measurement": "ideal"},
                             {"sensor.accel_measurement": "backward_difference", "sensor.rate_noise_std_rad_s": 0.01}],
                  "labels": ["ideal", "bd"]}],
    }
    path = write(tmp_path, definition, "r.toml")
    a, b = sweepdef.resolve(str(path)), sweepdef.resolve(str(path))
    np.testing.assert_array_equal(a.jobs[0].coords["plant.m_ratio"], b.jobs[0].coords["plant.m_ratio"])
    other = sweepdef.resolve(str(path), overrides=[("seed", 12)])
    assert not np.array_equal(a.jobs[0].coords["plant.m_ratio"], other.jobs[0].coords["plant.m_ratio"])
    ratio = a.jobs[0].coords["plant.m_ratio"]
    # Latin hypercube: exactly one draw in each of the 50 strata of [0.5, 1.5]
    assert sorted(np.floor((ratio - 0.5) * 50).astype(int)) == list(range(50))
    assignments = dict(a.jobs[0].assignments)
    np.testing.assert_allclose(assignments["plant.m"], 0.01 * ratio)
    bd = a.jobs[0].coords["measurement"] == "bd"
    assert 0 < bd.sum() < 50
    np.testing.assert_array_equal(assignments["sensor.accel_measurement"], bd.astype(int))
    np.testing.assert_allclose(assignments["sensor.rate_noise_std_rad_s"], np.where(bd, 0.01, 0.0))


def test_set_overrides_and_quick(tmp_path):
    path = write(tmp_path)
    plan = sweepdef.resolve(str(path), overrides=reading.parse_set(
        ["axis.friction.amplitude.linspace=[0, 1, 2]", "base.final_time_s=0.2", "seed=5"]))
    assert plan.jobs[0].size == 12 and plan.seed == 5
    assert plan.jobs[0].params.timing.final_time_s == 0.2
    quick = sweepdef.resolve(str(path), quick=True)
    assert quick.jobs[0].size == 16  # at most 4 points per grid axis
    assert quick.digest != sweepdef.resolve(str(path)).digest


GAINS_KP = {"leaf": "gains.kp", "values": [1.0]}
AXES = TINY["axis"]
BAD = [
    ("unknown key with a hint", edit(TINY, {"seed": DROP, "sed": 3}), "unknown key 'sed' (did you mean 'seed'?)"),
    ("wrong type", edit(TINY, {"seed": "three"}), "seed: must be int"),
    ("empty axis", edit(TINY, {"axis.0": {"leaf": "friction.amplitude", "values": []}}), "values: must be a non-empty list"),
    ("non-positive mass", edit(TINY, {"axis.0": {"leaf": "plant.m", "linspace": [-0.01, 0.02, 4]}}), "plant.m: must be > 0"),
    ("low > high", edit(TINY, {"axis.0.linspace": [3.0, 0.0, 4]}), "low 3 > high 0"),
    ("unknown leaf", edit(TINY, {"axis.0.leaf": "friction.amplitud"}), "no field 'amplitud'"),
    ("unknown controller", edit(TINY, {"controllers": ["afsmc", "pdi"]}), "did you mean 'pid'?"),
    ("bad TOML", toml_document(TINY) + "\n[[axis\n", "not valid TOML"),
    ("logspace exponents", edit(TINY, {"axis.1.logspace": [-1.0, 2.0, 6]}), "values, not exponents"),
    ("a leaf only some controllers have", edit(TINY, {"axis": AXES + [{"leaf": "gains.kp", "values": [1.0, 2.0]}]}),
     "axis[2].leaf: afsmc has no leaf 'gains.kp'; to sweep it for the controllers that have it, add "
     "controllers = [\"pid\"] to the axis"),
    ("a listed controller without the leaf", edit(TINY, {"axis": AXES + [{**GAINS_KP, "controllers": ["afsmc"]}]}),
     "axis[2].controllers[0]: afsmc has no leaf 'gains.kp'; list only the controllers that have it"),
    ("axis controllers not a list", edit(TINY, {"axis": AXES + [{**GAINS_KP, "controllers": "pid"}]}),
     "axis[2].controllers: must be a non-empty list of this sweep's controllers (afsmc, pid)"),
    ("axis controller named twice", edit(TINY, {"axis": AXES + [{**GAINS_KP, "controllers": ["pid", "pid"]}]}),
     "axis[2].controllers: 'pid' is named twice"),
    ("axis controller unknown", edit(TINY, {"axis": AXES + [{**GAINS_KP, "controllers": ["pdi"]}]}),
     "axis[2].controllers[0]: "),
    # [spec]: a comparison's metrics, each bound a finite number > 0 (tabjax.definitions._schema.spec_table)
    ("spec unknown metric", edit(TINY, {"spec": {"settling": 3.0}}),
     "spec.settling: unknown metric (did you mean 'settling_time_s'?); allowed: settling_time_s, overshoot_deg, "
     "final_error_deg, itae, iae, max_error_after_3s_deg"),
    ("spec metric no bound may take", edit(TINY, {"spec": {"tv_u": 3.0}}), "spec.tv_u: unknown metric; allowed: settling_time_s"),
    ("spec bound zero", edit(TINY, {"spec": {"iae": 0}}), "spec.iae: must be a finite number > 0 (the metric's upper bound), got 0"),
    ("spec bound negative", edit(TINY, {"spec": {"final_error_deg": -0.05}}),
     "spec.final_error_deg: must be a finite number > 0 (the metric's upper bound), got -0.05"),
    ("spec bound a string", edit(TINY, {"spec": {"iae": "small"}}),
     "spec.iae: must be a finite number > 0 (the metric's upper bound), got 'small'"),
    ("spec bound a boolean", edit(TINY, {"spec": {"iae": True}}),
     "spec.iae: must be a finite number > 0 (the metric's upper bound), got True"),
    ("spec bound infinite", edit(TINY, {"spec": {"iae": math.inf}}),
     "spec.iae: must be a finite number > 0 (the metric's upper bound), got inf"),
    ("spec not a table", edit(TINY, {"spec": 3}), "spec: must be dict"),
    ("spec overshoot without a step", edit(TINY, {"base.experiment": "tracking_sine", "spec": {"overshoot_deg": 0.5}}),
     "spec.overshoot_deg: no rollout of this sweep has it (overshoot needs a step reference)"),
]


def test_an_axis_for_some_controllers(tmp_path):
    """``controllers`` on an axis: its controllers' rows span it, the others' run their base
    once per point of the other axes, and every controller gets the same draws of the rest."""
    kp = {"leaf": "gains.kp", "values": [1.0, 2.0], "controllers": ["pid"]}
    text = edit(TINY, {"axis.1": {"leaf": "friction.frequency_rad_s", "uniform": [0.5, 50.0], "count": 3},
                       "combine": "product"})
    text = edit(text, {"axis": text["axis"] + [kp]})
    plan = sweepdef.resolve(str(write(tmp_path, text)))
    jobs = {job.controller: job for job in plan.jobs}
    assert jobs["pid"].size == 4 * 3 * 2 and jobs["afsmc"].size == 4 * 3
    assert "gains.kp" in jobs["pid"].coords and "gains.kp" not in jobs["afsmc"].coords
    assert "gains.kp" not in dict(jobs["afsmc"].assignments)
    pid = {(a, f) for a, f in zip(jobs["pid"].coords["friction.amplitude"], jobs["pid"].coords["friction.frequency_rad_s"])}
    afsmc = list(zip(jobs["afsmc"].coords["friction.amplitude"], jobs["afsmc"].coords["friction.frequency_rad_s"]))
    assert set(afsmc) == pid and len(afsmc) == len(pid)   # the same random draws, each once
    assert sorted(jobs["pid"].coords["gains.kp"].tolist()) == [1.0] * 12 + [2.0] * 12
    # a listed controller the run drops (--set controllers=[...]) is passed over
    dropped = sweepdef.resolve(str(write(tmp_path, text)), overrides=[("controllers", ["afsmc"])])
    assert [job.size for job in dropped.jobs] == [12]
    # the other kinds' axes apply to their one controller: the key is refused there
    from tabjax.definitions import _axes as axes

    with pytest.raises(DefinitionError, match=r"^axis\[0\]\.controllers: only a sweep's axes take 'controllers'"):
        axes.parse_axis("axis[0]", {"leaf": "plant.m", "values": [1.0], "controllers": ["pid"]},
                        plan.jobs[0].params, "zip", 1)


@pytest.mark.parametrize("label,text,message", BAD, ids=[b[0] for b in BAD])
def test_bad_definitions_are_one_line_errors(tmp_path, label, text, message):
    path = write(tmp_path, text, "bad.toml")
    with pytest.raises(DefinitionError) as info:
        sweepdef.resolve(str(path))
    assert message in str(info.value) and str(path) in str(info.value) and "\n" not in str(info.value)


def test_cli_bad_spec_exit_2_one_line_nothing_written(tmp_path):
    out = tmp_path / "out"
    for i, spec in enumerate([{"itae": -1.0}, {"wobble": 1.0}]):
        proc = run_cli(write(tmp_path, edit(TINY, {"spec": spec}), f"bad{i}.toml"), "--out", out)
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert f"bad{i}.toml" in proc.stderr and ("spec.itae: must be a finite number > 0" if i == 0 else
                                                  "spec.wobble: unknown metric; allowed: ") in proc.stderr, proc.stderr
        assert not out.exists()


def test_a_sweeps_spec_is_resolved_and_shipped_with_the_papers_bounds(tmp_path):
    plan = sweepdef.resolve(str(write(tmp_path, edit(TINY, {"spec": {"settling_time_s": 3, "iae": 0.5}}))))
    assert plan.spec == {"settling_time_s": 3.0, "iae": 0.5} and isinstance(plan.spec["settling_time_s"], float)
    assert sweepdef.resolve(str(write(tmp_path))).spec == {}
    paper = {"settling_time_s": 3.0, "overshoot_deg": 0.5, "final_error_deg": 0.05}
    for name in ("hardware_monte_carlo", "monte_carlo"):
        assert sweepdef.resolve(name, quick=True).spec == paper, name


@pytest.mark.slow
def test_cli_bad_input_exit_2_one_line_nothing_written(tmp_path):
    out = tmp_path / "out"
    bad = write(tmp_path, edit(TINY, {"seed": DROP, "sed": 3}), "bad.toml")
    cases = [
        (bad, "--out", out),
        ("no_such_sweep", "--out", out),
        ("friction_grid", "--set", "seed", "--out", out),
        ("friction_grid", "--chunk-size", "0", "--out", out),
    ]
    for args in cases:
        proc = run_cli(*args)
        assert proc.returncode == 2, (args, proc.stderr)
        assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert not out.exists()
    assert "did you mean 'seed'" in run_cli(bad, "--out", out).stderr
    assert "unknown sweep 'no_such_sweep'" in run_cli("no_such_sweep").stderr
    # an unwritable output directory (a file in the way): nothing overwritten
    blocker = tmp_path / "blocker"
    blocker.write_text("keep")
    proc = run_cli(write(tmp_path), "--out", blocker / "x")
    assert proc.returncode == 2 and "not a directory" in proc.stderr and blocker.read_text() == "keep"


@pytest.mark.slow
def test_cli_list_and_help():
    proc = run_cli("--list")
    assert proc.returncode == 0
    for name in ("friction_grid", "mass_modulus", "gains", "monte_carlo", "paper"):
        assert name in proc.stdout
    proc = run_cli("--help")
    for flag in ("--out", "--quick", "--set", "--chunk-size", "--dtype", "--devices", "--fresh", "--list"):
        assert flag in proc.stdout


DIGEST = """
import hashlib, json, sys
import numpy as np
from tabjax.definitions import _sweep as sweepdef
out = {}
for name in json.loads(sys.argv[1]):
    h = hashlib.sha256()
    for job in sweepdef.resolve(name).jobs:
        for leaf, values in job.assignments:
            h.update(leaf.encode())
            for a in (values if isinstance(values, tuple) else (values,)):
                h.update(np.ascontiguousarray(np.asarray(a)).tobytes())
    out[name] = h.hexdigest()
print(json.dumps(out))
"""


@pytest.mark.slow
def test_a_sweeps_values_do_not_depend_on_numpys_vector_code():
    """The rows of every shipped sweep (grids, log-spaced grids, seeded draws, log-uniform and
    log-normal ones) are the same bytes when NumPy may not use its AVX-512 code: NumPy's own
    vector exponentials and powers round some values otherwise than the C library's, so a
    sweep run on an AVX-512 machine would draw other values than one on an AVX2 machine. (On
    a machine without AVX-512 both runs take the same path.)"""
    import json
    import os
    import subprocess
    import sys

    names = sorted(sweepdef.shipped())
    runs = []
    for disabled in (None, "X86_V4 AVX512_ICL AVX512_SPR"):
        env = {k: v for k, v in os.environ.items() if k != "NPY_DISABLE_CPU_FEATURES"}
        if disabled:
            env["NPY_DISABLE_CPU_FEATURES"] = disabled
        done = subprocess.run([sys.executable, "-c", DIGEST, json.dumps(names)], env=env, capture_output=True,
                              text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        runs.append(json.loads(done.stdout.splitlines()[-1]))
    assert set(runs[0]) == set(names) and {"friction_grid", "monte_carlo"} <= set(names)
    assert runs[0] == runs[1]
