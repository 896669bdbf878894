"""``tabjax worst``'s text outputs: ``report.md`` (the set, the worst members by search and by
Monte Carlo, the sensitivity ranking) and the rows of ``sensitivities.csv``, from the study's
results (tabjax.studies.worst)."""
from __future__ import annotations

import math

import numpy as np

from tabjax.definitions._worst import SURROGATE, WorstCaseStudy


def sensitivity_rows(controller: str, s: dict) -> list:
    """Rows of sensitivities.csv (ranked per metric by the median |normalised| over the MC set)."""
    rows = []
    mc = slice(1, None) if s["normalised"].shape[0] > 1 else slice(0, 1)
    for i, metric in enumerate(s["metrics"]):
        block = np.abs(s["normalised"][mc, i, :])
        counted = np.isfinite(block).sum(axis=0)
        med = np.array([np.median(col[np.isfinite(col)]) if n else math.nan for col, n in zip(block.T, counted)])
        order = np.argsort(-np.nan_to_num(med, nan=-1.0))
        for rank, j in enumerate(order, start=1):
            dist = s["normalised"][mc, i, j]
            finite = dist[np.isfinite(dist)]
            rows.append({
                "controller": controller, "metric": metric, "parameter": s["parameters"][j], "rank": rank,
                "nominal_value": s["vectors"][0, j], "metric_at_nominal": s["values"][0, i],
                "gradient_at_nominal": s["jacobian"][0, i, j], "elasticity_at_nominal": s["elasticity"][0, i, j],
                "normalised_at_nominal": s["normalised"][0, i, j],
                "normalised_median_abs": med[j],
                "normalised_p10": float(np.percentile(finite, 10)) if finite.size else math.nan,
                "normalised_p90": float(np.percentile(finite, 90)) if finite.size else math.nan,
                "members": int(finite.size),
            })
    return rows


# ----------------------------------------------------------------------------- outputs


def report_markdown(plan: WorstCaseStudy, results: list, wall_s: float) -> str:
    """report.md: the set, the worst members by search and by Monte Carlo, the sensitivity ranking."""
    u = plan.uset
    lines = [f"# Worst-case search: {plan.name}", "", plan.definition.get("description", ""), "",
             f"Objective: maximise `{plan.metric}`" + (" (climbed through its smooth surrogate "
                                                        f"`{SURROGATE[plan.metric]}`)" if plan.metric in SURROGATE else "")
             + f". Search: projected gradient ascent (Adam on the box, the normalised gradient on the coefficients, cosine-decayed steps), {plan.starts} starts (the nominal point and random members) x "
             f"{plan.steps + 1} evaluations, learning rate {plan.learning_rate:g} in normalised coordinates; "
             "Monte Carlo: the same number of rollouts drawn from the set. Seed "
             f"{plan.seed}; experiment horizon {float(plan.problems[0].params.timing.final_time_s):g} s, "
             f"dtype {plan.problems[0].cfg.dtype}.", "", "## The set", "", "| parameter | low | high | scale |", "|---|---|---|---|"]
    for ax in u.axes:
        lines.append(f"| `{ax.column}` ({', '.join(ax.leaves)}) | {ax.lo:.4g} | {ax.hi:.4g} | {'log' if ax.log else 'linear'} |")
    if u.function:
        f = u.function
        lines.append(f"| `{f.leaf}` Fourier coefficients | ‖c‖₁ ≤ {f.radius_N:g} N | {f.terms} harmonics of "
                     f"{f.fundamental_rad_s:.4g} rad/s (bandwidth {f.bandwidth_rad_s:g} rad/s) | L1 ball |")
    lines += ["", "## Worst members (re-simulated at float64 by the plain rollout)", "",
              f"| controller | nominal {plan.metric} | worst by search | worst by Monte Carlo | search breaks spec | "
              "MC breaks spec | search / MC rollouts | search / MC wall [s] |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        sw, mw = r["search"]["worst"], r["monte_carlo"]["worst"]
        fmt = lambda m: (f"{m['float64']['metrics'][plan.metric]:.4g}" + ("" if m["float64"]["status"] == 0 else " (failed)"))
        lines.append(f"| {r['controller']} | {r['nominal']['metrics'][plan.metric]:.4g} | {fmt(sw)} | {fmt(mw)} | "
                     f"{'yes: ' + '; '.join(sw['float64']['broken']) if sw['float64']['breaks_spec'] else 'no'} | "
                     f"{'yes: ' + '; '.join(mw['float64']['broken']) if mw['float64']['breaks_spec'] else 'no'} | "
                     f"{r['search']['rollouts']} / {r['monte_carlo']['rollouts']} | "
                     f"{r['search']['wall_s']:.0f} / {r['monte_carlo']['wall_s']:.0f} |")
    lines += ["", "A search rollout costs a forward and a reverse pass (the wall times above include compilation), "
              "so at equal wall time Monte Carlo could draw several times more members; the budget compared "
              "here is rollouts. Specifications: " + "; ".join(f"{r['controller']}: " + ", ".join(f"{k} <= {v:g}" for k, v in r['spec'].items())
                                                        for r in results) + ", and every rollout valid.", ""]
    for r in results:
        sw = r["search"]["worst"]
        lines += [f"### {r['controller']}: the worst member found", "", "| parameter | nominal | worst |", "|---|---|---|"]
        for name, value in sw["coordinates"].items():
            lines.append(f"| `{name}` | {r['nominal']['coordinates'][name]:.4g} | {value:.4g} |")
        lines.append("")
    if any(r["sensitivity"] for r in results):
        lines += ["## Sensitivities", "",
                  "Normalised sensitivity S = (dM/dp) x (half the range of p in the set) / M: the relative change of "
                  "the metric M over half the set along p, to first order. Ranked by the median |S| over the "
                  f"Monte Carlo set ({plan.sensitivity_count} members); elasticity (p/M) dM/dp at the nominal point. "
                  "Gradients by reverse mode through the loop (settling time through its surrogate). "
                  "Top five per controller and metric; all in sensitivities.csv.", ""]
        for r in results:
            rows = sensitivity_rows(r["controller"], r["sensitivity"])
            for metric in plan.sensitivity_metrics:
                top = [row for row in rows if row["metric"] == metric][:5]
                cells = ", ".join(f"`{row['parameter']}` {row['normalised_median_abs']:.3g}" for row in top)
                lines.append(f"- **{r['controller']}**, {metric}: {cells}")
        lines.append("")
    lines += [f"Wall time {wall_s:.0f} s."]
    return "\n".join(lines) + "\n"
