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


def meets_spec(valid: np.ndarray, metrics: dict, spec: dict, applies: dict | None = None) -> np.ndarray:
    """Per rollout: valid and within every bound of ``spec`` (metric -> upper bound). The one
    meaning of meeting a specification, for a comparison's held-out tables and a sweep's report.
    A NaN metric never meets its bound (a failed rollout's UNREACHED metrics are NaN, and a
    failed rollout is not valid either); a bound on a metric ``metrics`` does not hold, or on the
    rows where ``applies[metric]`` is False (a metric that does not apply there, e.g. overshoot
    of a sine reference), does not bind."""
    good = np.asarray(valid, bool).copy()
    for name, bound in spec.items():
        if name not in metrics:
            continue
        values = np.asarray(metrics[name], float)
        within = ~np.isnan(values) & (values <= bound)   # explicit: NaN is never within a bound
        if applies is not None and name in applies:
            within |= ~np.asarray(applies[name], bool)
        good &= within
    return good


def rate(k: int, n: int, key: str) -> dict:
    """{key: k, key_rate: k / n, key_rate_ci95: its 95 % Wilson interval}."""
    return {key: k, f"{key}_rate": k / n if n else None, f"{key}_rate_ci95": list(wilson_interval(k, n))}


def summarize(status: np.ndarray, metrics: dict, meets: np.ndarray | None = None) -> dict:
    """count, the valid rollouts (status == 'ok': their count, rate and Wilson interval), with
    ``meets`` (per rollout: :func:`meets_spec`) those meeting the specification likewise, and
    per-metric statistics over the valid rollouts."""
    status = np.asarray(status)
    ok = status == "ok"
    n = int(ok.size)
    out = {"count": n, **rate(int(ok.sum()), n, "valid")}
    if meets is not None:
        out.update(rate(int(np.count_nonzero(meets)), n, "meets_spec"))
    out["failures"] = {s: int((status == s).sum()) for s in sorted(set(status.tolist())) if s != "ok"}
    out["metrics"] = {name: describe(np.asarray(values, float)[ok]) for name, values in metrics.items()}
    return out


OLD_KEYS = {"ok": "valid", "success_rate": "valid_rate", "success_rate_ci95": "valid_rate_ci95"}


def readable(block: dict) -> dict:
    """A summary.json block with the current keys: a summary written before sweeps said valid
    (``ok``, ``success_rate``, ``success_rate_ci95``, all of status ok) gets ``valid``,
    ``valid_rate`` and ``valid_rate_ci95`` beside them."""
    if not isinstance(block, dict) or "valid" in block or "ok" not in block:
        return block
    return {**block, **{new: block[old] for old, new in OLD_KEYS.items() if old in block}}


def readable_summary(summary: dict) -> dict:
    """Every block of a sweep's summary.json (per controller, part and group) :func:`readable`."""
    if not isinstance(summary, dict):
        return summary
    out = dict(summary)
    if isinstance(out.get("by_controller"), dict):
        out["by_controller"] = {c: readable(b) for c, b in out["by_controller"].items()}
    if isinstance(out.get("by_part"), dict):
        out["by_part"] = {p: {c: readable(b) for c, b in block.items()} for p, block in out["by_part"].items()}
    if isinstance(out.get("by_group"), dict):
        out["by_group"] = {g: {v: {c: readable(b) for c, b in block.items()} for v, block in groups.items()}
                           for g, groups in out["by_group"].items()}
    return out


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
