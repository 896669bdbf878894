"""The specification as the objective, the grid baseline, and never worse than the defaults:
the success surrogate against its formula in NumPy, McNemar's exact p against SciPy's binomial
test, the paired bootstrap against the normal interval of a paired mean, the grid's layout and its
choice against the per-member loss, one compiled program for any chunk size, the keep-the-defaults
rule both ways through `tabjax tune`, and the bad input of each new key."""
import json
import math

import numpy as np
import pytest
import scipy.stats

from tabjax.report import stats
from tabjax.studies import tune, _tune_evolve as tune_evolve, _tune_objective as tune_objective, _tune_rows as tune_rows, _tune_select as tune_select

from definition_files import edit, tiny_base
from sweep_helpers import write
from cli_helpers import run_command

SPEC_PROBLEM = {
    "description": "the sliding loop with a spec its default slope cannot meet", "controller": "afsmc", "seed": 2,
    "base": tiny_base(1.5),
    "train": {"count": 3, "axis": [{"leaf": "friction.amplitude", "uniform": [0.0, 2.0]},
                                   {"leaf": "plant.m", "relative": True, "uniform": [0.9, 1.1]}]},
    "validation": {"count": 8},
    "heldout": {"count": 4, "seed": 9},
    "spec": {"settling_time_s": 1.0},
    "objective": {"kind": "success"},
    "params": {"tune": ["gains.c", "gains.L"]},
    "optimizer": {"method": "grid"},
    "grid": {"leaves": ["gains.c"], "points": 3},
}


def spec_problem(tmp_path, validation=8, settling=1.0, points=3, name="spec.toml"):
    changes = {"validation.count": validation, "spec.settling_time_s": settling, "grid.points": points}
    return str(write(tmp_path, edit(SPEC_PROBLEM, changes), name))


@pytest.mark.parametrize("improved,worsened", [(0, 0), (6, 0), (9, 3), (3, 9), (40, 25), (700, 640)])
def test_mcnemar_is_scipys_two_sided_binomial_test(improved, worsened):
    n = improved + worsened
    expected = 1.0 if n == 0 else scipy.stats.binomtest(improved, n, 0.5, alternative="two-sided").pvalue
    assert math.isclose(stats.mcnemar_exact(improved, worsened), expected, rel_tol=1e-9)


def test_the_paired_bootstrap_is_the_normal_interval_of_a_paired_mean():
    """2000 paired draws with a correlated second sample: the bootstrap's 95 % interval of the
    mean difference matches mean(d) +- 1.96 sd(d)/sqrt(n) to 10 % of its half-width."""
    rng = np.random.default_rng(4)
    a = rng.normal(1.0, 1.0, 2000)
    b = a + rng.normal(0.2, 0.5, 2000)
    d = b - a
    half = 1.959963984540054 * d.std(ddof=1) / math.sqrt(d.size)
    got = stats.paired_difference(a, b)
    assert math.isclose(got["difference"], d.mean(), rel_tol=1e-12)
    lo, hi = got["ci95"]
    assert abs(lo - (d.mean() - half)) <= 0.1 * half and abs(hi - (d.mean() + half)) <= 0.1 * half
    assert stats.paired_difference(a, b) == got  # a fixed seed: the same answer every run


def test_the_success_surrogate_is_its_formula():
    """1 - exp(-sum_j tau softplus((m - b) / (b tau))) in NumPy; ~0 inside every bound, the relative
    excess just outside one, ~1 far outside."""
    spec = {"settling_time_s": 3.0, "final_error_deg": 0.05}
    m = {"settling_time_s": np.array([1.0, 3.3, 5.0, 2.0]), "final_error_deg": np.array([0.01, 0.01, 2.0, 0.0551])}
    tau = 0.05
    expected = 1.0 - np.exp(-sum(tau * np.logaddexp(0.0, (m[k] - b) / (b * tau)) for k, b in spec.items()))
    got = np.asarray(tune_objective.spec_terms(spec, tau, m))
    assert np.allclose(got, expected, rtol=1e-6, atol=0)
    # two temperatures outside a bound the smoothing adds tau ln(1 + e^-2) < 0.007 to the excess
    assert got[0] < 1e-5 and abs(got[1] - (1 - math.exp(-0.1))) < 0.007 and got[2] > 0.999
    assert abs(got[3] - (1 - math.exp(-0.102))) < 0.007


