"""tabjax rare: the estimators against analytic failure probabilities (a linear limit state in
Gaussian inputs at beta = 3, 4 and 4.75, and a quadratic one: a ball whose probability is a
noncentral chi-square CDF, SciPy), against OpenTURNS' subset simulation, and against plain
Monte Carlo on a tabjax study near P = 1e-2; the rule of three where nothing fails; resuming a
killed run to the same estimate; bad definitions (one line, exit 2).

The analytic cases run through the study's own path, ``tabjax.studies.rare.estimate`` on a
resolved definition, with a closed-form limit state in the place of the rollouts."""
import dataclasses
import json
import math

import numpy as np
import pytest

from definition_files import edit, write
from extras import require
from tabjax import cli
from tabjax.studies import rare

scipy_stats = require("scipy.stats")

D = 4
MEANS = np.array([1.0, -2.0, 0.5, 3.0])
SDS = np.array([0.5, 2.0, 1.5, 0.1])
DIRECTION = np.array([0.5, 0.5, 0.5, 0.5])   # a unit vector

ANALYTIC = {
    "description": "analytic limit states through the study's path", "controller": "afsmc",
    "base": {"experiment": "tracking_step", "final_time_s": 0.01},
    "input": [{"leaf": "friction.amplitude", "normal": [1.0, 0.5]}, {"leaf": "friction.offset", "normal": [-2.0, 2.0]},
              {"leaf": "friction.phase_rad", "normal": [0.5, 1.5]}, {"leaf": "reference.target_rad", "normal": [3.0, 0.1]}],
    "estimator": {"methods": ["subset", "cross_entropy"], "samples_per_level": 1000, "ce_samples": 500,
                  "ce_final_samples": 500, "search_steps": 0},
}

TINY = {
    "description": "AFSMC at 1e-4 s on a 1 s step: the IAE beyond its 99th percentile under mass and friction spreads",
    "controller": "afsmc", "seed": 1,
    "base": {"experiment": "tracking_step", "final_time_s": 1.0, "dtype": "float64",
             "settings": {"afsmc": {"control_period_s": 1e-4, "plant_step_s": 1e-4}}},
    "input": [{"leaf": "plant.m", "relative": True, "lognormal": [1.0, 0.2]},
              {"leaf": "friction.amplitude", "relative": True, "lognormal": [1.0, 0.3]}],
    "limit_state": {"metric": "iae", "threshold": 7.1},
    "estimator": {"methods": ["subset", "cross_entropy", "monte_carlo"], "samples_per_level": 500, "ce_samples": 200,
                  "ce_final_samples": 1000, "mc_samples": 4000, "batch": 1000, "search_steps": 2},
}


def _plan(tmp_path, definition=ANALYTIC, **estimator):
    path = write(tmp_path, definition, "rare_case.toml")
    plan = rare.resolve(str(path))
    return dataclasses.replace(plan, estimator={**plan.estimator, **estimator})


def _standard(plan, u):
    """The inputs' values back in standard units, computed here, independently of the transforms."""
    x = np.stack([np.asarray(v, float) for v in rare.physical(plan, u)], axis=1)
    return (x - MEANS) / SDS


def _linear(plan, beta):
    return lambda u, key: beta - _standard(plan, u) @ DIRECTION


def _ball(plan, beta):
    """Failure inside a ball of radius r about c (|c| = beta + 1.5), r such that
    P = ncx2.cdf(r^2, d, |c|^2) = Phi(-beta)."""
    from scipy.optimize import brentq

    c = (beta + 1.5) * np.array([1.0, 1.0, 0.0, 0.0]) / math.sqrt(2)
    target = scipy_stats.norm.cdf(-beta)
    r2 = brentq(lambda r2: scipy_stats.ncx2.cdf(r2, D, c @ c) - target, 1e-6, (c @ c) * 4)
    return lambda u, key: ((_standard(plan, u) - c) ** 2).sum(axis=1) - r2


def _coverage(plan, make, beta, seeds=40):
    truth = scipy_stats.norm.cdf(-beta)
    covered = {m: 0 for m in plan.estimator["methods"]}
    for seed in range(seeds):
        result = rare.estimate(dataclasses.replace(plan, seed=seed), make(plan, beta), progress=False)
        for e in result["estimates"]:
            assert e.probability is not None and e.probability > 0
            covered[e.method] += e.interval[0] <= truth <= e.interval[1]
    return {m: c / seeds for m, c in covered.items()}


@pytest.mark.parametrize("beta", [3.0, 4.0, 4.75])
def test_linear_limit_state_intervals_cover_phi_minus_beta(tmp_path, beta):
    coverage = _coverage(_plan(tmp_path), _linear, beta)
    assert all(c >= 0.9 for c in coverage.values()), coverage


def test_quadratic_limit_state_intervals_cover_the_noncentral_chi_square(tmp_path):
    coverage = _coverage(_plan(tmp_path), _ball, 4.0)
    assert all(c >= 0.9 for c in coverage.values()), coverage


