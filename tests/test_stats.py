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
    assert out["count"] == 5 and out["ok"] == 3
    assert out["failures"] == {"diverged": 1, "left_model": 1}
    assert out["metrics"]["iae"]["mean"] == 2.0
