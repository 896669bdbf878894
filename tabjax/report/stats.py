"""Summary statistics of sweep outcomes."""
from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion (0, 1 when n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    return (0.0 if successes == 0 else lo), (1.0 if successes == n else hi)


def cvar(values: np.ndarray, level: float = 0.95) -> float:
    """Conditional value at risk: the mean of the worst (largest) 1 - level fraction of values,
    at least one value (metrics are costs: larger is worse)."""
    v = np.sort(np.asarray(values, float))
    k = max(1, int(math.ceil((1 - level) * v.size - 1e-9)))
    return float(v[-k:].mean())


def describe(values: np.ndarray) -> dict:
    """mean, std, p5, p50, p95 and cvar95 of finite values (None for an empty set)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {k: None for k in ("mean", "std", "p5", "p50", "p95", "cvar95")}
    p5, p50, p95 = np.percentile(v, [5, 50, 95])
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "p5": float(p5), "p50": float(p50), "p95": float(p95), "cvar95": cvar(v)}


def summarize(status: np.ndarray, metrics: dict) -> dict:
    """count, ok count, success rate with its Wilson interval, and per-metric statistics over the
    ``ok`` rollouts (status == 'ok')."""
    ok = np.asarray(status) == "ok"
    n, k = int(ok.size), int(ok.sum())
    lo, hi = wilson_interval(k, n)
    return {
        "count": n,
        "ok": k,
        "success_rate": k / n if n else None,
        "success_rate_ci95": [lo, hi],
        "failures": {s: int((np.asarray(status) == s).sum()) for s in sorted(set(np.asarray(status).tolist())) if s != "ok"},
        "metrics": {name: describe(np.asarray(values, float)[ok]) for name, values in metrics.items()},
    }


def mcnemar_exact(improved: int, worsened: int) -> float:
    """Two-sided exact McNemar p-value of paired binary outcomes: ``improved`` pairs where only
    the second succeeds, ``worsened`` where only the first does; under no difference each
    discordant pair is a fair coin (1.0 when there is none)."""
    n = improved + worsened
    if n == 0:
        return 1.0
    k = min(improved, worsened)
    # P(X <= k) for X ~ Binomial(n, 1/2), summed in logs so that n in the thousands stays exact
    logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2.0) for i in range(k + 1)]
    top = max(logs)
    tail = math.exp(top) * sum(math.exp(v - top) for v in logs)
    return min(1.0, 2.0 * tail)


def paired_difference(first: np.ndarray, second: np.ndarray, statistic=np.mean, resamples: int = 4000,
                      seed: int = 0, level: float = 0.95) -> dict:
    """statistic(second) - statistic(first) over paired draws (the same index is the same draw),
    with its percentile bootstrap interval: the draws resampled jointly, ``resamples`` times from
    a fixed seed (the same answer on every run)."""
    a, b = np.asarray(first, float), np.asarray(second, float)
    if a.shape != b.shape or a.ndim != 1 or a.size == 0:
        raise ValueError(f"paired_difference: two equal non-empty 1-D samples, got {a.shape} and {b.shape}")
    rng = np.random.default_rng([seed, 1729])
    index = rng.integers(0, a.size, size=(resamples, a.size))
    boot = np.array([statistic(b[i]) - statistic(a[i]) for i in index])
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return {"difference": float(statistic(b) - statistic(a)), "ci95": [float(lo), float(hi)],
            "resamples": resamples, "seed": seed}


def meets_spec(metrics: dict, status: np.ndarray, spec: dict) -> np.ndarray:
    """Per rollout: valid (status 0 or "ok") and within every bound of ``spec`` (metric <= bound).
    A failed rollout's unreached metrics are NaN, and NaN <= bound is False: it never meets it."""
    status = np.asarray(status)
    good = (status == "ok") if status.dtype.kind in "US" else (status == 0)
    for name, bound in spec.items():
        good = good & (np.asarray(metrics[name], float) <= bound)
    return good
