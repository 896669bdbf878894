"""``tabjax rare``'s outputs: ``report.md`` (the inputs, the failure event, each estimate with
its coefficient of variation, interval, rollouts and wall time, the convergence against rollouts,
the most probable failure point) and the figures (the subset levels or the cross-entropy
proposal against the failure samples, in the two inputs the failure point moves most; the
estimate against rollouts), from estimate.json's payload (tabjax.studies.rare)."""
from __future__ import annotations

import math

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from tabjax.report.figures import save

LABELS = {"subset": "subset simulation", "cross_entropy": "cross-entropy IS", "monte_carlo": "plain Monte Carlo"}


def _g(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def estimate_line(row: dict) -> str:
    """One line per estimate: the probability with its interval, or the rule-of-three bound."""
    name = LABELS[row["method"]]
    if row["probability"] is None:
        bound = row["upper_bound"]
        return (f"{name}: no failure in {row['rollouts']} rollouts"
                + (f"; P < {bound:.3g} (rule of three on the rollouts that support it)" if bound else "; no estimate"))
    lo, hi = row["interval_95"]
    return (f"{name}: P = {row['probability']:.3g} [{lo:.3g}, {hi:.3g}] (95 %), CoV {row['cov']:.2f}, "
            f"{row['rollouts']} rollouts, {row['wall_s']:.0f} s")


def _failure_text(failure: dict) -> str:
    if "spec" in failure:
        return ("an invalid rollout (diverged, left the model, non-finite) or one outside the specification: "
                + ", ".join(f"{k} > {v:g}" for k, v in failure["spec"].items()))
    return f"an invalid rollout or {failure['metric']} > {failure['threshold']:g}"


def _distribution(x: dict) -> str:
    a = x["args"]
    return {"normal": lambda: f"normal(mean {a[0]:.4g}, sd {a[1]:.3g})",
            "lognormal": lambda: f"lognormal(median {a[0]:.4g}, sigma of log {a[1]:.3g})",
            "uniform": lambda: f"uniform[{a[0]:.4g}, {a[1]:.4g}]",
            "truncnormal": lambda: f"normal(mean {a[0]:.4g}, sd {a[1]:.3g}) truncated to [{a[2]:.4g}, {a[3]:.4g}]"}[
        x["distribution"]]()


def report_markdown(plan, payload: dict) -> str:
    """report.md of one study."""
    lines = [f"# Rare failure probability: {payload['name']}", "", payload["description"], "",
             f"Controller `{payload['controller']}` on `{payload['experiment']}`, tf = {payload['final_time_s']:g} s, "
             f"{payload['dtype']}; seed {payload['seed']}{' (quick run)' if payload['quick'] else ''}.", "",
             f"**Failure**: {_failure_text(payload['failure'])}.", "", "## Inputs", "",
             "| input | leaf | distribution (internal units) | source |", "|---|---|---|---|"]
    for x in payload["inputs"]:
        lines.append(f"| {x['column']} | `{x['leaf']}` | {_distribution(x)} | {x['source'] or ''} |")
    lines += ["", "## Estimates", "",
              "| estimator | P | 95 % interval | CoV | rollouts | wall [s] | plain MC for the same CoV | fraction |",
              "|---|---|---|---|---|---|---|---|"]
    for row in payload["estimates"]:
        if row["probability"] is None:
            bound = row["upper_bound"]
            lines.append(f"| {LABELS[row['method']]} | no failure seen | "
                         f"{'P < ' + format(bound, '.3g') + ' (rule of three)' if bound else 'no bound'} | | "
                         f"{row['rollouts']} | {row['wall_s']:.0f} | | |")
            continue
        lo, hi = row["interval_95"]
        n_mc = row.get("plain_mc_rollouts_same_cov")
        lines.append(f"| {LABELS[row['method']]} | {row['probability']:.3g} | [{lo:.3g}, {hi:.3g}] | {row['cov']:.2f} | "
                     f"{row['rollouts']} | {row['wall_s']:.0f} | {_g(n_mc)} | {_g(row.get('rollouts_fraction_of_plain_mc'))} |")
    lines += ["", "No estimate is a probability of 0: where no failure is seen, the row gives the bound the rollouts "
              "support (3 / n for Monte Carlo; for subset simulation the upper end of the last level's "
              "95 % interval times 3 / N) and says so. The interval of subset simulation and of importance sampling is symmetric "
              "in log P with the estimator's coefficient of variation (Au & Beck's, with the chains' correlation, "
              "for subset simulation; the weights' sample variance for importance sampling); Monte Carlo's is "
              "Wilson's.", "", "## Convergence against rollouts", ""]
    for row in payload["estimates"]:
        hist = ", ".join(f"{n}: {_g(p)}" for n, p in row["history"])
        lines.append(f"- {LABELS[row['method']]} (rollouts: estimate so far): {hist}")
        if row["method"] == "subset":
            lines.append("  - levels (threshold of g, conditional probability, gamma): " + "; ".join(
                f"{s['threshold']:.4g}, {s['conditional_probability']:.3g}, {s['gamma']:.2f}" for s in row["stages"]))
    lines += ["", "## Most probable failure point", ""]
    point = payload["most_probable_failure"]
    if point is None:
        lines.append("No failing rollout was seen.")
    else:
        lines.append(f"The failing draw nearest the nominal point in the standard normal space (distance "
                     f"{point['distance']:.3g}, so Phi(-{point['distance']:.3g}) = "
                     f"{_phi_minus(point['distance']):.3g} is its first-order probability):")
        lines += ["", "| input | u | value |", "|---|---|---|"]
        for (name, value), u in zip(point["inputs"].items(), point["u"]):
            lines.append(f"| {name} | {u:+.3f} | {value:.6g} |")
        metrics = point.get("metrics")
        if metrics:
            shown = ", ".join(f"{k} {v:.4g}" for k, v in metrics.items() if k != "status")
            lines += ["", f"Its rollout: status {metrics['status']} ({'valid' if metrics['status'] == 0 else 'invalid'}); "
                      f"{shown}."]
    search = payload["search"]
    if search is not None:
        lines += ["", f"The cross-entropy proposal started at the gradient search's failing point "
                  f"({search['rollouts_with_gradient']} rollouts with gradients, {search['wall_s']:.0f} s)"
                  if search["found_failure"] else
                  f"The gradient search found no failing point in {search['rollouts_with_gradient']} rollouts "
                  "with gradients: the cross-entropy proposal started at the nominal point."]
    lines += ["", f"Wall time {payload['wall_s']:.0f} s.", ""]
    return "\n".join(lines)


def _phi_minus(beta: float) -> float:
    return 0.5 * math.erfc(beta / math.sqrt(2))


def _axes(figsize):
    """One axes on a new figure with its own Agg canvas (no pyplot, as tabjax.report.figures)."""
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig, fig.subplots()


def figures(stage, plan, estimates, payload: dict) -> list:
    """levels.png (subset simulation), proposal.png (cross-entropy) and convergence.png."""
    names = [x.column for x in plan.inputs]
    point = payload["most_probable_failure"]
    if point is not None and len(names) > 1:
        i, j = np.argsort(-np.abs(point["u"]))[:2]
    else:
        i, j = 0, min(1, len(names) - 1)
    written = []
    for e in estimates:
        if e.method == "monte_carlo" or not e.samples:
            continue
        fig, ax = _axes((6.5, 5.5))
        stages = list(dict.fromkeys(s for s, _, _ in e.samples))
        for s, u, g in e.samples:
            k = stages.index(s)
            label = f"level {s}" if e.method == "subset" else ("final proposal" if s == "final" else f"iteration {s}")
            seen = ax.get_legend_handles_labels()[1]
            ax.scatter(u[:, i], u[:, j] if j != i else np.zeros(len(u)), s=3, color=f"C{k % 10}", alpha=0.35,
                       label=None if label in seen else label)
        fail = [(u, g) for _, u, g in e.samples]
        fu = np.concatenate([u[g <= 0] for u, g in fail])
        if len(fu):
            ax.scatter(fu[:, i], fu[:, j] if j != i else np.zeros(len(fu)), s=6, color="k", marker="x", label="failures")
        if point is not None:
            ax.scatter([point["u"][i]], [point["u"][j] if j != i else 0.0], s=80, color="red", marker="*",
                       label="most probable failure")
        ax.set_xlabel(f"u of {names[i]} (standard normal)")
        ax.set_ylabel(f"u of {names[j]} (standard normal)" if j != i else "")
        ax.set_title(f"{payload['name']}: {LABELS[e.method]}")
        ax.legend(fontsize=7, markerscale=2, loc="best")
        written.append(save(fig, stage / ("levels.png" if e.method == "subset" else "proposal.png")))
    fig, ax = _axes((6.5, 4.5))
    for row in payload["estimates"]:
        pts = [(n, p) for n, p in row["history"] if p is not None]
        if pts:
            ax.loglog(*zip(*pts), marker="o", label=LABELS[row["method"]])
        if row["probability"] is not None:
            ax.errorbar([row["rollouts"]], [row["probability"]],
                        yerr=[[row["probability"] - row["interval_95"][0]], [row["interval_95"][1] - row["probability"]]],
                        color="k", capsize=4)
    ax.set_xlabel("rollouts")
    ax.set_ylabel("estimate (levels: P(F_i) so far)")
    ax.set_title(f"{payload['name']}: estimate against rollouts (95 % intervals at the end)")
    ax.legend(fontsize=8)
    written.append(save(fig, stage / "convergence.png"))
    return written