def _openturns_subset(make_g, seed):
    ot = require("openturns")

    class Limit(ot.OpenTURNSPythonFunction):
        def __init__(self):
            super().__init__(D, 1)

        def _exec_sample(self, u):
            return [[float(v)] for v in make_g(np.asarray(u), None)]

    ot.RandomGenerator.SetSeed(seed)
    event = ot.ThresholdEvent(ot.CompositeRandomVector(ot.Function(Limit()), ot.RandomVector(ot.Normal(D))),
                              ot.LessOrEqual(), 0.0)
    algo = ot.SubsetSampling(event)
    algo.setMaximumOuterSampling(20)   # x the block: 2000 samples per level
    algo.setBlockSize(100)
    algo.setConditionalProbability(0.1)
    algo.run()
    r = algo.getResult()
    return r.getProbabilityEstimate(), r.getCoefficientOfVariation()


@pytest.mark.parametrize("case", ["linear", "ball"])
def test_the_same_probability_as_openturns_subset_simulation(tmp_path, case):
    plan = _plan(tmp_path, samples_per_level=2000)
    make = {"linear": _linear, "ball": _ball}[case]
    g = make(plan, 4.0)
    p_ot, cov_ot = _openturns_subset(g, 0)   # OpenTURNS draws its own u
    for e in rare.estimate(plan, g, progress=False)["estimates"]:
        spread = math.sqrt(math.log1p(e.cov ** 2) + math.log1p(cov_ot ** 2))
        assert abs(math.log(e.probability / p_ot)) <= 1.96 * spread, (e.method, e.probability, p_ot)


def test_no_failure_gives_the_rule_of_three_bound_never_zero(tmp_path):
    plan = _plan(tmp_path, methods=["subset", "monte_carlo"], samples_per_level=100, max_levels=2, mc_samples=300)
    result = rare.estimate(plan, lambda u, key: np.ones(len(u)), progress=False)
    mc = {e.method: e for e in result["estimates"]}
    assert mc["monte_carlo"].probability is None and mc["monte_carlo"].upper_bound == pytest.approx(3 / 300)
    assert mc["subset"].probability is None and 0 < mc["subset"].upper_bound <= 3 / 100


def _files(out):
    payload = json.loads((out / "estimate.json").read_text())
    drop = lambda row: {k: v for k, v in row.items() if k != "wall_s"}
    return [drop(r) for r in payload["estimates"]], payload["most_probable_failure"]


def test_a_killed_run_resumes_to_the_same_estimate(tmp_path):
    path = write(tmp_path, edit(TINY, {"base.final_time_s": 0.2, "limit_state.threshold": 1.3}), "rare_tiny.toml")
    args = ["--quick"]
    plan = rare.resolve(str(path), quick=True)
    ref = tmp_path / "ref"
    rare.run(plan, ref, progress=False)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        rare.run(plan, out, progress=False, stop_after=2)
    assert not (out / "estimate.json").exists() and not (out / ".lock").exists()
    assert cli.main_wrapper(rare.main, [str(path), "--out", str(out), *args]) == 0
    assert _files(out) == _files(ref)


@pytest.mark.slow
def test_subset_and_cross_entropy_agree_with_plain_monte_carlo_near_1e_2(tmp_path):
    path = write(tmp_path, TINY, "rare_tiny.toml")
    out = tmp_path / "out"
    assert cli.main_wrapper(rare.main, [str(path), "--out", str(out)]) == 0
    rows = {r["method"]: r for r in json.loads((out / "estimate.json").read_text())["estimates"]}
    lo, hi = rows["monte_carlo"]["interval_95"]
    assert 3e-3 < rows["monte_carlo"]["probability"] < 3e-2   # the study is near 1e-2
    for method in ("subset", "cross_entropy"):
        a, b = rows[method]["interval_95"]
        assert a <= hi and lo <= b, (method, rows[method]["interval_95"], (lo, hi))


MASS = {"leaf": "plant.m", "lognormal": [0.01, 0.1]}
BAD = [
    ({"input": [{"leaf": "plant.m", "weibull": [1.0, 2.0]}]}, "input[0]"),
    ({"input": [{"leaf": "plant.m", "normal": [0.01, 0.0]}]}, "standard deviation must be > 0"),
    ({"input": [{"leaf": "plant.m", "lognormal": [0.01, -0.1]}]}, "must be > 0"),
    ({"input": [{"leaf": "plant.m", "truncnormal": [0.01, 0.001, 0.5, 0.6]}]}, "excludes all the mass"),
    ({"input": [{"leaf": "reference.kind", "normal": [1.0, 0.1]}]}, "not a numeric parameter"),
    ({"input": [{"leaf": "plant", "normal": [1.0, 0.1]}]}, "not a leaf"),
    ({"input": [MASS], "limit_state": {"metric": "wobble", "threshold": 1.0}}, "limit_state.metric"),
    ({"input": [MASS], "estimator": {"level_probability": 1.5}}, "estimator.level_probability"),
    ({"input": [MASS], "estimator": {"level_probability": 0.0}}, "estimator.level_probability"),
]


@pytest.mark.parametrize("tables,expected", BAD)
def test_bad_definitions_are_one_line_exit_2(tmp_path, capsys, tables, expected):
    bad = {"description": "bad", "base": {"experiment": "tracking_step", "final_time_s": 0.1}, **tables}
    path = write(tmp_path, bad, "rare_bad.toml")
    assert cli.main_wrapper(rare.main, [str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and expected in err and "Traceback" not in err, err
    assert not (tmp_path / "out").exists()
