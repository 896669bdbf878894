"""``tabjax identify``'s report.md, its figures and identified.toml.

identified.toml carries the identified model in the form every definition file reads:

- ``[base.set]``: each fitted leaf at its identified value (the delay as an integer). Any
  definition runs around the identified model with ``include = "identified.toml"`` or one
  ``--set include="..."`` (tabjax.definitions._reading.with_includes), or with the ``--set
  base.set.LEAF=VALUE`` flags the file lists in its first comment;
- ``[[axis]]``: each continuous leaf's 95 % interval as a ``uniform`` range (``loguniform`` for a
  leaf fitted in log space), to paste into a sweep whose axes should cover what the log could
  not pin down.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from tabjax.report import figures as figs


def _axes(figsize):
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig, fig.subplots()


def set_flags(record: dict) -> list[str]:
    """The ``--set`` flags that put every identified leaf into another definition's [base.set]."""
    return [f"--set base.set.{leaf}={_value(leaf, row['value'])}" for leaf, row in record["leaves"].items()]


def _value(leaf: str, value) -> str:
    return str(int(value)) if leaf == "actuator.delay_steps" else format(float(value), ".6g")


def toml_fragment(record: dict) -> str:
    """identified.toml (module docstring)."""
    lines = ["# the model identified from " + record["log"]["path"] + " by tabjax identify",
             "# run a study around it:  tabjax sweep NAME --set include='\"PATH/identified.toml\"'",
             "# or:  tabjax sweep NAME " + " ".join(set_flags(record)), "", "[base.set]"]
    for leaf, row in record["leaves"].items():
        lines.append(f'"{leaf}" = {_value(leaf, row["value"])}')
    for leaf, row in record["leaves"].items():
        if leaf == "actuator.delay_steps":
            continue
        lo, hi = row["ci95"]
        sampler = "loguniform" if row.get("log_space") and lo > 0 else "uniform"
        note = "" if row.get("identifiable", True) else "   # not determined by this log"
        lines += ["", "[[axis]]", f'leaf = "{leaf}"', f"{sampler} = [{lo:.6g}, {hi:.6g}]{note}"]
    return "\n".join(lines) + "\n"


def figures(stage: Path, log, predicted: np.ndarray) -> dict:
    """overlay.png (measured and predicted angle) and residuals.png; {name: file}."""
    t = log.t_s - log.t_s[0]
    fig, ax = _axes((8, 3.2))
    ax.plot(t, log.angle_deg, color="0.3", lw=1.0, label="measured")
    ax.plot(t, predicted, color="tab:red", lw=1.0, ls="--", label="identified model (multiple shooting)")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tip angle [deg]")
    ax.legend(loc="best", fontsize=8)
    out = {"overlay": figs.save(fig, stage / "overlay.png")}
    fig, ax = _axes((8, 2.6))
    ax.plot(t, log.angle_deg - predicted, color="tab:blue", lw=0.6)
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("measured - predicted [deg]")
    out["residuals"] = figs.save(fig, stage / "residuals.png")
    return out


def markdown(record: dict, figures_: dict) -> str:
    """report.md: the fit, the leaves with their intervals, the identifiability table, figures."""
    log, method, starts = record["log"], record["method"], record["starts"]
    lines = [f"# Identified model: {Path(log['path']).name}", "",
             f"{log['rows']} samples at {log['period_s']:g} s ({log['duration_s']:g} s); friction "
             f"`{method['friction']}`, channel `{', '.join(method['channel']) or 'none'}`, plant step "
             f"{method['plant_step_s']:g} s; {method['segments']} segments of {method['segment_samples']} samples. "
             f"Residual RMS {record['residual_rms_deg']:.4g} deg; {starts['reached_best']} of {starts['count']} "
             f"starts reached the best fit; {record['wall_s']:.1f} s.", "",
             "| leaf | value | se | 95 % interval | identifiable |", "|---|---|---|---|---|"]
    for leaf, row in record["leaves"].items():
        lo, hi = row["ci95"]
        lines.append(f"| `{leaf}` | {row['value']:.6g} | {row['se']:.3g} | [{lo:.6g}, {hi:.6g}] | "
                     f"{'yes' if row.get('identifiable', True) else '**no**'} |")
    if record.get("delay_profile"):
        prof = record["delay_profile"]
        lines += ["", "Delay profile (sum of squared residuals at each delay): " +
                  ", ".join(f"{d}: {c:.4g}" for d, c in zip(prof["delays"], prof["cost"]))]
    if any("bootstrap" in row for row in record["leaves"].values()):
        lines += ["", "| leaf | bootstrap se | bootstrap 95 % |", "|---|---|---|"]
        for leaf, row in record["leaves"].items():
            if "bootstrap" in row:
                b = row["bootstrap"]
                lines.append(f"| `{leaf}` | {b['se']:.3g} | [{b['ci95'][0]:.6g}, {b['ci95'][1]:.6g}] |")
    lines += ["", "## Identifiability", "", _identifiability(record), "",
              f"![overlay]({figures_['overlay']})", "", f"![residuals]({figures_['residuals']})", ""]
    return "\n".join(lines)


def _identifiability(record: dict) -> str:
    corr = record["correlation"]
    names = corr["leaves"]
    rows = ["| | " + " | ".join(f"`{n}`" for n in names) + " |", "|---" * (len(names) + 1) + "|"]
    for name, row in zip(names, corr["matrix"]):
        rows.append(f"| `{name}` | " + " | ".join(f"{v:+.3f}" for v in row) + " |")
    sv = record["singular_values"]
    text = ["Correlations of the fitted leaves:", "", *rows, "",
            "Singular values of the column-scaled information: " + ", ".join(f"{v:.3g}" for v in sv) + "."]
    if not record["flags"]:
        text += ["", "Every leaf is determined by this log: no pair correlates beyond 0.95, no relative standard "
                 "error exceeds 0.5."]
    for flag in record["flags"]:
        if flag["kind"] == "correlated":
            a, b = flag["leaves"]
            text += ["", f"- `{a}` and `{b}` cannot be told apart from this log (correlation "
                         f"{flag['correlation']:+.3f}): their sum or difference is determined, not each."]
        elif flag["kind"] == "undetermined":
            text += ["", f"- `{flag['leaves'][0]}` is not determined by this log (relative standard error "
                         f"{flag['relative_se']:.3g}): its value is not to be trusted; its interval is the range to sweep."]
        else:
            text += ["", f"- a weak direction ({flag['ratio']:.2g} of the strongest) mixes "
                         + ", ".join(f"`{n}`" for n in flag["leaves"]) + "."]
    return "\n".join(text)