def test_meets_spec_never_counts_a_failed_rollout():
    m = {"settling_time_s": np.array([1.0, np.nan, 1.0, 4.0])}
    got = stats.meets_spec(np.array([0, 2, 1, 0]) == 0, m, {"settling_time_s": 3.0})
    assert got.tolist() == [True, False, False, False]
    got = stats.meets_spec(np.ones(4, bool), m, {"settling_time_s": 3.0})
    assert got.tolist() == [True, False, True, False]   # NaN is never within a bound


def test_the_grid_is_log_spaced_about_the_defaults_with_the_defaults_first(tmp_path):
    problem = tune.resolve(spec_problem(tmp_path, points=7),
                           overrides=[("grid.leaves", ["gains.c", "gains.L"]), ("grid.decades", 1.0)])
    zs = tune_evolve.grid_points(problem)
    assert zs.shape == (50, 2) and not np.any(zs[0])
    factors = np.exp(zs[1:])
    assert np.allclose(np.unique(factors[:, 0]), np.logspace(-1, 1, 7))
    assert np.allclose(np.unique(factors[:, 1]), np.logspace(-1, 1, 7))
    assert len({tuple(z) for z in zs[1:]}) == 49


def test_the_grid_picks_the_lowest_per_member_loss_and_any_chunk_size_agrees(tmp_path):
    """The grid's choice is the argmin of tabjax.tune.make_loss (its own jitted per-member program)
    over the grid; the Rows program gives the same status and loss terms at 5 rows per call as at
    64, and the same metrics to 1e-12 of each (a sum's last bits follow the vector width)."""
    import jax

    problem = tune.resolve(spec_problem(tmp_path, points=3))
    small, large = tune_rows.Rows(problem, 5), tune_rows.Rows(problem, 64)
    z_best, history, outcome = tune_evolve.grid(problem, small, progress=False)
    single = jax.jit(lambda th: tune.make_loss(problem)(th)[0])
    zs = tune_evolve.grid_points(problem)
    direct = [float(single(tune_rows.theta_of(problem, z))) for z in zs]
    assert outcome["best_index"] == int(np.argmin(direct))
    assert np.allclose([r["loss"] for r in history], direct, rtol=1e-9)
    a = small.candidates(zs, problem.train)
    b = large.candidates(zs, problem.train)
    for (ma, sa, ta), (mb, sb, tb) in zip(a, b):
        assert np.array_equal(sa, sb) and np.array_equal(ta, tb)
        for k in ma:
            assert np.allclose(ma[k], mb[k], rtol=1e-12, atol=0, equal_nan=True), k


def test_a_significant_improvement_replaces_the_defaults(tmp_path):
    """c = 2 settles the 20 deg step in ~2 s, past the 1 s bound, on every draw; c = 20 meets it on
    every draw: 8 of 8 validation draws gained, McNemar p = 2^-7."""
    out = tmp_path / "out"
    proc = run_command("tune", spec_problem(tmp_path), "--out", out)
    assert proc.returncode == 0, proc.stderr
    gains = json.loads((out / "gains.json").read_text())
    sel = gains["selection"]
    assert sel["keep"] == "tuned" and sel["test"]["improved"] == 8 and sel["test"]["worsened"] == 0
    assert math.isclose(sel["test"]["p_value"], 2 * 0.5 ** 8)
    assert math.isclose(gains["tuned"]["gains.c"], 20.0) and gains["tuned"] == gains["refined"]
    assert gains["heldout"]["tuned"]["meets_spec"] > gains["heldout"]["initial"]["meets_spec"]
    assert "better than the defaults on the validation draws" in (out / "report.md").read_text()


