"""The equal comparison (`tabjax compare`): every controller tuned with the same objective and
budget on the same training draws, beside the grid baseline, each kept only past the validation
test, then evaluated on the same held-out draws. The tables and the paired differences are
recomputed here from the per-rollout file with NumPy and SciPy (a separately written Wilson
interval, SciPy's binomial test for McNemar's p), the held-out rows of one controller are rerun
with tabjax.simulate, and --resume reuses the tuning."""
import csv
import json
import math

import numpy as np
import pytest
from cli_helpers import run_command
from definition_files import DROP, edit, tiny_base, write


SET = {
    "description": "a small uncertainty set for the comparison test", "controllers": ["afsmc"], "seed": 0,
    "combine": "zip", "count": 4,
    "base": tiny_base(0.3),
    "axis": [{"leaf": "friction.amplitude", "uniform": [0.0, 2.0]},
             {"leaf": "plant.m", "relative": True, "uniform": [0.8, 1.2]},
             {"leaf": "actuator.delay_steps", "choice": [0, 1]}],
}

COMPARE = {
    "description": "two laws tuned alike on a small set", "controllers": ["tde_sta", "tdc"], "seed": 3,
    "set": "small_set.toml",   # relative to this file: both are written in one directory
    "groups": ["actuator.delay_steps"],
    "base": {"settings": {"tde_sta": {"control_period_s": 2e-5, "plant_step_s": 2e-5},
                          "tdc": {"control_period_s": 2e-5, "plant_step_s": 2e-5}}},
    "train": {"count": 3},
    "validation": {"count": 4},
    "heldout": {"count": 6, "seed": 99},
    "objective": {"kind": "success"},
    "optimizer": {"method": "cmaes", "start": "grid", "population": 4, "generations": 2},
    "grid": {"points": 3, "tdc": ["gains.kp", "gains.kd"]},
    "spec": {"settling_time_s": 0.25, "overshoot_deg": 0.5},
    "tune": {"tde_sta": ["gains.k1", "gains.k2"], "tdc": ["gains.kp", "gains.kd"]},
}


def _run(*args, cwd):
    return run_command("compare", *args, cwd=cwd)


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    root = tmp_path_factory.mktemp("compare")
    write(root, SET, "small_set.toml")
    write(root, COMPARE, "mine.toml")
    proc = _run(root / "mine.toml", "--out", root / "out", cwd=root)
    assert proc.returncode == 0, proc.stderr
    assert "ETA" in proc.stderr  # progress with an estimate
    return root


def _wilson(k, n, z=1.959963984540054):
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


def test_tables_are_the_statistics_of_the_heldout_rollouts(compared):
    payload = json.loads((compared / "out" / "compare.json").read_text())
    rows = list(csv.DictReader(open(compared / "out" / "heldout.csv")))
    assert {r["controller"] for r in rows} == {"tde_sta", "tdc"}
    for controller in ("tde_sta", "tdc"):
        for label in ("default", "grid", "tuned"):
            mine = [r for r in rows if r["controller"] == controller and r["gains"] == label]
            assert len(mine) == 6
            table = payload["controllers"][controller]["heldout"][label]
            valid = [r for r in mine if r["status"] == "ok"]
            good = [r for r in valid if float(r["settling_time_s"]) <= 0.25 and float(r["overshoot_deg"]) <= 0.5]
            assert [int(r["success"]) for r in mine] == [int(r in good) for r in mine]
            assert table["success"] == len(good) and table["valid"] == len(valid) and table["rollouts"] == 6
            np.testing.assert_allclose(table["success_ci95"], _wilson(len(good), 6), rtol=1e-12)
            by_delay = table["groups"]["actuator.delay_steps"]
            for d in ("0", "1"):
                here = [r for r in mine if r["actuator.delay_steps"] == d]
                assert by_delay.get(d, [0, 0]) == [sum(r in good for r in here), len(here)]
            for name in ("itae", "settling_time_s", "tv_u", "chattering_power", "effort"):
                values = np.array([float(r[name]) for r in valid])
                assert math.isclose(table[name]["median"], float(np.median(values)), rel_tol=1e-8)
                assert math.isclose(table[name]["p95"], float(np.quantile(values, 0.95)), rel_tol=1e-8)
    # every controller met the same held-out draws
    coords = [c for c in rows[0] if c.startswith(("friction.", "plant.", "actuator."))]
    assert coords
    keys = {(r["controller"], r["gains"]) for r in rows}
    draws = {key: tuple(tuple(r[c] for c in coords) for r in rows if (r["controller"], r["gains"]) == key) for key in keys}
    assert len(set(draws.values())) == 1 and len(keys) == 6


def test_the_paired_differences_and_the_keep_rule(compared):
    """tuned - default (and the grid's) on the same held-out draws: the rate difference, the draws
    gained and lost, and McNemar's p (SciPy's binomial test); gains that were not validated are
    the defaults."""
    import scipy.stats

    payload = json.loads((compared / "out" / "compare.json").read_text())
    rows = list(csv.DictReader(open(compared / "out" / "heldout.csv")))
    for controller, r in payload["controllers"].items():
        good = {label: np.array([int(x["success"]) for x in rows if x["controller"] == controller and x["gains"] == label])
                for label in ("default", "grid", "tuned")}
        for key, d in r["differences"].items():
            b, a = key.split("-")
            assert math.isclose(d["difference"], float(np.mean(good[b] - good[a])), abs_tol=1e-12)
            gained, lost = int(np.sum((good[b] == 1) & (good[a] == 0))), int(np.sum((good[a] == 1) & (good[b] == 0)))
            assert (d["gained"], d["lost"]) == (gained, lost)
            p = 1.0 if gained + lost == 0 else scipy.stats.binomtest(gained, gained + lost, 0.5).pvalue
            assert math.isclose(d["p_value"], p, rel_tol=1e-9)
            assert d["ci95"][0] <= d["difference"] <= d["ci95"][1]
        for label, selection in (("tuned", r["selection"]), ("grid", r["grid_selection"])):
            if selection["keep"] == "defaults":
                assert r["gains"][label] == r["gains"]["default"], (controller, label)
            else:
                assert selection["test"]["significant"] and selection["test"]["p_value"] < 0.05


