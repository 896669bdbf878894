"""Figures (matplotlib, PNG): the paper's Figures 4-8 style responses.

Each figure is a :class:`matplotlib.figure.Figure` on its own Agg canvas, without pyplot: importing
this module selects no global backend and keeps no figure registry."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm, Normalize
from matplotlib.colors import BoundaryNorm, ListedColormap
from matplotlib.figure import Figure

from tabjax.report.stats import wilson_interval


def _subplots(nrows: int = 1, ncols: int = 1, *, figsize=None, layout=None, **kw):
    """(figure, axes) as ``plt.subplots`` gives them (``kw``: sharex, squeeze, gridspec_kw, ...),
    on a new figure with its own Agg canvas."""
    fig = Figure(figsize=figsize, layout=layout)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, **kw)


def save(fig: Figure, path: Path, dpi: int = 100, tight: bool = True) -> str:
    """Write ``fig`` to ``path`` (PNG at ``dpi``; ``tight``: tight_layout first) and return the
    file name."""
    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    return Path(path).name


CONTROLLER_STYLE = {
    "initial": dict(color="0.35", ls="-", lw=1.6, label="initial (paper) gains"),
    "refined": dict(color="tab:red", ls="--", lw=2.0, label="refined gains"),
    "afsmc": dict(color="tab:orange", ls="--", lw=2.0, label="proposed (AFSMC)"),
    "pid": dict(color="goldenrod", ls=":", lw=1.8, label="PID"),
    "smpi": dict(color="tab:green", ls="-.", lw=1.5, label="SMPI"),
    "lqr": dict(color="tab:purple", ls="-", lw=1.2, label="LQR"),
}


def response_figure(path: Path, title: str, trajectories: dict, events=()) -> None:
    """Three panels over time: alpha and reference [deg]; error e = alpha_d - alpha [deg];
    |e| on a log scale (shows residual errors the linear panel cannot). ``trajectories`` maps a
    controller name to arrays t, alpha_deg, alpha_ref_deg, error_deg."""
    fig, axes = _subplots(3, 1, figsize=(9, 8.5), sharex=True, gridspec_kw=dict(height_ratios=[2.2, 1.3, 1.3]))
    first = next(iter(trajectories.values()))
    axes[0].plot(first["t"], first["alpha_ref_deg"], color="tab:blue", lw=2.2, label="reference")
    for name, tr in trajectories.items():
        style = CONTROLLER_STYLE.get(name, dict(label=name))
        axes[0].plot(tr["t"], tr["alpha_deg"], **style)
        axes[1].plot(tr["t"], tr["error_deg"], **style)
        axes[2].semilogy(tr["t"], np.maximum(np.abs(tr["error_deg"]), 1e-8), **style)
    for t_event in events:
        for ax in axes:
            ax.axvline(t_event, color="0.6", lw=0.8, ls="--")
    axes[0].set_ylabel("bending angle α [deg]")
    axes[1].set_ylabel("error e [deg]")
    axes[2].set_ylabel("|e| [deg] (log)")
    axes[2].set_ylim(1e-7, None)
    axes[2].set_xlabel("time [s]")
    axes[0].set_title(title)
    axes[0].legend(loc="best", fontsize=9, ncol=2)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    save(fig, path, dpi=110)


STATUS_COLORS = {"ok": "#4daf4a", "diverged": "#e41a1c", "left_model": "#984ea3", "nonfinite": "#000000"}
DEFAULT_SWEEP_METRICS = ("iae", "settling_time_s", "final_error_deg", "status")
METRIC_LABELS = {
    "iae": "IAE [deg s]", "ise": "ISE [deg² s]", "itae": "ITAE [deg s²]", "overshoot_deg": "overshoot [deg]",
    "settling_time_s": "settling time [s]", "final_error_deg": "final error [deg]",
    "max_error_after_3s_deg": "max |e| after 3 s [deg]", "disturbance_peak_deg": "disturbance peak [deg]",
    "disturbance_recovery_s": "disturbance recovery [s]", "effort": "effort ∫μ² [N² s]", "max_abs_u": "max |μ| [N]",
    "tv_u": "TV(μ) [N]", "chattering_power": "chattering power [N²]", "max_tde_error": "max |F − F̂| [N]", "status": "status",
}


def _floats(values):
    return np.array([np.nan if v is None else float(v) for v in values], float)


def _grid(columns, mask, x, y, metric):
    """(xs, ys, Z, failed) on the grid of columns x, y; the median over any other coordinate."""
    xs = np.array(sorted(set(_floats(columns[x][mask]))))
    ys = np.array(sorted(set(_floats(columns[y][mask]))))
    cx, cy = _floats(columns[x][mask]), _floats(columns[y][mask])
    status = columns["status"][mask]
    values = None if metric == "status" else _floats(columns[metric][mask])
    z = np.full((len(ys), len(xs)), np.nan)
    failed = np.zeros((len(ys), len(xs)), bool)
    codes = {name: i for i, name in enumerate(STATUS_COLORS)}
    for i, yv in enumerate(ys):
        for j, xv in enumerate(xs):
            cell = (cx == xv) & (cy == yv)
            if not cell.any():
                continue
            bad = status[cell] != "ok"
            failed[i, j] = bad.any()
            if metric == "status":
                worst = [s for s in status[cell] if s != "ok"]
                z[i, j] = codes[worst[0]] if worst else 0
            else:
                ok_values = values[cell][~bad]
                z[i, j] = np.nanmedian(ok_values) if np.isfinite(ok_values).any() else np.nan
    return xs, ys, z, failed


def _edges(v, log):
    if len(v) == 1:
        return np.array([v[0] * 0.9, v[0] * 1.1]) if log else np.array([v[0] - 0.5, v[0] + 0.5])
    w = np.log(v) if log else v
    mid = (w[1:] + w[:-1]) / 2
    e = np.concatenate([[w[0] - (mid[0] - w[0])], mid, [w[-1] + (w[-1] - mid[-1])]])
    return np.exp(e) if log else e


def _norm(values):
    """Log colour scale when positive values span more than two decades, else linear."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return Normalize(0.0, 1.0)
    lo, hi = float(finite.min()), float(finite.max())
    if lo > 0 and hi / lo > 100:
        return LogNorm(lo, hi)
    spread = max(abs(lo), abs(hi), 1e-12) * 1e-3
    if hi - lo < spread:  # constant up to round-off: do not colour the noise
        return Normalize(lo - spread, hi + spread)
    return Normalize(lo, hi)