def test_without_a_significant_difference_the_defaults_stay(tmp_path):
    """Two validation draws cannot show anything at 5 % (the smallest exact p is 2 x 2^-2 = 0.5):
    the grid's better gains are reported, and the defaults kept."""
    out = tmp_path / "out"
    proc = run_command("tune", spec_problem(tmp_path, validation=2), "--out", out)
    assert proc.returncode == 0, proc.stderr
    gains = json.loads((out / "gains.json").read_text())
    assert gains["refined"]["gains.c"] != gains["initial"]["gains.c"]
    assert gains["selection"]["keep"] == "defaults" and gains["tuned"] == gains["initial"]
    assert "no significant improvement over the defaults" in (out / "report.md").read_text()
    assert "kept the defaults" in proc.stdout


@pytest.mark.parametrize("setting,key", [
    ("objective.kind=\"success\"", "objective.kind"),          # without a [spec]
    ("objective.kind=\"sideways\"", "objective.kind"),
    ("validation.count=0", "validation.count"),
    ("validation.seed=0", "validation.seed"),                   # the training seed
    ("optimizer.method=\"gridded\"", "optimizer.method"),
    ("optimizer.start=\"grid\"", "optimizer.start"),           # Adam has no population to start
    ("grid.leaves=[\"gains.nope\"]", "grid.leaves"),
    ("grid.points=1", "grid.points"),
    ("spec.settling_time_s=0", "spec.settling_time_s"),
    ("spec.wobble=1", "spec"),
])
def test_bad_selection_keys_are_one_line(tmp_path, setting, key):
    proc = run_command("tune", "afsmc", "--set", setting, "--out", tmp_path / "o")
    assert proc.returncode == 2 and key in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr
    assert not (tmp_path / "o").exists()


def test_the_keep_rule_on_the_loss_is_a_paired_bootstrap(tmp_path):
    """``kind = "metric"``: tuned beats the defaults only if the 95 % interval of the paired
    difference of the loss lies below 0."""
    problem = tune.resolve(spec_problem(tmp_path), overrides=[("objective.kind", "metric")])
    m = {"itae": np.ones(50)}
    s = np.zeros(50, int)
    better = tune_select.compare_on(problem, (m, s, np.ones(50)), (m, s, np.ones(50) - 0.1 + 0.01 * (np.arange(50) % 3)))
    assert better["significant"] and better["difference"]["ci95"][1] < 0
    noise = np.random.default_rng(0).normal(0, 1, 50)
    same = tune_select.compare_on(problem, (m, s, 5 + noise), (m, s, 5 + noise[::-1]))
    assert not same["significant"] and same["difference"]["ci95"][0] < 0 < same["difference"]["ci95"][1]


def test_a_tuning_problem_draws_from_a_sweeps_set():
    """``set = "hardware_monte_carlo"``: the sweep's [base] (its channel, friction mixture, dtype)
    and its random axes for the training, validation and held-out draws, each with its own seed."""
    from tabjax.definitions import _reading as reading

    problem = tune.resolve("afsmc_hardware", quick=True)
    _, sweep_d = reading.read(reading.locate("hardware_monte_carlo", "sweep")[1], ())
    assert set(problem.train_coords) == set(problem.heldout_coords) == set(problem.validation_coords)
    assert len(problem.train_coords) == len(sweep_d["axis"])
    assert "friction.family" in problem.train_coords and "channel.sensing.latency_samples" in problem.train_coords
    assert problem.cfg.dtype == "float32" and problem.spec == {"settling_time_s": 3.0, "overshoot_deg": 0.5,
                                                               "final_error_deg": 0.05}
    first = {k: np.asarray(v)[:2].tolist() for k, v in problem.train_coords.items()}
    assert first != {k: np.asarray(v)[:2].tolist() for k, v in problem.validation_coords.items()}