def test_same_budget_and_the_tuned_gains_rerun_to_the_same_numbers(compared):
    import tabjax
    from tabjax.definitions import _compare as compare

    payload = json.loads((compared / "out" / "compare.json").read_text())
    budgets = [payload["controllers"][c]["budget"] for c in ("tde_sta", "tdc")]
    assert budgets[0] == budgets[1] == {"search_gain_sets": 8, "grid_gain_sets": 10, "train_draws": 3,
                                        "validation_draws": 4, "rows_per_call": 12}
    for controller in ("tde_sta", "tdc"):
        tuning = compared / "out" / "tuning" / controller
        assert len(list(csv.DictReader(open(tuning / "history.csv")))) == 2   # the generations
        assert len(list(csv.DictReader(open(tuning / "grid.csv")))) == 10     # the defaults and 3 x 3
    assert payload["controllers"]["tdc"]["grid_leaves"] == ["gains.kp", "gains.kd"]
    assert payload["controllers"]["tde_sta"]["grid_leaves"] == ["gains.k1", "gains.k2"]  # the first two
    study = compare.resolve(str(compared / "mine.toml"))
    problem = study.problems["tdc"]
    tuned = payload["controllers"]["tdc"]["gains"]["tuned"]
    rows = [r for r in csv.DictReader(open(compared / "out" / "heldout.csv")) if r["controller"] == "tdc" and r["gains"] == "tuned"]
    for i in (0, 5):
        params = problem.params
        for leaf, value in tuned.items():
            params = tabjax.set_leaf(params, leaf, value)
        for leaf, values in problem.heldout:
            params = tabjax.set_leaf(params, leaf, values[i])
        result = tabjax.simulate(problem.cfg, params)
        for name in ("itae", "tv_u", "settling_time_s"):
            value = float(result.metrics[name])
            if rows[i][name] == "":   # a failed rollout's settling time: never reached, NaN in both
                assert rows[i]["status"] != "ok" and int(result.status) != 0 and math.isnan(value), (i, name)
            else:
                assert math.isclose(value, float(rows[i][name]), rel_tol=1e-7), (i, name)


def test_resume_reuses_the_tuning_and_gives_the_same_tables(compared):
    before = json.loads((compared / "out" / "compare.json").read_text())
    proc = _run(compared / "mine.toml", "--out", compared / "out", "--resume", cwd=compared)
    assert proc.returncode == 0, proc.stderr
    after = json.loads((compared / "out" / "compare.json").read_text())
    assert all(after["controllers"][c]["reused"] for c in ("tde_sta", "tdc"))
    for c in ("tde_sta", "tdc"):
        assert after["controllers"][c]["heldout"] == before["controllers"][c]["heldout"]
    summary = (compared / "out" / "summary.md").read_text()
    assert "| tde_sta |" in summary and "| tdc |" in summary and (compared / "out" / "tdc.md").exists()
    assert "Tuned, meets spec by `actuator.delay_steps`" in summary and "| tuned - default |" in summary


BAD = [
    ({"set": "nope.toml"}, "set: "),
    ({"grid.tdc": DROP, "tune.tdc": DROP}, "tune.tdc: missing"),
    ({"grid.tdc": ["gains.nope"], "tune.tdc": ["gains.nope"]}, "tune.tdc"),
    ({"spec.wobble": 1.0}, "spec.wobble: unknown metric; allowed: settling_time_s"),
    # the table a sweep's [spec] is (tabjax.definitions._schema.spec_table): bounds > 0
    ({"spec.overshoot_deg": 0}, "spec.overshoot_deg: must be a finite number > 0"),
    ({"controllers": ["tde_sta", "tdc", "nope.py:X"]}, "controllers[2]: controller 'nope.py:X': no such file"),
    ({"grid.tdc": ["gains.kp", "gains.nope"]}, "grid.tdc"),
    ({"validation.count": 0}, "validation.count"),
    ({"spec": DROP}, "objective.kind"),
]


def test_bad_comparisons_are_one_line_and_write_nothing(tmp_path):
    """Each bad definition: exit 2, one line naming the file and the key, nothing written."""
    write(tmp_path, SET, "small_set.toml")
    for i, (changes, message) in enumerate(BAD):
        write(tmp_path, edit(COMPARE, changes), f"bad{i}.toml")
        proc = _run(tmp_path / f"bad{i}.toml", "--out", tmp_path / f"out{i}", cwd=tmp_path)
        stderr = proc.stderr
        assert proc.returncode == 2 and len(stderr.strip().splitlines()) == 1, (i, stderr)
        assert f"bad{i}.toml" in stderr and message in stderr, (i, stderr)
        assert not (tmp_path / f"out{i}").exists()