def heatmaps(path: Path, columns, mask, controllers, x, y, metric, x_log=False, y_log=False, title="") -> None:
    """One panel per controller, each with its own colour scale: the metric over the (x, y) grid
    (median over ok rollouts); cells with any failed rollout are grey (the failure region)."""
    n = len(controllers)
    fig, axes = _subplots(1, n, figsize=(4.4 * n, 3.9), squeeze=False, sharey=True, layout="constrained")
    for ax, c in zip(axes[0], controllers):
        xs, ys, z, failed = _grid(columns, mask & (columns["controller"] == c), x, y, metric)
        ex, ey = _edges(xs, x_log), _edges(ys, y_log)
        if metric == "status":
            cmap = ListedColormap(list(STATUS_COLORS.values()))
            mesh = ax.pcolormesh(ex, ey, z, cmap=cmap, norm=BoundaryNorm(np.arange(len(STATUS_COLORS) + 1) - 0.5, cmap.N))
        else:
            mesh = ax.pcolormesh(ex, ey, np.ma.masked_invalid(z), cmap="viridis", norm=_norm(z))
            if failed.any():
                ax.pcolormesh(ex, ey, np.ma.masked_where(~failed, np.ones_like(z)), cmap=ListedColormap(["0.55"]))
            bar = fig.colorbar(mesh, ax=ax, pad=0.02)
            bar.set_label(METRIC_LABELS.get(metric, metric), fontsize=8)
            if hasattr(bar.formatter, "set_useOffset"):
                bar.formatter.set_useOffset(False)
        ax.set_xscale("log" if x_log else "linear")
        ax.set_yscale("log" if y_log else "linear")
        label = CONTROLLER_STYLE.get(c, {}).get("label", c)
        ax.set_title(label + (f"  ({int(failed.sum())} failed cells, grey)" if failed.any() else ""), fontsize=10)
        ax.set_xlabel(x)
    axes[0][0].set_ylabel(y)
    if metric == "status":
        bar = fig.colorbar(mesh, ax=axes[0].tolist(), ticks=range(len(STATUS_COLORS)))
        bar.ax.set_yticklabels(list(STATUS_COLORS))
    fig.suptitle(title or METRIC_LABELS.get(metric, metric), fontsize=11)
    save(fig, path, tight=False)  # constrained layout


