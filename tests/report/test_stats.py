"""Summary statistics against known values."""
import math

import numpy as np

from tabjax.report import stats


def test_wilson_interval_known_values():
    # Wilson (1927) / Newcombe (1998): 8 of 10 -> (0.4902, 0.9433); 0 of 10 -> (0, 0.2775)
    lo, hi = stats.wilson_interval(8, 10)
    assert math.isclose(lo, 0.4902, abs_tol=1e-4) and math.isclose(hi, 0.9433, abs_tol=1e-4)
    lo, hi = stats.wilson_interval(0, 10)
    assert lo == 0.0 and math.isclose(hi, 0.2775, abs_tol=1e-4)
    assert stats.wilson_interval(10, 10)[1] == 1.0


def test_cvar_and_describe():
    values = np.arange(1, 101, dtype=float)  # 1..100
    assert stats.cvar(values, 0.95) == np.mean([96, 97, 98, 99, 100])
    d = stats.describe(values)
    assert d["mean"] == 50.5 and d["p50"] == 50.5 and math.isclose(d["p95"], 95.05)
    assert math.isclose(d["std"], np.std(values, ddof=1))
    assert stats.describe(np.array([np.nan]))["mean"] is None


def test_summarize_counts_failures_and_uses_ok_rows_only():
    status = np.array(["ok", "ok", "diverged", "ok", "left_model"])
    out = stats.summarize(status, {"iae": np.array([1.0, 2.0, 1e9, 3.0, np.nan])})
    assert out["count"] == 5 and out["valid"] == 3 and out["valid_rate"] == 0.6
    assert out["valid_rate_ci95"] == list(stats.wilson_interval(3, 5)) and "meets_spec" not in out
    assert not any("success" in key or key == "ok" for key in out)
    assert out["failures"] == {"diverged": 1, "left_model": 1}
    assert out["metrics"]["iae"]["mean"] == 2.0


def test_meets_spec_is_valid_and_within_every_bound_and_nan_never_is():
    valid = np.array([True, True, True, False, True, True])
    metrics = {"iae": np.array([1.0, 2.0, 0.5, 0.1, np.nan, 1.0]),
               "overshoot_deg": np.array([0.1, 0.1, 0.9, 0.0, 0.0, np.nan])}
    spec = {"iae": 1.0, "overshoot_deg": 0.5}
    # row 0 meets both (a bound is inclusive); 1 over iae; 2 over overshoot; 3 failed though within;
    # 4 and 5 have a NaN metric, never within its bound
    assert stats.meets_spec(valid, metrics, spec).tolist() == [True, False, False, False, False, False]
    # a bound on a metric not there, or on rows it does not apply to, does not bind
    assert stats.meets_spec(valid, metrics, {"itae": 1.0}).tolist() == valid.tolist()
    applies = {"overshoot_deg": np.array([True, True, True, True, True, False])}
    assert stats.meets_spec(valid, metrics, spec, applies).tolist() == [True, False, False, False, False, True]
    assert stats.meets_spec(valid, metrics, {}).tolist() == valid.tolist()


def test_summarize_with_meets_and_an_older_summary_read_with_the_new_keys():
    status = np.array(["ok", "ok", "diverged", "ok"])
    out = stats.summarize(status, {}, meets=np.array([True, False, False, True]))
    assert (out["valid"], out["meets_spec"], out["meets_spec_rate"]) == (3, 2, 0.5)
    assert out["meets_spec_rate_ci95"] == list(stats.wilson_interval(2, 4))
    old = {"count": 4, "ok": 3, "success_rate": 0.75, "success_rate_ci95": [0.3, 0.95], "failures": {}, "metrics": {}}
    new = stats.readable(old)
    assert (new["valid"], new["valid_rate"], new["valid_rate_ci95"]) == (3, 0.75, [0.3, 0.95]) and new["ok"] == 3
    assert stats.readable(out) is out
    summary = {"by_controller": {"a": old}, "by_part": {"p": {"a": old}}, "by_group": {"g": {"1": {"a": old}}}}
    read = stats.readable_summary(summary)
    assert read["by_controller"]["a"]["valid"] == read["by_part"]["p"]["a"]["valid"] == read["by_group"]["g"]["1"]["a"]["valid"] == 3
    assert "valid" not in summary["by_controller"]["a"]   # the summary read is not changed
