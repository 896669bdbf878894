"""Figures (matplotlib, Agg backend): the paper's Figures 4-8 style responses."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

CONTROLLER_STYLE = {
    "afsmc": dict(color="tab:orange", ls="--", lw=2.0, label="proposed (AFSMC)"),
    "pid": dict(color="goldenrod", ls=":", lw=1.8, label="PID"),
    "smpi": dict(color="tab:green", ls="-.", lw=1.5, label="SMPI"),
    "lqr": dict(color="tab:purple", ls="-", lw=1.2, label="LQR"),
}


def response_figure(path: Path, title: str, trajectories: dict, events=()) -> None:
    """Three panels over time: alpha and reference [deg]; error e = alpha_d - alpha [deg];
    |e| on a log scale (shows residual errors the linear panel cannot). ``trajectories`` maps a
    controller name to arrays t, alpha_deg, alpha_ref_deg, error_deg."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 8.5), sharex=True, gridspec_kw=dict(height_ratios=[2.2, 1.3, 1.3]))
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
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