def lines(path: Path, columns, mask, controllers, x, metric, x_log=False, title="") -> None:
    """The metric against one swept coordinate, a line per controller; failures marked x."""
    fig, ax = _subplots(figsize=(7, 4.2))
    for c in controllers:
        sel = mask & (columns["controller"] == c)
        xs, vals = _floats(columns[x][sel]), _floats(columns[metric][sel])
        order = np.argsort(xs)
        style = CONTROLLER_STYLE.get(c, dict(label=c))
        ax.plot(xs[order], vals[order], marker="o", ms=3, **style)
        bad = columns["status"][sel] != "ok"
        if bad.any():  # a failed rollout's value where it has one, else on the x axis (never reached)
            reached = np.isfinite(vals[bad])
            marks = dict(color=style.get("color", "k"), ms=8, label=f"{c}: failed")
            if reached.any():
                ax.plot(xs[bad][reached], vals[bad][reached], "x", **marks)
                marks["label"] = None
            if not reached.all():
                ax.plot(xs[bad][~reached], np.zeros((~reached).sum()), "x", transform=ax.get_xaxis_transform(), **marks)
    ax.set_xscale("log" if x_log else "linear")
    ax.set_xlabel(x)
    ax.set_ylabel(METRIC_LABELS.get(metric, metric))
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, path)


def cdfs(path: Path, columns, mask, controllers, metric, title="", meets=None) -> None:
    """Empirical CDFs of a metric over the valid (status ok) rollouts, one curve per controller
    (log x when the values span decades); the legend gives each controller's valid rate and,
    with ``meets`` (per row: meets the sweep's spec), the rate meeting the spec."""
    fig, ax = _subplots(figsize=(7, 4.2))
    spans_decades = False
    for c in controllers:
        sel = mask & (columns["controller"] == c)
        ok = columns["status"][sel] == "ok"
        vals = np.sort(_floats(columns[metric][sel])[ok])
        vals = vals[np.isfinite(vals)]
        if vals.size == 0:
            continue
        positive = vals[vals > 0]
        spans_decades |= bool(positive.size and positive.max() / positive.min() > 1e3)
        style = dict(CONTROLLER_STYLE.get(c, dict(label=c)))
        rates = f"{ok.mean():.0%} valid" + (f", {np.mean(meets[sel]):.0%} meet spec" if meets is not None else "")
        style["label"] = f"{style.get('label', c)} ({rates})"
        ax.step(vals, np.arange(1, vals.size + 1) / sel.sum(), where="post", **style)
    if spans_decades:
        ax.set_xscale("log")
    ax.set_xlabel(METRIC_LABELS.get(metric, metric))
    ax.set_ylabel("fraction of all rollouts")
    ax.set_ylim(0, 1.02)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    save(fig, path)


