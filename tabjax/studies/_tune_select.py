"""Never worse than the defaults: tuned gains replace them only where a validation set says so.

The validation draws are a set of their own (another seed than the training and held-out
draws). The defaults and the tuned gains run on the same draws, and the tuned ones are kept only
if they beat the defaults there by more than the noise, by a paired test at 5 %:

- ``objective.kind = "success"``: the exact McNemar test of "meets the spec" on each draw (the
  draws only one of the two passes decide it), and more draws passed by the tuned gains;
- ``kind = "metric"``: a paired bootstrap (4000 resamples, fixed seed) of the training loss
  (mean + lambda CVaR over the draws, a failed draw counted as 2 x the worst valid loss of either
  gain set + the invalid weight), whose 95 % interval of tuned - defaults lies below 0.

Otherwise the result says "no significant improvement over the defaults" and keeps them.
"""
from __future__ import annotations

import numpy as np

from tabjax.report import stats
from tabjax.studies import _tune_objective as tune_objective, _tune_rows as tune_rows

LEVEL = 0.05


def _losses(problem, terms, status, worst: float) -> np.ndarray:
    return np.where(np.asarray(status) == 0, np.asarray(terms, float), tune_objective.failed_value(problem, worst))


def _statistic(problem):
    o = problem.objective

    def value(losses):
        return float(np.mean(losses)) + o["cvar_weight"] * stats.cvar(losses, o["cvar_level"]) if o["cvar_weight"] \
            else float(np.mean(losses))

    return value


def compare_on(problem, default, tuned) -> dict:
    """The paired test of two gain sets' (metrics, status, terms) on the same draws."""
    (m0, s0, t0), (m1, s1, t1) = default, tuned
    if problem.objective["kind"] == "success":
        a, b = stats.meets_spec(np.asarray(s0) == 0, m0, problem.spec), stats.meets_spec(np.asarray(s1) == 0, m1, problem.spec)
        improved, worsened = int(np.count_nonzero(b & ~a)), int(np.count_nonzero(a & ~b))
        p = stats.mcnemar_exact(improved, worsened)
        return {"test": "McNemar (exact), meets spec", "default": int(a.sum()), "tuned": int(b.sum()),
                "count": int(a.size), "improved": improved, "worsened": worsened, "p_value": p,
                "difference": paired_rate(a, b), "significant": bool(improved > worsened and p < LEVEL)}
    ok = np.concatenate([np.asarray(t0)[np.asarray(s0) == 0], np.asarray(t1)[np.asarray(s1) == 0]])
    worst = float(np.max(ok)) if ok.size and np.all(np.isfinite(ok)) else 0.0
    l0, l1 = _losses(problem, t0, s0, worst), _losses(problem, t1, s1, worst)
    d = stats.paired_difference(l0, l1, _statistic(problem), seed=problem.seed)
    return {"test": "paired bootstrap, training loss", "default": _statistic(problem)(l0),
            "tuned": _statistic(problem)(l1), "count": int(l0.size), "difference": d,
            "significant": bool(d["ci95"][1] < 0.0)}


def paired_rate(first: np.ndarray, second: np.ndarray) -> dict:
    """second - first success rate on the same draws, with its paired bootstrap 95 % interval."""
    return stats.paired_difference(np.asarray(first, float), np.asarray(second, float))


def decide(problem, rows, z_tuned, trained_better: bool, evaluated=None) -> dict:
    """Keep the tuned gains (search coordinates ``z_tuned``) or the defaults, from the validation
    draws (``rows``: a tabjax.studies._tune_rows.Rows; ``evaluated``: the (defaults, tuned)
    validation results when already run). Returns {keep: "tuned" | "defaults", reason, test,
    validation: each gain set's success record}."""
    zero = np.zeros_like(np.asarray(z_tuned, float))
    if not trained_better or not np.any(z_tuned):
        default = evaluated[0] if evaluated else rows.candidates(zero[None], problem.validation)[0]
        return {"keep": "defaults", "reason": "the search found nothing better than the defaults on the training loss",
                "test": None, "validation": {"default": tune_rows.success_record(problem, *default[:2])}}
    default, tuned = evaluated or rows.candidates(np.stack([zero, np.asarray(z_tuned, float)]), problem.validation)
    test = compare_on(problem, default, tuned)
    record = {"default": tune_rows.success_record(problem, *default[:2]),
              "tuned": tune_rows.success_record(problem, *tuned[:2])}
    if test["significant"]:
        return {"keep": "tuned", "reason": f"better than the defaults on the validation draws ({words(test)})",
                "test": test, "validation": record}
    return {"keep": "defaults", "reason": f"no significant improvement over the defaults ({words(test)})",
            "test": test, "validation": record}


def words(test: dict) -> str:
    """A test's outcome in a few words, with its numbers."""
    if test["test"].startswith("McNemar"):
        return (f"meets spec {test['tuned']}/{test['count']} tuned vs {test['default']}/{test['count']} default, "
                f"{test['improved']} draws gained and {test['worsened']} lost, McNemar p = {test['p_value']:.3g}")
    d = test["difference"]
    return (f"loss {test['tuned']:.4g} tuned vs {test['default']:.4g} default, difference {d['difference']:.4g} "
            f"[{d['ci95'][0]:.4g}, {d['ci95'][1]:.4g}] (paired bootstrap, 95 %)")