def comparison(path: Path, columns, controllers, metric_names, title="", meets=None) -> None:
    """Per-controller comparison: the valid rate (status ok) with its 95 % Wilson interval, and
    with ``meets`` (per row: meets the sweep's spec) the rate meeting the spec beside it; the
    median and p95 of each metric over the valid rollouts."""

    panels = 1 + len(metric_names)
    fig, axes = _subplots(1, panels, figsize=(3.3 * panels, 3.6), squeeze=False)
    axes = axes[0]
    xs = np.arange(len(controllers))
    colors = [CONTROLLER_STYLE.get(c, {}).get("color", "0.4") for c in controllers]
    def rates(counted):
        out, errs = [], [[], []]
        for c in controllers:
            sel = columns["controller"] == c
            k, n = int(np.count_nonzero(counted[sel])), int(sel.sum())
            lo, hi = wilson_interval(k, n)
            out.append(k / n)
            errs[0].append(max(0.0, k / n - lo))
            errs[1].append(max(0.0, hi - k / n))
        return out, errs

    valid, valid_errs = rates(columns["status"] == "ok")
    if meets is None:
        axes[0].bar(xs, valid, yerr=valid_errs, color=colors, capsize=4)
        axes[0].set_title("valid rate (95 % CI)", fontsize=10)
    else:
        good, good_errs = rates(meets)
        axes[0].bar(xs - 0.2, valid, 0.4, yerr=valid_errs, color=colors, capsize=3, label="valid")
        axes[0].bar(xs + 0.2, good, 0.4, yerr=good_errs, color=colors, alpha=0.45, hatch="//", capsize=3,
                    label="meets spec")
        axes[0].set_title("valid / meets spec (95 % CI)", fontsize=10)
        axes[0].legend(fontsize=8)
    axes[0].set_ylim(0, 1.05)
    for ax, m in zip(axes[1:], metric_names):
        med, p95 = [], []
        for c in controllers:
            sel = (columns["controller"] == c) & (columns["status"] == "ok")
            v = _floats(columns[m][sel])
            v = v[np.isfinite(v)]
            med.append(np.median(v) if v.size else np.nan)
            p95.append(np.percentile(v, 95) if v.size else np.nan)
        ax.bar(xs - 0.2, med, 0.4, color=colors, label="median")
        ax.bar(xs + 0.2, p95, 0.4, color=colors, alpha=0.45, label="p95")
        ax.set_title(METRIC_LABELS.get(m, m), fontsize=10)
        positive = [v for v in med + p95 if np.isfinite(v) and v > 0]
        if positive and max(positive) / min(positive) > 100:
            ax.set_yscale("log")
    for ax in axes:
        ax.set_xticks(xs, controllers)
        ax.grid(True, axis="y", alpha=0.3)
    axes[1 if len(axes) > 1 else 0].legend(fontsize=8)
    fig.suptitle(title, fontsize=11)
    save(fig, path)


def sweep_figures(stage: Path, plan, columns, meets=None) -> list[str]:
    """The figures of a sweep: heatmaps for 2-D grids (failure region marked), lines for 1-D
    grids, CDFs for random sweeps, and a per-controller comparison (``meets``: per row, meets the
    sweep's spec; the CDFs and the comparison then give that rate too). Returns file names."""
    names = []
    wanted = list(plan.figures.get("metrics", DEFAULT_SWEEP_METRICS))
    wanted = [m for m in wanted if m == "status" or m in columns]
    controllers = list(dict.fromkeys(columns["controller"]))
    parts = list(dict.fromkeys(columns["part"])) if "part" in columns else [""]
    for part in parts:
        mask = (columns["part"] == part) if "part" in columns else np.ones(len(columns["status"]), bool)
        job = next(j for j in plan.jobs if j.part == part)
        grid_axes = [a for a in job.axes if not a.random and a.categorical is None]
        random = any(a.random for a in job.axes)
        prefix = f"{part}_" if part else ""
        pairs = plan.figures.get("heatmaps") or ([[grid_axes[0].column, grid_axes[1].column]]
                                                 if len(grid_axes) >= 2 and not random else [])
        log = {a.column: a.sampler == "logspace" for a in job.axes}
        for x, y in pairs:
            if x not in columns or y not in columns:
                continue
            # an axis for some controllers only (its `controllers` key): a panel for those that have both
            gridded = [c for c in controllers if any(v is not None for v in columns[x][mask & (columns["controller"] == c)])
                       and any(v is not None for v in columns[y][mask & (columns["controller"] == c)])]
            if not gridded:
                continue
            for m in wanted:
                name = f"heatmap_{prefix}{m}.png"
                heatmaps(stage / name, columns, mask, gridded, x, y, m, log.get(x, False), log.get(y, False),
                         title=f"{plan.name}{' / ' + part if part else ''}: {METRIC_LABELS.get(m, m)}")
                names.append(name)
        if len(grid_axes) == 1 and not random:
            x = grid_axes[0].column
            for m in [m for m in wanted if m != "status"]:
                name = f"line_{prefix}{m}.png"
                lines(stage / name, columns, mask, controllers, x, m, log.get(x, False),
                      title=f"{plan.name}{' / ' + part if part else ''}")
                names.append(name)
        if random:
            for m in [m for m in wanted if m != "status"]:
                name = f"cdf_{prefix}{m}.png"
                cdfs(stage / name, columns, mask, controllers, m, title=f"{plan.name}{' / ' + part if part else ''}",
                     meets=meets)
                names.append(name)
    comparison(stage / "comparison.png", columns, controllers,
               [m for m in wanted if m != "status"][:3], title=f"{plan.name}: per-controller comparison", meets=meets)
    names.append("comparison.png")
    return names


def loss_curve(path: Path, losses, random_best, title="") -> None:
    """Training loss per Adam step, and the best random-search loss per candidate (same budget)."""
    fig, ax = _subplots(figsize=(7, 4.2))
    ax.plot(np.arange(len(losses)), losses, marker="o", ms=3, color="tab:orange", label="gradient (Adam)")
    if len(random_best):
        ax.plot(np.arange(1, len(random_best) + 1), random_best, color="0.4", ls="--", label="random search (best so far)")
    ax.set_xlabel("step / candidate (one training-set evaluation each)")
    ax.set_ylabel("training loss")
    positive = [v for v in list(losses) + list(random_best) if v > 0]
    if positive and max(positive) / min(positive) > 30:
        ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    save(fig, path)


def margin_figure(path: Path, name: str, description: str, unit: str, per_controller: dict) -> None:
    """Pass/fail of every tested perturbation, one row per controller; the margin marked (and a
    row whose pass/fail is not monotone labelled so)."""
    controllers = list(per_controller)
    fig, ax = _subplots(figsize=(8, 0.9 + 0.75 * len(controllers)))
    positive = True
    for row, c in enumerate(controllers):
        r = per_controller[c]
        tested = r.get("tested") or []
        if not tested:
            ax.text(0.01, row, "n/a", transform=ax.get_yaxis_transform(), va="center", fontsize=8)
            continue
        xs = np.array([v for v, _ in tested], float)
        ok = np.array([k for _, k in tested], bool)
        positive &= bool(np.all(xs > 0))
        ax.scatter(xs[ok], np.full(ok.sum(), row), marker="o", color="#4daf4a", s=22, zorder=4)  # over the fails
        ax.scatter(xs[~ok], np.full((~ok).sum(), row), marker="x", color="#e41a1c", s=30, zorder=3)
        if r.get("margin") is not None:
            ax.plot([r["margin"]] * 2, [row - 0.35, row + 0.35], color="k", lw=1.5)
            ax.annotate(f"{r['margin']:.3g}", (r["margin"], row + 0.38), fontsize=8, ha="center")
    if positive:
        ax.set_xscale("log")
    ax.set_yticks(range(len(controllers)), [f"{c}\n(not monotone)" if per_controller[c].get("non_monotone") else c
                                            for c in controllers])
    ax.set_ylim(-0.7, len(controllers) - 0.3)
    ax.set_xlabel(f"{description} [{unit}]\n(green: every rollout meets the spec; red: some do not; "
                  "black: the margin, all red beyond it)", fontsize=9)
    ax.set_title(f"margin: {name}")
    ax.grid(True, axis="x", alpha=0.3)
    save(fig, path)


def worst_responses(path: Path, name: str, metric: str, per_controller: dict) -> None:
    """One panel per controller: the response at the nominal point and at the worst member found."""
    ctrls = list(per_controller)
    fig, axes = _subplots(len(ctrls), 1, figsize=(9, 2.6 * len(ctrls) + 0.6), sharex=True, squeeze=False)
    for ax, c in zip(axes[:, 0], ctrls):
        nominal, worst = per_controller[c]["nominal"], per_controller[c]["worst"]
        ax.plot(nominal["t"], nominal["alpha_ref_deg"], color="tab:blue", lw=2.0, label="reference")
        ax.plot(nominal["t"], nominal["alpha_deg"], color="0.35", lw=1.5, label="nominal member")
        ax.plot(worst["t"], worst["alpha_deg"], color="tab:red", ls="--", lw=1.8, label=f"worst {metric} found")
        ax.set_ylabel(f"{c}\nα [deg]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].set_title(f"{name}: nominal vs worst-case response (float64 re-simulation)")
    save(fig, path)


def search_vs_monte_carlo(path: Path, metric: str, per_controller: dict) -> None:
    """Worst metric found against rollouts spent: gradient search vs Monte Carlo (failures at the top)."""
    ctrls = list(per_controller)
    fig, axes = _subplots(1, len(ctrls), figsize=(4.2 * len(ctrls), 3.6), squeeze=False)
    for ax, c in zip(axes[0], ctrls):
        search, starts, mc = per_controller[c]
        xs = np.arange(1, len(search) + 1) * starts
        finite = [v for v in list(search) + list(mc) if np.isfinite(v)]
        top = (max(finite) * 1.1 if finite else 1.0)
        clip = lambda v: np.where(np.isfinite(v), v, top)
        ax.step(xs, clip(np.asarray(search, float)), where="post", color="tab:red", label="gradient search")
        ax.step(np.arange(1, len(mc) + 1), clip(np.asarray(mc, float)), where="post", color="0.4", ls="--", label="Monte Carlo")
        if not all(np.isfinite(list(search) + list(mc))):
            ax.axhline(top, color="k", lw=0.6, ls=":")
            ax.annotate("failure", (1, top), fontsize=8, va="bottom")
        ax.set_xlabel("rollouts")
        ax.set_ylabel(f"worst {METRIC_LABELS.get(metric, metric)} so far")
        ax.set_title(c)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    save(fig, path)


def sensitivity_ranking(path: Path, metric: str, rows: list, top: int = 10) -> None:
    """Horizontal bars per controller: median |normalised sensitivity| of ``metric`` over the
    Monte Carlo set, with the 10-90 % range of the signed values as whiskers."""
    ctrls = list(dict.fromkeys(r["controller"] for r in rows))
    fig, axes = _subplots(1, len(ctrls), figsize=(4.6 * len(ctrls), 0.35 * top + 1.6), squeeze=False)
    for ax, c in zip(axes[0], ctrls):
        sel = [r for r in rows if r["controller"] == c and r["metric"] == metric][:top][::-1]
        y = np.arange(len(sel))
        med = np.array([r["normalised_median_abs"] for r in sel], float)
        lo = np.array([min(abs(r["normalised_p10"]), abs(r["normalised_p90"])) for r in sel], float)
        hi = np.array([max(abs(r["normalised_p10"]), abs(r["normalised_p90"])) for r in sel], float)
        ax.barh(y, np.nan_to_num(med), color="tab:orange", alpha=0.8)
        ax.errorbar(np.nan_to_num(med), y, xerr=[np.clip(np.nan_to_num(med - lo), 0, None),
                                                 np.clip(np.nan_to_num(hi - med), 0, None)],
                    fmt="none", ecolor="0.3", lw=0.8)
        ax.set_yticks(y, [r["parameter"] for r in sel], fontsize=8)
        ax.set_xlabel(f"|normalised sensitivity| of {metric}")
        ax.set_title(c)
        ax.grid(True, axis="x", alpha=0.3)
    save(fig, path)
